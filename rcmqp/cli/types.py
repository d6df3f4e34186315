"""Argparse types that check an option's value and range before any work, and a parser that reads ``-0.2,0,0.2``."""

from __future__ import annotations

import argparse
import ipaddress
import math
import re
from collections.abc import Callable, Sequence
from pathlib import Path

MAX_DURATION = 600.0
"""Longest simulated run [s] (a log of about 0.3 GB)."""


class Parser(argparse.ArgumentParser):
    """An ArgumentParser that takes a comma-separated list starting with a negative number as a value."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = re.compile(r"^-\d+$|^-\d*\.\d+$|^-\.?\d[\d.eE+,-]*$")


def _interval(low: float, high: float, low_open: bool, high_open: bool) -> str:
    return f"{'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"


def number(low: float, high: float, low_open: bool = False, high_open: bool = False,
           integer: bool = False) -> Callable[[str], float]:
    """A finite number (an integer with ``integer``) in [low, high], an end left out by ``low_open`` / ``high_open``."""
    expected = f"{'an integer' if integer else 'a number'} in {_interval(low, high, low_open, high_open)}"

    def parse(text: str) -> float:
        try:
            value = int(text) if integer else float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {expected}, got {text!r}") from None
        above = value > low if low_open else value >= low
        below = value < high if high_open else value <= high
        if not (math.isfinite(value) and above and below):
            raise argparse.ArgumentTypeError(f"must be {expected}, got {text!r}")
        return value

    return parse


def numbers(low: float, high: float, low_open: bool = False, high_open: bool = False,
            integer: bool = False, distinct: bool = False) -> Callable[[str], list]:
    """A non-empty comma-separated list of :func:`number` values (``distinct``: each once)."""
    one = number(low, high, low_open, high_open, integer)
    expected = (f"comma-separated {'distinct ' if distinct else ''}{'integers' if integer else 'numbers'} in "
                f"{_interval(low, high, low_open, high_open)}")

    def parse(text: str) -> list:
        items = [v.strip() for v in text.split(",")]
        try:
            if not text.strip() or not all(items):
                raise argparse.ArgumentTypeError
            values = [one(v) for v in items]
            if distinct and len(set(values)) != len(values):
                raise argparse.ArgumentTypeError
            return values
        except argparse.ArgumentTypeError:
            raise argparse.ArgumentTypeError(f"must be {expected}, got {text!r}") from None

    return parse


def names(choices: Sequence[str], count: int | None = None) -> Callable[[str], list[str]]:
    """A comma-separated list of ``choices``: exactly ``count`` of them if given, else at least one, each once."""
    how = f"{count} comma-separated" if count else "comma-separated distinct"
    expected = f"{how} names of {', '.join(choices)}"

    def parse(text: str) -> list[str]:
        items = [v.strip() for v in text.split(",")]
        if (not text.strip() or any(v not in choices for v in items) or (count and len(items) != count)
                or (not count and len(set(items)) != len(items))):
            raise argparse.ArgumentTypeError(f"must be {expected}, got {text!r}")
        return items

    return parse


def text(value: str) -> str:
    """A non-empty string."""
    if not value.strip():
        raise argparse.ArgumentTypeError("must not be empty")
    return value


def host(value: str) -> str:
    """An IP address or a host name (dot-separated labels of letters, digits and inner hyphens)."""
    try:
        return str(ipaddress.ip_address(text(value)))
    except ValueError:
        labels = value.split(".")
        if labels[-1].isdigit() or not all(re.fullmatch(r"[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?", v)
                                           for v in labels):
            raise argparse.ArgumentTypeError(f"must be an IP address or a host name, got {value!r}") from None
        return value


def existing_file(value: str) -> Path:
    """A path to an existing regular file."""
    path = Path(text(value))
    if not path.is_file():
        raise argparse.ArgumentTypeError(f"{value!r} is not an existing file")
    return path


def output_dir(value: str) -> str:
    """A folder to write into: not empty and not an existing file (writability is checked before the run)."""
    if Path(text(value)).exists() and not Path(value).is_dir():
        raise argparse.ArgumentTypeError(f"{value!r} exists and is not a directory")
    return value


def new_file(suffix: str) -> Callable[[str], str]:
    """A file to write, ending in ``suffix``, in an existing folder."""

    def parse(value: str) -> str:
        path = Path(text(value))
        if path.suffix != suffix or path.is_dir():
            raise argparse.ArgumentTypeError(f"must be a {suffix} file, got {value!r}")
        if not path.resolve().parent.is_dir():
            raise argparse.ArgumentTypeError(f"folder {str(path.parent)!r} does not exist")
        return value

    return parse
