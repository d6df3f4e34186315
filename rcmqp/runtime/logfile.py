"""The log on disk: HDF5 (SWMR), one row per step, appended a chunk at a time by a background thread."""

from __future__ import annotations

import json
import queue
import threading
from collections.abc import Iterator
from pathlib import Path

import h5py
import numpy as np

CHUNK = 1000
"""Steps per chunk: the rows kept in memory before they are written (1 s at 1 kHz; what a crash can lose)."""

READ_BLOCK = 32768
"""Rows read at once by :func:`iter_blocks` (a few MB)."""

_NAME = "S256"
_REASON = "S4096"


class LogFile:
    """Appends row chunks to ``path`` from a background thread; flushed after each chunk (SWMR: a
    reader, or a crash, sees the file as of the last flush)."""

    def __init__(self, file: h5py.File) -> None:
        self.file = file
        self.rows, self.names = file["rows"], file["status_names"]
        self.queue: queue.Queue = queue.Queue()
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._write, name="rcmqp-log-writer", daemon=True)
        self.thread.start()

    @classmethod
    def create(cls, path: Path, layout: list[tuple[str, tuple[int, ...]]], meta: dict) -> LogFile:
        path.parent.mkdir(parents=True, exist_ok=True)
        width = sum(int(np.prod(shape)) for _, shape in layout)
        file = h5py.File(path, "w", libver="latest")
        file.create_dataset("rows", (0, width), maxshape=(None, width), chunks=(CHUNK, width), dtype="f8")
        file.create_dataset("status_names", (0,), maxshape=(None,), chunks=(64,), dtype=_NAME)
        file.create_dataset("stop_reason", (0,), maxshape=(1,), dtype=_REASON)
        file.create_dataset("stop_step", (0,), maxshape=(1,), dtype="i8")
        file.attrs["layout"] = json.dumps([[name, list(shape)] for name, shape in layout])
        file.attrs["meta"] = json.dumps(meta)
        file.swmr_mode = True
        return cls(file)

    def append(self, rows: np.ndarray, status_names: list[str]) -> None:
        """Queue ``rows`` (not to be changed afterwards) and the status names so far."""
        if self.error is not None:
            raise RuntimeError(f"log writer failed: {self.error}") from self.error
        self.queue.put((rows, list(status_names)))

    def _write(self) -> None:
        while (item := self.queue.get()) is not None:
            rows, names = item
            try:
                start = len(self.rows)
                self.rows.resize(start + len(rows), axis=0)
                self.rows[start:] = rows
                known = len(self.names)
                if len(names) > known:
                    self.names.resize(len(names), axis=0)
                    self.names[known:] = [n.encode()[:256] for n in names[known:]]
                self.file.flush()
            except BaseException as err:  # reported at the next append or at close
                self.error = err

    def close(self, stop_reason: str | None, stop_step: int | None) -> None:
        """Wait for the queued chunks, write the stop reason, close the file."""
        self.queue.put(None)
        self.thread.join()
        if stop_reason is not None:
            self.file["stop_reason"].resize(1, axis=0)
            self.file["stop_reason"][0] = stop_reason.encode()[:4096]
            self.file["stop_step"].resize(1, axis=0)
            self.file["stop_step"][0] = stop_step
        self.file.close()
        if self.error is not None:
            raise RuntimeError(f"log writer failed: {self.error}") from self.error


def open_log(path: str | Path) -> h5py.File:
    """Open a log for reading, also one still being written or cut off by a crash."""
    return h5py.File(path, "r", libver="latest", swmr=True)


def _info(file: h5py.File) -> tuple[list, dict, str | None, int | None]:
    layout = [(name, tuple(shape)) for name, shape in json.loads(file.attrs["layout"])]
    meta = json.loads(file.attrs["meta"])
    meta["status_names"] = [n.decode() for n in file["status_names"][:]]
    reason = file["stop_reason"][0].decode() if len(file["stop_reason"]) else None
    step = int(file["stop_step"][0]) if len(file["stop_step"]) else None
    return layout, meta, reason, step


def read_log(path: str | Path, every: int = 1) -> dict[str, np.ndarray]:
    """The log at ``path`` (every ``every``-th step) as named arrays (see :func:`arrays_of`)."""
    with open_log(path) as file:
        layout, meta, reason, step = _info(file)
        return arrays_of(file["rows"][::every], layout, meta, reason, step)


def iter_blocks(path: str | Path, size: int = READ_BLOCK) -> Iterator[dict[str, np.ndarray]]:
    """The log at ``path`` as named arrays of at most ``size`` steps each (bounded memory); the
    first block carries ``meta`` (a dict in a 0-d object array) too."""
    with open_log(path) as file:
        layout, meta, reason, step = _info(file)
        rows = file["rows"]
        total = len(rows)
        for start in range(0, max(total, 1), size):
            block = arrays_of(rows[start:start + size], layout, meta, reason, step)
            block["meta"] = meta
            yield block


def log_meta(path: str | Path) -> dict:
    """The log's settings: levels, roles, dt, n, limits, backend and the caller's attributes."""
    with open_log(path) as file:
        return _info(file)[1]


def arrays_of(rows: np.ndarray, layout: list[tuple[str, tuple[int, ...]]], meta: dict,
              stop_reason: str | None, stop_step: int | None) -> dict[str, np.ndarray]:
    """Named arrays of ``rows``: ``error:<task>``, ``error_rate:<task>``, ``bound:<name>``,
    ``acc_error:<task>`` (J q̈ + bias − acc_des, with a simulation), t, q, dq, tau, gravity,
    compute_time, status; the roles' views ``rcm_residual``/``tip_error`` (and their acc errors)."""
    steps, columns, start = len(rows), {}, 0
    for name, shape in layout:
        size = int(np.prod(shape))
        columns[name] = rows[:, start:start + size].reshape(steps, *shape)
        start += size
    codes = np.nan_to_num(columns.pop("status"), nan=0.0).astype(int)
    out = {"t": columns.pop("t"), "compute_time": columns.pop("compute_time"),
           "status": np.array(meta["status_names"])[codes] if steps else np.zeros(0, dtype=str)}
    for name in ("q", "dq", "tau", "gravity"):
        out[name] = columns[name]
    qacc = columns.get("qacc")
    for i, level in enumerate(meta["levels"]):
        parts = [("error", columns[f"level_error:{i}"]), ("error_rate", columns[f"level_error_rate:{i}"])]
        if qacc is not None:
            acc = np.einsum("kij,kj->ki", columns[f"jacobian:{i}"], qacc) + columns[f"bias:{i}"]
            parts.append(("acc_error", acc - columns[f"acc_des:{i}"]))
        for kind, values in parts:
            for task, (a, b) in zip(level["tasks"], level["slices"], strict=True):
                out[f"{kind}:{task}"] = values[:, a:b]
        if f"level_bound:{i}" in columns:
            values = columns[f"level_bound:{i}"]
            for name, (a, b) in zip(level["bounds"], level["bound_slices"], strict=True):
                out[f"bound:{name}"] = values[:, a:b]
    for role, key, acc_key in (("rcm", "rcm_residual", "constraint_acc_error"), ("tip", "tip_error", "task_acc_error")):
        task = meta["roles"].get(role)
        if task is None:
            continue
        out[f"{role}_task"] = np.array(task)
        out[key] = out[f"error:{task}"]
        out[acc_key] = out.get(f"acc_error:{task}", np.full_like(out[key], np.nan))
    if stop_reason is not None:
        out["stop_reason"] = np.array(stop_reason)
        out["stop_step"] = np.array(stop_step)
    return out
