"""Closed-loop comparison of the P-law and the paper's baselines without MuJoCo.

Perfect model, no tissue: the rigid-body dynamics are integrated with pinocchio's forward
dynamics (``pin.aba``) and a semi-implicit Euler step at dt = 1 ms over the 20 s spiral, trocar at
α = 0.5 (insertion depth α·L from the tip). Prints, per controller: mean |RCM residual| [mm],
mean |tip error| [mm], peak |τ − g| [N m], mean |d(τ − g)/dt| [N m/s] and the final joint drift.

Run: ``python benchmarks/baselines_aba.py [--duration 20] [--alpha 0.5] [--json out.json]``
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import pinocchio as pin

from rcmqp import RCM, Controller, NullSpaceImpedance, RobotModel, TaskStack, TipTracking
from rcmqp.app.trajectory import FixedPoint, Spiral, TrapezoidalProfile
from rcmqp.model.robot import PANDA_READY_Q
from rcmqp.model.terms import ModelTerms
from rcmqp.solvers.base import Backend
from rcmqp.solvers.baselines.udwadia_kalaba import UdwadiaKalaba
from rcmqp.solvers.baselines.z_approach import ZApproach
from rcmqp.solvers.closed_form import ClosedForm


def make_stack(
    robot: RobotModel, q0: np.ndarray, alpha: float, duration: float, residual: str, offset: float = 0.0
) -> TaskStack:
    """RCM (trocar α·L from the tip, moved ``offset`` [m] along world x off the shaft), spiral tip
    tracking and null-space impedance at q0."""
    terms = ModelTerms(robot)
    fr, ft = terms.require(robot.ref_frame), terms.require(robot.tip_frame)
    terms.update(q0, np.zeros(robot.n), 0.0)
    pr, pt = terms.frame(fr).position, terms.frame(ft).position
    trocar = FixedPoint(pt + alpha * (pr - pt) + np.array([offset, 0.0, 0.0]))
    spiral = Spiral(pt, profile=TrapezoidalProfile(duration))
    return TaskStack([RCM(trocar, residual=residual), TipTracking(spiral), NullSpaceImpedance()])


def run(
    backend: Backend,
    residual: str,
    duration: float = 20.0,
    alpha: float = 0.5,
    dt: float = 1e-3,
    offset: float = 0.0,
    model_scale: float = 1.0,
) -> dict:
    """Simulate one controller; returns the metrics (``diverged_at_s`` if the state blew up).

    offset [m]: initial trocar offset off the shaft; model_scale: the controller's model has all
    link and tool masses/inertias scaled by this factor (1 = perfect model).
    """
    robot = RobotModel.panda()
    ctrl_robot = robot if model_scale == 1.0 else robot.with_scaled_masses(model_scale, model_scale)
    q = PANDA_READY_Q.copy()
    dq = np.zeros(robot.n)
    ctrl = Controller(ctrl_robot, make_stack(robot, q, alpha, duration, residual, offset), backend=backend)
    ctrl.reset(q)
    data = robot.model.createData()
    steps = round(duration / dt)
    rcm, tip, tau_ng = np.full(steps, np.nan), np.full(steps, np.nan), np.full((steps, robot.n), np.nan)
    diverged_at = None
    for k in range(steps):
        t = k * dt
        tau = ctrl.step(q, dq, t)
        p = ctrl.problem
        rcm[k] = np.linalg.norm(p.levels[0].rows.error)
        tip[k] = np.linalg.norm(p.levels[1].rows.error)
        tau_ng[k] = tau - pin.computeGeneralizedGravity(robot.model, data, q)
        ddq = pin.aba(robot.model, data, q, dq, tau)
        dq = dq + dt * ddq
        q = pin.integrate(robot.model, q, dq * dt)
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(dq))) or rcm[k] > 0.5 or np.abs(dq).max() > 1e3:
            diverged_at = t
            break
    n_ok = k + 1 if diverged_at is None else k
    rate = np.abs(np.diff(tau_ng[:n_ok], axis=0)) / dt
    return {
        "mean_rcm_mm": float(np.mean(rcm[:n_ok]) * 1e3),
        "max_rcm_mm": float(np.max(rcm[:n_ok]) * 1e3),
        "mean_tip_mm": float(np.mean(tip[:n_ok]) * 1e3),
        "max_tip_mm": float(np.max(tip[:n_ok]) * 1e3),
        "peak_tau_nm": float(np.max(np.abs(tau_ng[:n_ok]))),
        "mean_abs_tau_nm": float(np.mean(np.abs(tau_ng[:n_ok]))),
        "mean_tau_rate_nms": float(np.mean(rate)) if len(rate) else float("nan"),
        "max_tau_rate_nms": float(np.max(rate)) if len(rate) else float("nan"),
        "final_joint_offset_rad": float(np.max(np.abs(q - PANDA_READY_Q))) if diverged_at is None else float("nan"),
        "diverged_at_s": diverged_at,
    }


CONTROLLERS = {
    "P": (ClosedForm, {}, "2d"),
    "Z": (ZApproach, {}, "2d"),
    "Z-backward": (ZApproach, {"derivative": "backward"}, "2d"),
    "Z-continuation": (ZApproach, {"basis": "continuation", "derivative": "backward"}, "2d"),
    "Z-svd": (ZApproach, {"basis": "svd", "derivative": "backward"}, "2d"),
    "UK": (UdwadiaKalaba, {}, "3d"),
    "UK-original": (UdwadiaKalaba, {"original": True}, "3d"),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=20.0)
    parser.add_argument("--alpha", type=float, default=0.5)
    parser.add_argument("--controllers", default=",".join(CONTROLLERS))
    parser.add_argument("--offset-mm", type=float, default=0.0, help="initial trocar offset off the shaft [mm]")
    parser.add_argument("--model-scale", type=float, default=1.0, help="controller's mass scale (1 = perfect)")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    results = {}
    for name in args.controllers.split(","):
        cls, kwargs, residual = CONTROLLERS[name]
        start = time.perf_counter()
        backend, offset = cls(**kwargs), args.offset_mm * 1e-3
        results[name] = run(backend, residual, args.duration, args.alpha, offset=offset, model_scale=args.model_scale)
        results[name]["wall_s"] = time.perf_counter() - start
        print(name, json.dumps({k: (round(v, 5) if isinstance(v, float) else v) for k, v in results[name].items()}))
    header = "| controller | mean RCM [mm] | mean tip [mm] | peak abs(tau-g) [Nm] | mean abs(dtau/dt) [Nm/s] |"
    print("\n" + header + "\n|---|---|---|---|---|")
    for name, r in results.items():
        note = f" diverged at {r['diverged_at_s']} s" if r["diverged_at_s"] is not None else ""
        print(f"| {name} | {r['mean_rcm_mm']:.3g} | {r['mean_tip_mm']:.3g} | {r['peak_tau_nm']:.4g} "
              f"| {r['mean_tau_rate_nms']:.4g} |{note}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results, fh, indent=2)


if __name__ == "__main__":
    main()
