"""Outputs that say how they were made: config.toml written by every run and read back with --config (the
same log bit for bit, the command line winning), files written atomically with the user's umask."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from rcmqp.cli.main import main
from rcmqp.io import write_json, write_text

WALL_CLOCK = {"compute_time"}
"""Log arrays that time the machine, not the run."""


def _run(*argv: str) -> int:
    return main(["run", *argv, "--no-progress"])


def test_a_run_reproduces_from_its_config_toml(tmp_path):
    first, second, third = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    assert _run("spiral", "--duration", "2", "--alpha", "0.4", "--kp-tip", "900", "--timing", "smooth",
                "--out", str(first)) == 0
    text = (first / "config.toml").read_text()
    assert 'scenario = "spiral"' in text and "alpha = 0.4" in text and 'timing = "smooth"' in text
    assert main(["run", "--config", str(first / "config.toml"), "--out", str(second)]) == 0
    a, b = np.load(first / "log.npz"), np.load(second / "log.npz")
    assert set(a) == set(b)
    for key in set(a) - WALL_CLOCK:
        assert np.array_equal(a[key], b[key]), key
    assert (second / "config.toml").read_text() == text
    run = json.loads((second / "metrics.json").read_text())["run"]
    assert run["command"] == ["rcmqp", "run", "--config", str(first / "config.toml"), "--out", str(second)]
    assert run["packages"]["pin"] and run["time_bound"].startswith("closed form")
    # the command line wins over the file
    assert main(["run", "--config", str(first / "config.toml"), "--duration", "1.5", "--out", str(third)]) in (0, 3)
    written = (third / "config.toml").read_text()
    assert "duration = 1.5" in written and "alpha = 0.4" in written
    assert len(np.load(third / "log.npz")["t"]) == 1500


@pytest.mark.parametrize(("content", "message"), [
    ("velocity = 3.0\n", "unknown key"),
    ("duration = \n", "not a readable TOML"),
    ("no_progress = 3\n", "true or false"),
    ("duration = -1.0\n", "--duration"),
])
def test_a_bad_config_is_a_named_error(tmp_path, capsys, content, message):
    path = tmp_path / "config.toml"
    path.write_text(content)
    assert main(["run", "spiral", "--config", str(path), "--out", str(tmp_path / "out")]) == 2
    assert message in capsys.readouterr().err
    assert main(["run", "spiral", "--config", str(tmp_path / "missing.toml"), "--out", str(tmp_path / "o")]) == 2


def test_files_are_written_atomically_with_the_umask(tmp_path):
    old = os.umask(0o027)
    try:
        write_json(tmp_path / "m.json", {"a": 1})
        write_text(tmp_path / "t.md", "x")
    finally:
        os.umask(old)
    assert (tmp_path / "m.json").stat().st_mode & 0o777 == 0o640
    assert (tmp_path / "t.md").stat().st_mode & 0o777 == 0o640
    with pytest.raises(TypeError):
        write_json(tmp_path / "bad.json", {"a": object()})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.json", "t.md"]  # no half file, no temporary


def test_version(capsys):
    import importlib.metadata

    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"rcmqp {importlib.metadata.version('rcmqp')}"
