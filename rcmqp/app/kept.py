"""What a simulated run that stops on an exception (Ctrl-C, an error) keeps: its results go on with the exception."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager


@contextmanager
def results_on_stop(results: Callable[[], tuple | None]) -> Iterator[None]:
    """On an exception in the block, ``results()`` (None: nothing to keep) goes on with it as its ``ran``."""
    try:
        yield
    except BaseException as err:
        ran = results()
        if ran is not None:
            err.ran = ran
        raise


@contextmanager
def written_on_stop(write: Callable[..., None]) -> Iterator[None]:
    """On an exception in the block that carries a run's ``ran``, ``write(*ran)`` before it goes on."""
    try:
        yield
    except BaseException as err:
        if hasattr(err, "ran"):
            write(*err.ran)
        raise
