"""File helpers every layer may use: atomic JSON writes and checked output folders."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

from rcmqp.exceptions import InvalidInputError


def write_json(path: str | Path, data: dict) -> None:
    """Write JSON atomically (temporary file, then rename; no temporary file is left on failure)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".json.tmp")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(data, f, indent=2)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def read_json(path: str | Path, what: str) -> object:
    """The JSON of ``path``; a missing file, a folder or bad JSON raises InvalidInputError naming ``what``."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise InvalidInputError(f"{path}: no such {what}") from None
    except (IsADirectoryError, PermissionError, UnicodeDecodeError) as err:
        raise InvalidInputError(f"{path}: not a readable {what} ({err.__class__.__name__})") from None
    except json.JSONDecodeError as err:
        raise InvalidInputError(f"{path}: {what} is not valid JSON ({err})") from None


def prepare_out(out: str | Path, option: str = "--out") -> Path:
    """Create the folder ``out`` and check that it is writable; InvalidInputError names ``option``."""
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=out, suffix=".probe.tmp")
        os.close(fd)
        os.unlink(probe)
    except OSError as err:
        raise InvalidInputError(f"{option} {str(out)!r} is not a writable directory: {err.strerror or err}") from None
    return out
