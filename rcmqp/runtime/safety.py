"""The safety layer between a controller and a robot, applied to every command (also in simulation):
finite guard, ramp-in, torque bounds, torque-rate limit, task-space monitor, watchdog (docs/robot.md)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rcmqp.exceptions import InvalidInputError, RcmqpError
from rcmqp.limits.joint_limits import FR3_LIMITS, per_joint

_FLOAT = np.dtype(float)

DEFAULT_RAMP_TIME = 0.5
"""Default ramp-in time [s] on the robot and in the dry run: 500 control steps at 1 kHz."""

DEFAULT_STEP_BUDGET = 1e-3
"""Default compute budget of one control step [s] (the FR3 control period)."""

DEFAULT_RCM_THRESHOLD = 5e-3
"""Default stop threshold of the RCM residual [m] (5 mm; see docs/robot.md)."""


class SafetyStop(RcmqpError):
    """The safety layer stopped the loop (the command ramped to zero): ``reason``, ``step`` (0-based)
    and ``log_path``, where the log so far was written (or None)."""

    def __init__(self, reason: str, step: int, log_path=None) -> None:
        self.reason = reason
        self.step = step
        self.log_path = log_path
        where = f"; log so far in {log_path}" if log_path is not None else ""
        super().__init__(f"safety stop at step {step}: {reason}{where}")


TIMING_BIN = 1e-7
"""Width of a timing histogram bin [s]: percentiles are exact to this (0.1 µs)."""

TIMING_BINS = 100_000
"""Bins of a timing histogram (10 ms; longer samples share the last bin, the maximum stays exact)."""

_PER_BIN = 1.0 / TIMING_BIN


class TimingStats:
    """Median, p99 and maximum of timing samples [s] in a fixed histogram of :data:`TIMING_BIN`, O(1) per sample."""

    def __init__(self) -> None:
        self.counts = [0] * TIMING_BINS
        self.sums = [0.0] * TIMING_BINS
        self.low, self.high = math.inf, -math.inf

    def add(self, x: float) -> None:
        i = int(x * _PER_BIN)
        if i >= TIMING_BINS:
            i = TIMING_BINS - 1
        self.counts[i] += 1
        self.sums[i] += x
        if x > self.high:
            self.high = x
        if x < self.low:
            self.low = x

    def add_all(self, x: np.ndarray) -> None:
        """Add the samples ``x`` [s] (NaN ones are left out)."""
        x = x[np.isfinite(x)]
        if not len(x):
            return
        bins = np.minimum((x * _PER_BIN).astype(np.int64).clip(0), TIMING_BINS - 1)
        self.counts = (np.asarray(self.counts) + np.bincount(bins, minlength=TIMING_BINS)).tolist()
        self.sums = (np.asarray(self.sums) + np.bincount(bins, weights=x, minlength=TIMING_BINS)).tolist()
        self.low, self.high = min(self.low, float(x.min())), max(self.high, float(x.max()))

    def stats_us(self, of_distance_to_median: bool = False) -> dict[str, float | None]:
        """Median, p99 and max [µs]; of |x − median| with ``of_distance_to_median`` (the jitter)."""
        counts = np.asarray(self.counts)
        used = np.flatnonzero(counts)
        if not len(used):
            return {"median_us": None, "p99_us": None, "max_us": None}
        counts, means, high = counts[used], np.asarray(self.sums)[used] / counts[used], self.high  # bins' means [s]
        if of_distance_to_median:
            median = _percentile(counts, means, 50.0)
            means = np.abs(means - median)
            order = np.argsort(means, kind="stable")
            counts, means = counts[order], means[order]
            high = max(self.high - median, median - self.low)
        return {"median_us": _percentile(counts, means, 50.0) * 1e6, "p99_us": _percentile(counts, means, 99.0) * 1e6,
                "max_us": high * 1e6}


def _percentile(counts: np.ndarray, values: np.ndarray, q: float) -> float:
    """The q-th percentile of samples given as sorted ``values`` with their ``counts`` (nearest rank)."""
    rank = q / 100.0 * (counts.sum() - 1)
    return float(values[np.searchsorted(np.cumsum(counts), rank, side="right")])


def _all_finite(x: np.ndarray) -> bool:
    """Whether every element of x is finite (the slow paths' test, after a sum test failed)."""
    return bool(np.isfinite(np.asarray(x, dtype=float)).all())


def _frozen(x: np.ndarray) -> np.ndarray:
    """An own read-only copy of ``x`` (limits the filter keeps as floats, so they may not change)."""
    x = np.array(x)
    x.flags.writeable = False
    return x


@dataclass(frozen=True)
class TaskSpaceMonitor:
    """Stop when the RCM residual norm exceeds ``rcm_threshold`` [m] or the tool tip [m] leaves the
    world box ``tip_lower``…``tip_upper`` (None: not checked)."""

    rcm_threshold: float | None = DEFAULT_RCM_THRESHOLD
    tip_lower: tuple[float, float, float] | None = None
    tip_upper: tuple[float, float, float] | None = None

    def __post_init__(self) -> None:
        if self.rcm_threshold is not None and not (math.isfinite(self.rcm_threshold) and self.rcm_threshold > 0):
            raise InvalidInputError(f"TaskSpaceMonitor.rcm_threshold must be positive [m], got {self.rcm_threshold}")
        if (self.tip_lower is None) != (self.tip_upper is None):
            raise InvalidInputError("TaskSpaceMonitor: give both tip_lower and tip_upper, or neither")
        if self.tip_lower is not None:
            lower, upper = np.asarray(self.tip_lower, dtype=float), np.asarray(self.tip_upper, dtype=float)
            if (lower.shape != (3,) or upper.shape != (3,) or not np.all(np.isfinite(lower) & np.isfinite(upper))
                    or np.any(lower >= upper)):
                raise InvalidInputError(f"TaskSpaceMonitor: tip_lower / tip_upper must be finite (3,) [m], tip_lower "
                                        f"below tip_upper on every axis, got {self.tip_lower} and {self.tip_upper}")

    def check(self, rcm_residual: np.ndarray | None, tip: np.ndarray | None) -> str | None:
        """Reason to stop for this RCM residual [m] and tip position [m] (None: not known), else None."""
        if self.rcm_threshold is not None and rcm_residual is not None:
            norm = math.hypot(*rcm_residual.tolist())
            if not norm <= self.rcm_threshold:  # also stops on NaN
                return (f"RCM residual {norm * 1e3:.2f} mm above the monitor threshold "
                        f"{self.rcm_threshold * 1e3:.2f} mm")
        if self.tip_lower is not None and tip is not None:
            if not (np.all(tip >= self.tip_lower) and np.all(tip <= self.tip_upper)):
                return (f"tool tip at {np.round(tip, 4).tolist()} m outside the monitor box "
                        f"[{list(self.tip_lower)}, {list(self.tip_upper)}] m")
        return None

    def describe(self) -> dict:
        """JSON-ready settings."""
        return {"rcm_threshold_m": self.rcm_threshold,
                "tip_lower_m": None if self.tip_lower is None else list(self.tip_lower),
                "tip_upper_m": None if self.tip_upper is None else list(self.tip_upper)}


class SafetyLayer:
    """Per-joint tau_max [N m] and tau_rate_max [N m/s] (default the FR3's), ramp_time [s] (0: off),
    step_budget [s] of the watchdog and the task-space ``monitor`` (None: off); :meth:`reset` before a run."""

    def __init__(
        self,
        tau_max: np.ndarray | None = None,
        tau_rate_max: np.ndarray | None = None,
        ramp_time: float = DEFAULT_RAMP_TIME,
        step_budget: float = DEFAULT_STEP_BUDGET,
        monitor: TaskSpaceMonitor | None = TaskSpaceMonitor(),  # frozen: one default instance is safe to share
    ) -> None:
        self._tau_max = _frozen(per_joint("SafetyLayer", "tau_max", FR3_LIMITS.tau_max if tau_max is None else tau_max))
        self._tau_rate_max = _frozen(per_joint("SafetyLayer", "tau_rate_max", FR3_LIMITS.tau_rate_max
                                               if tau_rate_max is None else tau_rate_max, self.n))
        if not ramp_time >= 0:
            raise InvalidInputError(f"SafetyLayer: ramp_time must be >= 0 [s], got {ramp_time}")
        if not step_budget > 0:
            raise InvalidInputError(f"SafetyLayer: step_budget must be positive [s], got {step_budget}")
        if monitor is not None and not isinstance(monitor, TaskSpaceMonitor):
            raise InvalidInputError(f"SafetyLayer: monitor must be a TaskSpaceMonitor or None, got {monitor!r}")
        self._neg_tau_max = -self.tau_max
        self._shape = self.tau_max.shape
        self.ramp_time = float(ramp_time)
        self.step_budget = float(step_budget)
        self.monitor = monitor
        self.reset()

    @classmethod
    def from_limits(cls, limits=FR3_LIMITS, **kwargs) -> SafetyLayer:
        """A layer with the torque and torque-rate limits of a :class:`~rcmqp.limits.joint_limits.JointLimits`."""
        limits.complete("SafetyLayer", ("tau_max", "tau_rate_max"))  # a missing one is not the FR3's
        return cls(limits.tau_max, limits.tau_rate_max, **kwargs)

    @property
    def tau_max(self) -> np.ndarray:
        """Per-joint torque bound [N m] on τ = command + gravity (read-only: the fast path keeps it as floats)."""
        return self._tau_max

    @property
    def tau_rate_max(self) -> np.ndarray:
        """Per-joint bound [N m/s] on the command's rate (read-only)."""
        return self._tau_rate_max

    @property
    def n(self) -> int:
        return len(self.tau_max)

    def reset(self) -> None:
        """Forget the previous command (it is zero again) and all counters."""
        self._previous = [0.0] * self.n  # the previous command [N m] as floats (what the fast path reads)
        self._zeros = np.zeros(self.n)
        self._step_dt: float | None = None  # the rate step tau_rate_max·dt [N m] of the last dt
        self._step = np.zeros(self.n)
        self._limits: list[tuple[float, float, float]] = []  # per joint (−tau_max, tau_max, rate step) as floats
        self.steps = 0
        self.rate_limited_steps = 0
        self.clipped_steps = 0
        self.changed_steps = 0  # clipped, rate-limited or both
        self.overruns = 0
        self.stop_reason: str | None = None
        self.stop_step: int | None = None
        # per-step timing [s] (perf_counter): compute = read returned → write called, busy = all Python-side work
        # of the step but read/write, period = between consecutive returns of read; wall = the periods' sum
        self.compute, self.busy, self.period, self.wall = TimingStats(), TimingStats(), TimingStats(), 0.0

    @property
    def previous(self) -> np.ndarray:
        """The last command [N m] (zero before the first), as a new array."""
        return np.array(self._previous)

    @previous.setter
    def previous(self, command: np.ndarray) -> None:
        command = np.asarray(command, dtype=float)
        if command.shape != self._shape or not np.all(np.isfinite(command)):  # the filter would return NaN
            raise InvalidInputError(f"SafetyLayer.previous must be a finite command of shape {self._shape}, "
                                    f"got {command!r}")
        self._previous = command.tolist()

    def ramp(self, k: int, dt: float) -> float:
        """Ramp-in scale in [0, 1] of step ``k`` (time k·dt [s] since the start)."""
        if self.ramp_time == 0:
            return 1.0
        x = k * dt / self.ramp_time
        return 1.0 if x >= 1.0 else 0.5 * (1.0 - np.cos(np.pi * x))

    def check_state(self, q: np.ndarray, dq: np.ndarray, t: float) -> str | None:
        """Reason to stop if the state read from the robot is not finite, else None."""
        if not (_all_finite(q) and _all_finite(dq) and math.isfinite(t)):
            return f"non-finite robot state (q={q!r}, dq={dq!r}, t={t!r})"
        return None

    def filter(self, command: np.ndarray, k: int, dt: float, gravity: np.ndarray | None = None) -> np.ndarray:
        """The safe ``command`` [N m, without gravity] at step ``k``, period ``dt`` [s], with the robot adding
        ``gravity`` [N m] (None: zero); raises :class:`SafetyStop` on a non-finite or mis-shaped one."""
        if type(command) is not np.ndarray or command.dtype is not _FLOAT:  # as float64 (itself if it is)
            command = np.asarray(command, dtype=float)
        shape = self._shape
        if command.shape != shape:
            raise SafetyStop(f"command has shape {command.shape}, expected {shape}", k)
        g = (self._zeros if gravity is None else gravity if type(gravity) is np.ndarray and gravity.dtype is _FLOAT
             else np.asarray(gravity, dtype=float))
        values, g_values = command.tolist(), g.tolist()
        # one finite test for both in the usual case (NaN and ±inf propagate into a sum), the separate ones say which
        if g.shape != shape or not math.isfinite(sum(values) + sum(g_values)):
            if not _all_finite(command):
                raise SafetyStop(f"non-finite command from the controller: {command!r}", k)
            if g.shape != shape or not _all_finite(g):
                raise SafetyStop(f"non-finite or mis-shaped gravity torque: {g!r}", k)
        scale = 1.0 if self.ramp_time == 0 else self.ramp(k, dt)
        scaled = command if scale == 1.0 else scale * command  # 1.0 * x is x, bit for bit
        if dt != self._step_dt:
            if not 0 < dt < math.inf:  # a negative step drove the command away, a NaN one made it NaN
                raise InvalidInputError(f"SafetyLayer: dt must be a positive, finite period [s], got {dt!r}")
            self._step, self._step_dt = self.tau_rate_max * dt, dt
            per_joint = zip(self._neg_tau_max.tolist(), self.tau_max.tolist(), self._step.tolist(), strict=True)
            self._limits = list(per_joint)
        # the usual step binds no limit: each joint within its torque bounds and its rate step, the
        # same float tests as the clips below (which then return the command itself, bit for bit),
        # on Python floats: cheaper than eight ufunc calls on 7-vectors
        if scale != 1.0:
            values = scaled.tolist()
        for x, g_i, p, (low, high, s) in zip(values, g_values, self._previous, self._limits, strict=True):
            if not (low - g_i <= x <= high - g_i and p - s <= x <= p + s):
                break
        else:
            self._previous = values
            self.steps += 1
            return scaled.copy()
        previous, step = self.previous, self._step
        # np.minimum(np.maximum(x, low), high) is np.clip for finite x, without clip's wrapper cost
        bounded = np.minimum(np.maximum(scaled, self._neg_tau_max - g), self.tau_max - g)
        limited = np.minimum(np.maximum(bounded, previous - step), previous + step)
        # the same bytes are the same numbers (only where they differ does the comparison decide)
        clipped = bounded.tobytes() != scaled.tobytes() and bool((bounded != scaled).any())
        rate_limited = limited.tobytes() != bounded.tobytes() and bool((limited != bounded).any())
        self.clipped_steps += clipped
        self.rate_limited_steps += rate_limited
        self.changed_steps += clipped or rate_limited
        self._previous = limited.tolist()
        self.steps += 1
        return limited

    def stop_sequence(self, dt: float) -> list[np.ndarray]:
        """Commands from the last sent one to exactly zero at the torque-rate limit (``[zeros]`` if it
        was near zero); the previous command becomes zero."""
        step, previous = self.tau_rate_max * dt, self.previous
        count = max(1, int(np.ceil(np.max(np.abs(previous) / step))))
        commands = [previous * (1.0 - (i + 1) / count) for i in range(count)]
        commands[-1] = np.zeros(self.n)
        self.previous = np.zeros(self.n)
        return commands

    def changes(self, keeps_limits: bool) -> str:
        """How often the command was changed so far ('' if never), and, unless the controller ``keeps_limits``
        itself, the advice to use one that does: what a stop's reason adds."""
        if not self.changed_steps:
            return ""
        advice = "" if keeps_limits else ": the controller does not keep the limits itself, try --backend qp"
        return (f"; the safety layer changed the command on {self.changed_steps} of {self.steps} steps "
                f"({self.clipped_steps} clipped, {self.rate_limited_steps} rate-limited){advice}")

    def watch(self, compute: float, busy: float, period: float | None) -> None:
        """Watchdog: record one step's timing [s]; count it as an overrun if ``busy`` > budget."""
        self.compute.add(compute)
        self.busy.add(busy)
        if period is not None:
            self.period.add(period)
            self.wall += period
        if busy > self.step_budget:
            self.overruns += 1

    def report(self) -> dict:
        """Summary of the run so far (JSON-ready): counters, stop reason, timing stats [µs]."""
        return {
            **{key: getattr(self, key) for key in ("steps", "stop_reason", "stop_step")},
            "ramp_time_s": self.ramp_time,
            "monitor": None if self.monitor is None else self.monitor.describe(),
            **{key: getattr(self, key) for key in ("rate_limited_steps", "clipped_steps", "changed_steps")},
            "step_budget_us": self.step_budget * 1e6,
            "watchdog_overruns": self.overruns,
            **{key: getattr(self, key).stats_us() for key in ("compute", "busy", "period")},
            "period_jitter": self.period.stats_us(of_distance_to_median=True),
        }
