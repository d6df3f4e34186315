"""Summary numbers of a run (SI units), as written to ``metrics.json``."""

from __future__ import annotations

from collections import Counter

import numpy as np

from rcmqp.runtime.safety import TimingStats

SPECTRUM_SEGMENT = 32768
"""Steps per segment of the torque's spectrum (32.8 s at 1 kHz; docs/robot.md)."""


def _list(x: np.ndarray) -> list[float]:
    return [float(v) for v in np.atleast_1d(x)]


def lateral_rcm(log: dict[str, np.ndarray]) -> np.ndarray:
    """The RCM residual's two lateral components [m] (r-frame x, y; the along-shaft one is zero)."""
    return role(log, "rcm")[:, :2]


def limit_violations(log: dict[str, np.ndarray], dt: float, tau_max: np.ndarray, rate_max: np.ndarray,
                     rate: np.ndarray | None = None) -> dict:
    """Largest excess of the full torque (command + model gravity) over ±tau_max [N m] and of the
    command's rate (without gravity; ``rate`` if given, else from ``tau``) over rate_max [N m/s]; 0 when held."""
    full = log["tau"] + log["gravity"]
    command = log["tau"]
    if rate is None:
        rate = np.diff(command, axis=0) / dt if len(command) > 1 else np.zeros((0, command.shape[1]))
    rate = np.abs(rate)
    return {
        "max_torque_limit_violation_nm": float(max(0.0, (np.abs(full) - tau_max).max())),
        "max_torque_rate_violation_nm_s": float(max(0.0, (rate - rate_max).max())) if len(rate) else 0.0,
    }


def joint_limit_figures(log: dict[str, np.ndarray], q_min: np.ndarray, q_max: np.ndarray, dq_max: np.ndarray) -> dict:
    """From the logged state: the largest |q̇_i| / q̇_max,i (≤ 1 when held) and the largest excursion
    of q beyond q_min..q_max [rad] (0 when held)."""
    q, dq = log["q"], log["dq"]
    beyond = np.maximum(q - q_max, q_min - q)
    return {
        "max_joint_velocity_ratio": float((np.abs(dq) / dq_max).max()),
        "max_joint_position_violation_rad": float(max(0.0, beyond.max())),
    }


def role(log: dict[str, np.ndarray], name: str) -> np.ndarray | None:
    """The errors of the task the log names as its ``name`` (``"rcm"`` or ``"tip"``), or None."""
    task = log.get(f"{name}_task")
    return None if task is None else log[f"error:{task}"]


class _AbsStats:
    """Running mean and max of |x| per column over blocks of rows."""

    def __init__(self) -> None:
        self.sum, self.count, self.peak = None, 0, None

    def add(self, x: np.ndarray | None) -> None:
        if x is None or not len(x):  # no such task, or no rows
            return
        a = np.abs(x)
        s, p = a.sum(axis=0), a.max(axis=0)
        self.sum = s if self.sum is None else self.sum + s
        self.peak = p if self.peak is None else np.maximum(self.peak, p)
        self.count += len(a)

    def mean(self) -> list[float] | None:
        """Per column (None without rows)."""
        return _list(self.sum / self.count) if self.count else None

    def mean_all(self) -> float | None:
        return float(self.sum.sum() / (self.count * len(self.sum))) if self.count else None

    def max(self) -> float | None:
        return float(self.peak.max()) if self.count else None


def summarize(log, dt: float, wall_time: float, controller: str, alpha: float, limits=None) -> dict:
    """Metrics of a log (arrays, or blocks in time order as from :func:`~rcmqp.runtime.logfile.iter_blocks`), with
    ``limits`` also the limit figures; a log stopped before its first step: 0 steps, its stop, None for the rest."""
    blocks = [log] if isinstance(log, dict) else log
    tau, rate, tip, rcm = _AbsStats(), _AbsStats(), _AbsStats(), _AbsStats()
    compute, statuses, band = TimingStats(), Counter(), _BandEnergy(dt)
    acc = {"constraint_acc_error": np.nan, "task_acc_error": np.nan}  # max |x| (fmax skips NaN)
    figures = {"max_torque_limit_violation_nm": 0.0, "max_torque_rate_violation_nm_s": 0.0,
               "max_joint_velocity_ratio": 0.0, "max_joint_position_violation_rad": 0.0}
    last, stop = None, (None, None)
    for block in blocks:
        if "stop_reason" in block:
            stop = (str(block["stop_reason"]), int(block["stop_step"]))
        if "tau" not in block:  # no step logged
            continue
        t = block["tau"]
        rates = np.diff(t if last is None else np.vstack([last, t]), axis=0) / dt
        tau.add(t)
        rate.add(rates)
        if last is None and len(t) == 1:
            rate.add(np.zeros_like(t))
        tip.add(role(block, "tip"))
        rcm.add(None if role(block, "rcm") is None else lateral_rcm(block))
        compute.add_all(block["compute_time"])
        statuses.update(block["status"].tolist())
        band.add(t)
        for key in acc:
            if key in block:
                acc[key] = np.fmax.reduce(np.abs(block[key]).ravel(), initial=acc[key])
        if limits is not None and len(t):
            for key, value in {**limit_violations(block, 1.0, limits.tau_max, limits.tau_rate_max, rates),
                               **joint_limit_figures(block, limits.q_min, limits.q_max, limits.dq_max)}.items():
                figures[key] = max(figures[key], value)
        if len(t):
            last = t[-1:]
    out = {
        "controller": controller,
        "alpha": alpha,
        "steps": tau.count,
        "wall_time_s": float(wall_time),
        **{f"control_step_{key}": value for key, value in compute.stats_us().items()},  # median, p99, max [µs]
        "tip_error_mean_abs_m": tip.mean(),
        "tip_error_max_abs_m": tip.max(),
        "rcm_residual_mean_abs_m": rcm.mean(),
        "rcm_residual_max_abs_m": rcm.max(),
        "torque_mean_abs_nm": tau.mean_all(),
        "torque_mean_abs_per_joint_nm": tau.mean(),
        "torque_peak_nm": tau.max(),
        "torque_peak_per_joint_nm": _list(tau.peak) if tau.count else None,
        "torque_sum_abs_nm": float(tau.sum.sum()) if tau.count else 0.0,
        "torque_rate_mean_abs_nm_s": rate.mean_all(),
        "torque_rate_max_abs_nm_s": rate.max(),
        "torque_high_frequency_energy": band.share(),
        "status_counts": {str(s): int(c) for s, c in sorted(statuses.items())},
        **{f"{key}_max": None if np.isnan(value) else float(value) for key, value in acc.items()},
        "stop_reason": stop[0],
        "stop_step": stop[1],
    }
    if limits is not None:
        out.update(figures)
    return out


class _BandEnergy:
    """The torque's energy above ``cutoff_hz`` over its energy, summed over segments of :data:`SPECTRUM_SEGMENT` steps
    from the first (the last one takes the rest), each segment's mean removed: the same however the log is split."""

    def __init__(self, dt: float, cutoff_hz: float = 10.0) -> None:
        self.dt, self.cutoff_hz, self.rest, self.high, self.total = dt, cutoff_hz, None, 0.0, 0.0

    def add(self, tau: np.ndarray) -> None:
        """The next rows of ``tau``; keeps less than two segments."""
        self.rest = tau if self.rest is None else np.vstack([self.rest, tau])
        while len(self.rest) >= 2 * SPECTRUM_SEGMENT:
            self._segment(self.rest[:SPECTRUM_SEGMENT])
            self.rest = self.rest[SPECTRUM_SEGMENT:]

    def share(self) -> float:
        """The share over all rows added (0 without energy; a segment below 4 steps has none)."""
        if self.rest is not None:
            self._segment(self.rest)
            self.rest = None
        return float(self.high / self.total) if self.total > 0 else 0.0

    def _segment(self, tau: np.ndarray) -> None:
        if len(tau) < 4:
            return
        spectrum = np.abs(np.fft.rfft(tau - tau.mean(axis=0), axis=0)) ** 2
        self.high += float(spectrum[np.fft.rfftfreq(len(tau), self.dt) > self.cutoff_hz].sum())
        self.total += float(spectrum.sum())
