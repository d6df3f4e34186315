"""The optional extras of ``pip install 'rcmqp[EXTRA]'``: the modules each brings, and a check naming the missing."""

from __future__ import annotations

import importlib.util

from rcmqp.exceptions import RcmqpError

EXTRAS: dict[str, tuple[str, ...]] = {
    "sim": ("mujoco", "trimesh", "collada", "matplotlib"),
    "tune": ("optuna", "sqlalchemy"),
    "video": ("imageio_ffmpeg", "PIL"),
    "solvers": ("osqp", "clarabel", "piqp", "quadprog"),
    "franka": ("pylibfranka",),
}
"""Extra -> the modules it installs (pyproject.toml's optional dependencies; docs/index.md says who needs which)."""


class MissingExtraError(RcmqpError):
    """A command or option needs an extra that is not installed; the message gives the pip command."""


def installed(module: str) -> bool:
    """Whether ``module`` can be imported (without importing it)."""
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):  # a blocked or broken parent package
        return False


def missing(*extras: str) -> list[str]:
    """Those of ``extras`` with a module not installed."""
    return [extra for extra in extras if not all(installed(m) for m in EXTRAS[extra])]


def require(what: str, *extras: str) -> None:
    """Raise :class:`MissingExtraError` if one of ``extras`` is not installed: ``what`` needs them, and how to
    install them."""
    absent = missing(*extras)
    if absent:
        names = " and ".join(repr(e) for e in absent)
        raise MissingExtraError(f"{what} needs the {names} extra{'s' * (len(absent) > 1)}: "
                                f"pip install 'rcmqp[{','.join(absent)}]'")
