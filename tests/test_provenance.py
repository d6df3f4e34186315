from __future__ import annotations

import importlib.metadata
import json
import platform
import subprocess
from pathlib import Path

from rcmqp import provenance


def test_run_info_names_the_versions_that_computed_a_run():
    info = provenance.run_info(["rcmqp", "run", "spiral"], solver="compiled:daqp", time_bound="work cap")
    json.dumps(info)  # it goes into metrics.json as it is
    assert info["command"] == ["rcmqp", "run", "spiral"]
    assert info["rcmqp_version"] == importlib.metadata.version("rcmqp")
    for dist in ("numpy", "pin", "mujoco", "casadi", "daqp"):
        assert info["packages"][dist] == importlib.metadata.version(dist)
    assert info["solver"] == "compiled:daqp" and info["time_bound"] == "work cap"
    assert info["python"] == platform.python_version()


def test_git_commit_is_the_checkout_head_when_run_from_one():
    root = Path(provenance.__file__).resolve().parent.parent
    commit = provenance.git_commit()
    if not (root / ".git").exists():
        assert commit is None
        return
    head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                          check=True).stdout.strip()
    assert commit is not None and commit.split("+")[0] == head


def test_an_unknown_distribution_has_no_version():
    assert provenance.package_version("no-such-distribution-rcmqp") is None
