"""Summary numbers of a run (SI units), as written to ``metrics.json``."""

from __future__ import annotations

import numpy as np


def _list(x: np.ndarray) -> list[float]:
    return [float(v) for v in np.atleast_1d(x)]


def lateral_rcm(log: dict[str, np.ndarray]) -> np.ndarray:
    """The RCM residual's two lateral components [m] (trocar offset across the shaft, r-frame x, y),
    the same shape for every controller: the 3D residual's along-shaft component is zero by
    construction, so dropping it loses nothing."""
    return log["rcm_residual"][:, :2]


def high_frequency_energy(tau: np.ndarray, dt: float, cutoff_hz: float = 10.0) -> float:
    """Share of the torque signal's energy above ``cutoff_hz`` (mean removed), in [0, 1]."""
    if len(tau) < 4:
        return 0.0
    centered = tau - tau.mean(axis=0)
    spectrum = np.abs(np.fft.rfft(centered, axis=0)) ** 2
    freqs = np.fft.rfftfreq(len(tau), dt)
    total = spectrum.sum()
    return float(spectrum[freqs > cutoff_hz].sum() / total) if total > 0 else 0.0


def limit_violations(log: dict[str, np.ndarray], dt: float, tau_max: np.ndarray, rate_max: np.ndarray) -> dict:
    """Largest excess of the full torque (command + model gravity) over ±tau_max [N m] and of the
    command's rate (without gravity: what the robot rate-limits) over rate_max [N m/s]; zero when
    the limits were held."""
    full = log["tau"] + log["gravity"]
    command = log["tau"]
    rate = np.abs(np.diff(command, axis=0)) / dt if len(command) > 1 else np.zeros((0, command.shape[1]))
    return {
        "max_torque_limit_violation_nm": float(max(0.0, (np.abs(full) - tau_max).max())),
        "max_torque_rate_violation_nm_s": float(max(0.0, (rate - rate_max).max())) if len(rate) else 0.0,
    }


def joint_limit_figures(log: dict[str, np.ndarray], q_min: np.ndarray, q_max: np.ndarray, dq_max: np.ndarray) -> dict:
    """``max_joint_velocity_ratio``: the largest |q̇_i| / q̇_max,i over joints and steps (≤ 1 when
    the velocity limits were held); ``max_joint_position_violation_rad``: the largest excursion of
    q beyond q_min..q_max [rad] (0 when the position limits were held). From the logged
    (measured) state."""
    q, dq = log["q"], log["dq"]
    if len(q) == 0:
        return {"max_joint_velocity_ratio": 0.0, "max_joint_position_violation_rad": 0.0}
    beyond = np.maximum(q - q_max, q_min - q)
    return {
        "max_joint_velocity_ratio": float((np.abs(dq) / dq_max).max()),
        "max_joint_position_violation_rad": float(max(0.0, beyond.max())),
    }


def summarize(log: dict[str, np.ndarray], dt: float, wall_time: float, controller: str, alpha: float) -> dict:
    """Metrics of a logged run. Torques are the commands, i.e. without gravity; the RCM residual is
    its two lateral components (:func:`lateral_rcm`) for every controller. ``stop_reason`` and
    ``stop_step`` say why and when the safety layer stopped the run early (None: it ran to the end)."""
    tau = log["tau"]
    rate = np.diff(tau, axis=0) / dt if len(tau) > 1 else np.zeros_like(tau)
    status, counts = np.unique(log["status"], return_counts=True)
    step_us = log["compute_time"] * 1e6
    rcm = lateral_rcm(log)
    return {
        "controller": controller,
        "alpha": alpha,
        "steps": len(tau),
        "wall_time_s": float(wall_time),
        "control_step_median_us": float(np.median(step_us)),
        "control_step_p99_us": float(np.percentile(step_us, 99)),
        "control_step_max_us": float(step_us.max()),
        "tip_error_mean_abs_m": _list(np.abs(log["tip_error"]).mean(axis=0)),
        "tip_error_max_abs_m": float(np.abs(log["tip_error"]).max()),
        "rcm_residual_mean_abs_m": _list(np.abs(rcm).mean(axis=0)),
        "rcm_residual_max_abs_m": float(np.abs(rcm).max()),
        "torque_mean_abs_nm": float(np.abs(tau).mean()),
        "torque_mean_abs_per_joint_nm": _list(np.abs(tau).mean(axis=0)),
        "torque_peak_nm": float(np.abs(tau).max()),
        "torque_peak_per_joint_nm": _list(np.abs(tau).max(axis=0)),
        "torque_sum_abs_nm": float(np.abs(tau).sum()),
        "torque_rate_mean_abs_nm_s": float(np.abs(rate).mean()),
        "torque_rate_max_abs_nm_s": float(np.abs(rate).max()) if len(rate) else 0.0,
        "torque_high_frequency_energy": high_frequency_energy(tau, dt),
        "status_counts": {str(s): int(c) for s, c in zip(status, counts, strict=True)},
        "constraint_acc_error_max": _nanmax(log["constraint_acc_error"]),
        "task_acc_error_max": _nanmax(log["task_acc_error"]),
        "stop_reason": str(log["stop_reason"]) if "stop_reason" in log else None,
        "stop_step": int(log["stop_step"]) if "stop_step" in log else None,
    }


def _nanmax(x: np.ndarray) -> float | None:
    if x.size == 0 or np.all(np.isnan(x)):
        return None
    return float(np.nanmax(np.abs(x)))


def run_metrics(log: dict[str, np.ndarray], dt: float, wall_time: float, controller: str, alpha: float,
                limits) -> dict:
    """:func:`summarize` plus the limit figures against ``limits`` (a JointLimits): what every run
    writes to metrics.json, in simulation, in the experiments and on the robot."""
    metrics = summarize(log, dt, wall_time, controller, alpha)
    metrics.update(limit_violations(log, dt, limits.tau_max, limits.tau_rate_max))
    metrics.update(joint_limit_figures(log, limits.q_min, limits.q_max, limits.dq_max))
    return metrics
