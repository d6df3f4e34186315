"""How a run was made: rcmqp's version and commit, the command line, the versions of the packages
that computed it and the machine's platform (the ``run`` section of metrics.json)."""

from __future__ import annotations

import importlib.metadata
import platform
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

PACKAGES = ("numpy", "pin", "mujoco", "casadi")
"""Distributions whose versions every run records (pinocchio's is named ``pin`` on PyPI)."""

SOLVER_PACKAGES = {"daqp": "daqp", "proxsuite": "proxsuite", "proxqp": "proxsuite", "osqp": "osqp",
                   "clarabel": "clarabel", "quadprog": "quadprog", "piqp": "piqp", "qpoases": "casadi"}
"""The distribution behind each QP solver name."""


def package_version(name: str) -> str | None:
    """The installed version of distribution ``name``, or None."""
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return None


def git_commit() -> str | None:
    """The commit of the checkout rcmqp runs from (``+dirty`` with uncommitted changes), or None
    when rcmqp is not run from a git checkout."""
    root = Path(__file__).resolve().parent.parent
    if not (root / ".git").exists():
        return None
    try:
        commit = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                                timeout=5, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return commit + ("+dirty" if dirty else "")


def version() -> str:
    """rcmqp's installed version."""
    return package_version("rcmqp") or "unknown"


def run_info(argv: Sequence[str] | None = None, solver: str | None = None, time_bound: str | None = None) -> dict:
    """The ``run`` section: version, commit, command line (default ``sys.argv``), package versions
    (the solver's too, if given), how QP stages were bounded (``time_bound``) and the platform."""
    packages = {name: package_version(name) for name in PACKAGES}
    if solver:
        name = solver.removeprefix("compiled:")
        dist = SOLVER_PACKAGES.get(name, name)
        packages[dist] = package_version(dist)
    return {
        "rcmqp_version": version(),
        "git_commit": git_commit(),
        "command": list(sys.argv if argv is None else argv),
        "python": platform.python_version(),
        "packages": packages,
        "solver": solver,
        "time_bound": time_bound,
        "platform": platform.platform(),
        "machine": platform.machine(),
    }
