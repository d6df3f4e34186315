"""Exit codes of the commands, shared by the command modules."""

from __future__ import annotations

import sys

SAFETY_STOP_EXIT = 3
"""Exit code of a command whose run (or one of whose runs) the safety layer stopped."""


def stop_exit_code(runs: dict[str, dict]) -> int:
    """0, or :data:`SAFETY_STOP_EXIT` after printing each stopped run's reason (metrics per run name)."""
    stopped = {name: m for name, m in runs.items() if m.get("stop_reason")}
    for name, m in stopped.items():
        print(f"rcmqp: safety stop in {name} at step {m['stop_step']}: {m['stop_reason']}", file=sys.stderr)
    return SAFETY_STOP_EXIT if stopped else 0
