"""The log on disk: HDF5 (SWMR), one row per step, appended a chunk at a time by a writer process."""

from __future__ import annotations

import json
import os
import select
import signal
import sys
from collections.abc import Iterator
from multiprocessing import resource_tracker, shared_memory
from pathlib import Path

import h5py
import numpy as np

CHUNK = 1000
"""Steps per chunk: the rows kept in memory before they are written (1 s at 1 kHz; what a crash can lose)."""


SLOTS = 4
"""Chunks the writer may be behind before :meth:`LogFile.append` waits for it."""

READ_BLOCK = 32768
"""Rows read at once by :func:`iter_blocks` (a few MB)."""

_NAME = "S256"
_REASON = "S4096"
_CUT = " [truncated]"


def _fit(text: str, size: int) -> bytes:
    """``text`` in UTF-8 within ``size`` bytes: if longer, cut on a character boundary and marked truncated."""
    data = text.encode()
    if len(data) <= size:
        return data
    return data[:size - len(_CUT)].decode(errors="ignore").encode() + _CUT.encode()


class LogFile:
    """Appends row chunks to an HDF5 file from a writer process (docs/robot.md): each chunk is copied into one of
    :data:`SLOTS` shared-memory buffers, written, then flushed (a reader, or a crash, sees the last flush)."""

    def __init__(self, path: Path) -> None:
        """Start the writer (before the loop: its start-up takes a few hundred ms)."""
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        to_child, self.to_writer = os.pipe()
        self.from_writer, from_child = os.pipe()
        pipes = [(os.POSIX_SPAWN_DUP2, to_child, 0), (os.POSIX_SPAWN_DUP2, from_child, 1)]
        self.pid = os.posix_spawn(sys.executable, [sys.executable, __file__], os.environ, file_actions=pipes,
                                  setsid=True,  # no terminal signals
                                  scheduler=(os.SCHED_OTHER, os.sched_param(0)))  # never at the loop's priority
        os.close(to_child)
        os.close(from_child)
        self.stdin, self.stdout = os.fdopen(self.to_writer, "wb"), os.fdopen(self.from_writer, "rb")
        self.memory: shared_memory.SharedMemory | None = None
        self.free: list[int] = []
        self.names = 0  # status names sent so far
        self.peak_rss_mb: float | None = None  # the writer's, told when it closes

    def start(self, layout: list[tuple[str, tuple[int, ...]]], meta: dict) -> None:
        """Have the file created with this row layout and metadata."""
        width = sum(int(np.prod(shape)) for _, shape in layout)
        self.memory = shared_memory.SharedMemory(create=True, size=SLOTS * CHUNK * width * 8)
        self.slots = np.ndarray((SLOTS, CHUNK, width), buffer=self.memory.buf)
        self.free = list(range(SLOTS))
        self._send({"path": str(self.path), "layout": layout, "meta": meta, "memory": self.memory.name})

    def _send(self, message) -> None:
        self.stdin.write(json.dumps(message).encode() + b"\n")
        self.stdin.flush()

    def _answer(self, line: bytes) -> None:
        """A slot written (its number), ``ready``, ``closed <peak RSS kB>`` or an error."""
        text = line.decode().strip()
        if text.isdigit():
            self.free.append(int(text))
        elif text.startswith("closed "):
            self.peak_rss_mb = int(text.split()[1]) / 1024
        elif text != "ready":
            raise RuntimeError(f"log writer failed: {text or 'it ended'}")

    def append(self, rows: np.ndarray, status_names: list[str]) -> None:
        """Hand ``rows`` (copied) and the status names not sent yet to the writer."""
        out = self.stdout
        while select.select([out], [], [], 0)[0]:
            self._answer(out.readline())
        while not self.free:  # the writer is SLOTS chunks behind: wait (memory stays bounded)
            self._answer(out.readline())
        slot = self.free.pop()
        self.slots[slot, :len(rows)] = rows
        self._send([slot, len(rows), status_names[self.names:]])
        self.names = len(status_names)

    def close(self, stop_reason: str | None, stop_step: int | None) -> None:
        """Wait for the chunks sent, write the stop reason, close the file."""
        try:
            if self.memory is not None:
                self._send({"stop_reason": stop_reason, "stop_step": stop_step})
                while not (line := self.stdout.readline()).startswith(b"closed"):
                    self._answer(line)
                self._answer(line)
        finally:
            self.stdin.close()
            self.stdout.close()
            os.waitpid(self.pid, 0)
            if self.memory is not None:
                del self.slots
                self.memory.close()
                self.memory.unlink()


def _peak_rss_kb() -> int:
    """This process's peak resident memory [kB] since its exec (VmHWM; ru_maxrss would count the spawner's)."""
    with open("/proc/self/status") as status:
        return next(int(line.split()[1]) for line in status if line.startswith("VmHWM:"))


def _write() -> None:
    """The writer process: create the file, append each chunk announced on stdin and flush, answer
    with the slot on stdout; at the close message (or the parent's end: end of stdin) close the file."""
    for s in (signal.SIGINT, signal.SIGHUP):
        signal.signal(s, signal.SIG_IGN)
    os.nice(10)
    first = sys.stdin.buffer.readline()
    if not first:  # closed before the first step
        return
    settings = json.loads(first)
    layout = settings["layout"]
    memory = shared_memory.SharedMemory(name=settings["memory"])
    resource_tracker.unregister(memory._name, "shared_memory")  # the parent owns (and unlinks) it
    width = sum(int(np.prod(shape)) for _, shape in layout)
    slots = np.ndarray((SLOTS, CHUNK, width), buffer=memory.buf)
    answer, file, error = sys.stdout.buffer, None, None
    try:
        file = h5py.File(settings["path"], "w", libver="latest")
        rows = file.create_dataset("rows", (0, width), maxshape=(None, width), chunks=(CHUNK, width), dtype="f8")
        names = file.create_dataset("status_names", (0,), maxshape=(None,), chunks=(64,), dtype=_NAME)
        file.create_dataset("stop_reason", (0,), maxshape=(1,), dtype=_REASON)
        file.create_dataset("stop_step", (0,), maxshape=(1,), dtype="i8")
        file.attrs["layout"] = json.dumps(layout)
        file.attrs["meta"] = json.dumps(settings["meta"])
        file.swmr_mode = True
        answer.write(b"ready\n")
        answer.flush()
        for line in sys.stdin.buffer:  # ends with the parent
            message = json.loads(line)
            if isinstance(message, dict):  # the close
                if message["stop_reason"] is not None:
                    file["stop_reason"].resize(1, axis=0)
                    file["stop_reason"][0] = _fit(message["stop_reason"], 4096)
                    file["stop_step"].resize(1, axis=0)
                    file["stop_step"][0] = message["stop_step"]
                break
            slot, count, new_names = message
            start = len(rows)
            rows.resize(start + count, axis=0)
            rows[start:] = slots[slot, :count]
            if new_names:
                names.resize(len(names) + len(new_names), axis=0)
                names[-len(new_names):] = [_fit(n, 256) for n in new_names]
            file.flush()
            answer.write(f"{slot}\n".encode())
            answer.flush()
    except Exception as err:
        error = err
    finally:
        if file is not None:
            file.close()
        del slots
        memory.close()
    try:
        text = f"closed {_peak_rss_kb()}" if error is None else f"{type(error).__name__}: {error}"
        answer.write(f"{text}\n".encode())
        answer.flush()
    except BrokenPipeError:
        pass


def open_log(path: str | Path) -> h5py.File:
    """Open a log for reading, also one still being written or cut off by a crash."""
    return h5py.File(path, "r", libver="latest", swmr=True)


def log_info(file: h5py.File) -> tuple[list, dict, str | None, int | None]:
    """An open log's row layout, settings (levels, roles, dt, n, limits, backend, status names and the caller's
    attributes), stop reason and stop step (None: not stopped)."""
    layout = [(name, tuple(shape)) for name, shape in json.loads(file.attrs["layout"])]
    meta = json.loads(file.attrs["meta"])
    meta["status_names"] = [n.decode() for n in file["status_names"][:]]
    reason = file["stop_reason"][0].decode() if len(file["stop_reason"]) else None
    step = int(file["stop_step"][0]) if len(file["stop_step"]) else None
    return layout, meta, reason, step


def read_log(path: str | Path, every: int = 1) -> dict[str, np.ndarray]:
    """The log at ``path`` (every ``every``-th step) as named arrays (see :func:`arrays_of`)."""
    with open_log(path) as file:
        layout, meta, reason, step = log_info(file)
        return arrays_of(file["rows"][::every], layout, meta, reason, step)


def iter_blocks(path: str | Path, size: int = READ_BLOCK) -> Iterator[dict[str, np.ndarray]]:
    """The log at ``path`` as named arrays of at most ``size`` steps each (bounded memory), each with the log's
    ``meta`` (its settings, a dict) too."""
    with open_log(path) as file:
        layout, meta, reason, step = log_info(file)
        rows = file["rows"]
        for start in range(0, max(len(rows), 1), size):
            block = arrays_of(rows[start:start + size], layout, meta, reason, step)
            block["meta"] = meta
            yield block


def column_slices(layout: list[tuple[str, tuple[int, ...]]]) -> dict[str, slice]:
    """The columns of each named part of a row laid out as ``layout`` ((name, shape) in order)."""
    out, start = {}, 0
    for name, shape in layout:
        out[name] = slice(start, start + int(np.prod(shape)))
        start = out[name].stop
    return out


def arrays_of(rows: np.ndarray, layout: list[tuple[str, tuple[int, ...]]], meta: dict,
              stop_reason: str | None, stop_step: int | None) -> dict[str, np.ndarray]:
    """Named arrays of ``rows``: ``error:<task>``, ``error_rate:<task>``, ``bound:<name>``,
    ``acc_error:<task>`` (J q̈ + bias − acc_des, with a simulation), t, q, dq, tau, gravity,
    compute_time, status; the roles' views ``rcm_residual``/``tip_error`` (and their acc errors)."""
    steps, slices = len(rows), column_slices(layout)
    columns = {name: rows[:, slices[name]].reshape(steps, *shape) for name, shape in layout}
    codes = np.nan_to_num(columns.pop("status"), nan=0.0).astype(int)
    out = {"t": columns.pop("t"), "compute_time": columns.pop("compute_time"),
           "status": np.array(meta["status_names"])[codes] if steps else np.zeros(0, dtype=str)}
    out.update({name: columns[name] for name in ("q", "dq", "tau", "gravity")})
    out.update({name: columns[name] for name in ("tank_level", "tank_scale") if name in columns})  # with a tank
    qacc = columns.get("qacc")
    for i, level in enumerate(meta["levels"]):
        parts = [("error", columns[f"level_error:{i}"]), ("error_rate", columns[f"level_error_rate:{i}"])]
        if qacc is not None:
            acc = np.einsum("kji,kj->ki", columns[f"jacobian_t:{i}"], qacc) + columns[f"bias:{i}"]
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


if __name__ == "__main__":
    _write()
