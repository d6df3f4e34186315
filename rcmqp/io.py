"""File helpers every layer may use: atomic writes with the user's umask, JSON, and checked output folders."""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from rcmqp.exceptions import InvalidInputError


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """A temporary path beside ``path`` to write to; on success it becomes ``path`` (mode 0666 less the umask, as
    a new file gets) in one rename, on failure it is removed, so ``path`` is never half written."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        yield Path(tmp)
        mask = os.umask(0)
        os.umask(mask)
        os.chmod(tmp, 0o666 & ~mask)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def write_text(path: str | Path, text: str) -> None:
    """Write text atomically (:func:`atomic_path`)."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_json(path: str | Path, data: dict) -> None:
    """Write strict JSON atomically (:func:`atomic_path`): NaN and ±inf, which JSON has not, as null."""
    write_text(path, json.dumps(_finite(data), indent=2, allow_nan=False))


def _finite(value: object) -> object:
    """``value`` with each non-finite float in it (in dicts, lists, tuples) replaced by None."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    return [_finite(v) for v in value] if isinstance(value, (list, tuple)) else value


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
