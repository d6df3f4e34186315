#!/usr/bin/env bash
# Installed size of the core and of every extra: `pip install .` and `pip install ".[all]"` each into a fresh
# virtual environment under a temporary folder, then `du` of its site-packages (a minute or a few; needs the index).
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
for extras in "" "[all]"; do
    python3 -m venv "$work/venv"
    "$work/venv/bin/pip" install --quiet "$root$extras"
    site="$("$work/venv/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
    echo "pip install rcmqp$extras: $(du -sm "$site" | cut -f1) MB in site-packages"
    rm -rf "$work/venv"
done
