"""The admittance reference, the tip force estimate and the hand-guide scenario (docs/energy.md)."""

from __future__ import annotations

from functools import cache

import numpy as np
import pinocchio as pin
import pytest
from scipy.integrate import solve_ivp

from rcmqp.app.admittance import Admittance, GuideScenario, TipForce
from rcmqp.app.experiments import EXPERIMENTS, BackendChoice, Pulses, Realism, Setup, base_scenario
from rcmqp.app.experiments.hand_guide import CASES, GUIDE_OBSERVER_GAIN, guide_case, hand_push
from rcmqp.exceptions import InvalidInputError
from rcmqp.solvers.observer import DEFAULT_GAIN

REST, TROCAR = np.array([0.3, 0.0, 0.0]), np.array([0.3, 0.0, 0.3])


def constrained_rhs(adm: Admittance, force: np.ndarray):
    """The mode's dynamics as an ODE in (p, v), written independently of the class."""
    def rhs(_, y):
        p, v = y[:3], y[3:]
        f = force - adm.damping * v - adm.stiffness * (p - adm.rest)
        if adm.mode == "attack-angle":
            n = (p - adm.trocar) / np.linalg.norm(p - adm.trocar)
            a = (f - n * n.dot(f)) / adm.mass - v.dot(v) / np.linalg.norm(p - adm.trocar) * n
        elif adm.mode == "insertion":
            a = adm.axis * adm.axis.dot(f) / adm.mass
        else:
            a = f / adm.mass
        return np.concatenate((v, a))
    return rhs


def integrate(adm: Admittance, force: np.ndarray, dts) -> None:
    adm.advance(force, 0.0)
    t = 0.0
    for dt in dts:
        t += dt
        adm.advance(force, t)


@pytest.mark.parametrize("mode", ["3d", "insertion"])
def test_exact_step_matches_the_ode(mode):
    # a constant force: the zero-order-hold step is exact whatever the step lengths (mixed here)
    adm = Admittance(REST, TROCAR, mass=1.5, damping=12.0, stiffness=80.0, mode=mode)
    force = np.array([3.0, -2.0, 1.5])
    dts = [1e-3] * 300 + [7e-3] * 20 + [1e-3] * 60
    integrate(adm, force, dts)
    ode = solve_ivp(constrained_rhs(adm, force), (0.0, sum(dts)), np.concatenate((REST, np.zeros(3))),
                    rtol=1e-11, atol=1e-13)
    assert np.allclose(adm.p, ode.y[:3, -1], atol=1e-10)
    assert np.allclose(adm.v, ode.y[3:, -1], atol=1e-9)
    assert np.allclose(adm.a, constrained_rhs(adm, force)(0, np.concatenate((adm.p, adm.v)))[3:], atol=1e-12)
    if mode == "insertion":  # on the line through the trocar and the rest point
        offset = adm.p - REST
        assert np.linalg.norm(offset - adm.axis * adm.axis.dot(offset)) < 1e-14


def test_attack_angle_stays_on_the_sphere_and_converges():
    force = np.array([3.0, -2.0, 4.0])
    ends = []
    for dt in (1e-3, 5e-4):
        adm = Admittance(REST, TROCAR, mass=1.0, damping=10.0, stiffness=50.0, mode="attack-angle")
        integrate(adm, force, [dt] * round(0.5 / dt))
        assert abs(np.linalg.norm(adm.p - TROCAR) - 0.3) < 1e-14
        assert abs(adm.v.dot(adm.p - TROCAR)) < 1e-14
        ends.append(adm.p)
    ode = solve_ivp(constrained_rhs(adm, force), (0.0, 0.5), np.concatenate((REST, np.zeros(3))),
                    rtol=1e-11, atol=1e-13)
    errors = [np.linalg.norm(p - ode.y[:3, -1]) for p in ends]
    assert errors[0] < 4e-5  # 0.03 mm after 0.5 s at 1 kHz; first order in dt: half the step, half the error
    assert 1.6 < errors[0] / errors[1] < 2.4
    assert np.linalg.norm(ends[1] - REST) > 0.02  # it moved


def test_invalid_admittance_raises():
    with pytest.raises(InvalidInputError, match="mode"):
        Admittance(REST, TROCAR, mode="sideways")
    with pytest.raises(InvalidInputError, match="mass"):
        Admittance(REST, TROCAR, mass=0.0)
    with pytest.raises(InvalidInputError, match="trocar"):
        Admittance(REST, REST)


def tip_and_trocar_jacobians(robot, q, trocar):
    data = robot.model.createData()
    pin.computeJointJacobians(robot.model, data, q)
    pin.updateFramePlacements(robot.model, data)
    j_tip = pin.getFrameJacobian(robot.model, data, robot.frame_id(robot.tip_frame), pin.LOCAL_WORLD_ALIGNED)[:3]
    ref = robot.frame_id(robot.ref_frame)
    j_ref = pin.getFrameJacobian(robot.model, data, ref, pin.LOCAL_WORLD_ALIGNED)
    d = data.oMf[ref].translation - trocar  # v at the trocar point = v_r + ω × (p_c − p_r)
    j_point = j_ref[:3] + np.array([np.cross(d, w) for w in j_ref[3:].T]).T
    return j_tip, data.oMf[ref].rotation[:, :2].T @ j_point


def test_tip_force_separates_the_trocar_reaction():
    scenario = GuideScenario()
    robot = scenario.robot()
    rng = np.random.default_rng(3)
    q = scenario.q0 + rng.normal(0.0, 0.05, robot.n)
    trocar = scenario.trocar_center(robot)
    j_tip, j_c = tip_and_trocar_jacobians(robot, q, trocar)
    force, reaction = np.array([4.0, -2.0, 3.0]), np.array([1.5, -0.7])
    tau = j_tip.T @ force + j_c.T @ reaction
    exact = TipForce(robot, damping=0.0)
    assert np.allclose(exact(q, tau, trocar), force, atol=1e-9)
    assert np.allclose(exact.trocar_reaction, reaction, atol=1e-9)
    # the default damping biases it by about (λ/σ_min)² of the stacked Jacobian
    sigma = np.linalg.svd(np.vstack((j_tip, j_c)), compute_uv=False)[-1]
    bias = np.linalg.norm(TipForce(robot)(q, tau, trocar) - force) / np.linalg.norm(force)
    assert bias < 3 * (1e-3 / sigma) ** 2


# --- the hand-guide runs -------------------------------------------------------------------------

DURATION = 3.0
OBSERVER_GAIN = 1000.0
PUSH = (0.25, 2.5)
"""One sin² push from 0.25 s lasting 2.5 s [s]: peak rate π F/2.5 s."""


@cache
def guided_run(mode: str, source: str = "observer", peak: tuple = (4.0, -3.0, -3.0), ideal: bool = True):
    scenario = GuideScenario(duration=DURATION, tissue_stiffness=300.0, tissue_damping=5.0, mode=mode)
    force = Pulses(((PUSH[0], PUSH[1], peak),))
    realism = Realism.ideal() if ideal else Realism()
    result = guide_case(mode, scenario, realism, source, force, OBSERVER_GAIN if ideal else 500.0)
    return result, result.metrics["guide"]


@cache
def lag_bounds(peak: tuple, gain: float) -> tuple[float, float]:
    """(force error [N], tip error [m]) expected from the observer's lag 1/K_O plus two periods (the estimate
    is read one step late, the push acts one step before it is seen), with the arm's compliance to a tip force
    under the P-law, λ_max(Λ_f J M⁻¹ Jᵀ)/K_P (Λ_f the RCM-projected tip inertia; ≈ 0.15 m/N here)."""
    scenario = GuideScenario()
    controller, _ = scenario.build()
    controller.step(scenario.q0, np.zeros(7), 0.0)
    p = controller.problem
    Jc, J, Minv = p.levels[0].jacobian, p.levels[1].jacobian, p.Minv
    Nc = np.eye(7) - Minv @ Jc.T @ np.linalg.solve(Jc @ Minv @ Jc.T, Jc)
    G = np.linalg.solve(J @ Nc @ Minv @ J.T, J @ Minv @ J.T)
    compliance = max(abs(np.linalg.eigvals(G))) / scenario.kp_tip
    rate = np.pi * np.linalg.norm(peak) / PUSH[1]
    force_error = rate * (1.0 / gain + 2e-3)
    return force_error, compliance * force_error


def test_3d_tip_follows_the_admittance_and_the_trocar_holds():
    result, g = guided_run("3d")
    assert result.metrics.get("stop_reason") is None
    force_bound, tip_bound = lag_bounds((4.0, -3.0, -3.0), OBSERVER_GAIN)
    assert g["force_error_max_n"] < force_bound
    assert g["admittance_peak_mm"] > 30.0  # it moved: F/K = 58 mm at the peak, filtered by the dynamics
    assert g["tip_vs_admittance_max_mm"] < tip_bound * 1e3
    assert g["rcm_residual_max_mm"] < 0.1


@pytest.mark.parametrize(("mode", "key"),
                         [("insertion", "off_shaft_line_max_mm"), ("attack-angle", "off_sphere_max_mm")])
def test_each_mode_moves_the_tip_in_its_subspace(mode, key):
    _, g = guided_run(mode)
    _, tip_bound = lag_bounds((4.0, -3.0, -3.0), OBSERVER_GAIN)
    assert g["tip_excursion_max_mm"] > 10.0
    assert g[key] < 0.1 * g["tip_excursion_max_mm"]
    assert g["tip_vs_admittance_max_mm"] < tip_bound * 1e3
    assert g["rcm_residual_max_mm"] < 0.1


def test_with_a_sensor_the_push_is_cancelled_at_once():
    """The measured force's torque is compensated in the period it acts and kept out of the observer's estimate: no
    lag budget is left, only the tip level's tracking of the moving reference (about the ideal spiral's tracking
    error, 0.03–0.05 mm); measured 0.036 mm (0.89 mm when the observer still carried the push) on 55 mm."""
    _, sensed = guided_run("3d", source="sensor")
    _, estimated = guided_run("3d")
    assert sensed["admittance_peak_mm"] > 30.0
    assert sensed["tip_vs_admittance_max_mm"] < 0.1 < 0.5 * estimated["tip_vs_admittance_max_mm"]
    assert sensed["rcm_residual_max_mm"] < 0.01  # measured 0.0002 mm (0.046 mm before)


def test_without_a_force_the_arm_stays():
    _, g = guided_run("3d", peak=(0.0, 0.0, 0.0))
    assert g["tip_excursion_max_mm"] < 1e-3
    # with friction, model error, noise and delay and the estimate off, too (the estimate's noise alone, about
    # 0.7 N RMS at K_O = 500 1/s, lets the tip wander 0.5 mm: docs/energy.md)
    _, g = guided_run("3d", source="off", peak=(0.0, 0.0, 0.0), ideal=False)
    assert g["tip_excursion_max_mm"] < 0.01


def test_with_the_estimate_off_the_push_does_not_move_the_tip_reference():
    # the observer still compensates the push; the tip leaves rest only by what the lag lets through
    _, g = guided_run("3d", source="off")
    _, tip_bound = lag_bounds((4.0, -3.0, -3.0), OBSERVER_GAIN)
    assert g["tip_excursion_max_mm"] < tip_bound * 1e3
    assert g["tip_excursion_max_mm"] < 0.1 * guided_run("3d")[1]["tip_excursion_max_mm"]


def test_with_model_error_friction_noise_and_delay():
    # +10 % masses, joint friction, encoder noise, one period of delay, K_O = 500 1/s: the estimate is off by
    # the friction and inertia the model does not explain (≈ 1.5 N here; docs/energy.md), so looser bounds
    result, g = guided_run("3d", ideal=False)
    assert result.metrics.get("stop_reason") is None
    assert g["force_error_max_n"] < 2.0
    assert g["tip_vs_admittance_max_mm"] < 0.15 * g["admittance_peak_mm"]
    assert g["rcm_residual_max_mm"] < 0.15


@pytest.mark.parametrize("gain", [GUIDE_OBSERVER_GAIN, DEFAULT_GAIN])
def test_the_experiments_first_push_holds_the_trocar_at_its_observer_gain(gain):
    """The experiment's first push (5 N along x, 2–6 s of 20 s; its steepest rise at 3 s), default realism: the part
    of the push the compensation lags behind moves the shaft at the trocar, 0.15 mm at K_O = 200 1/s, 0.06 mm at
    the experiment's 500 1/s."""
    scenario = GuideScenario(duration=5.0, tissue_stiffness=300.0, tissue_damping=5.0)
    result = guide_case("3d", scenario, Realism(), "observer", hand_push(5.0, 20.0), gain)
    rcm = result.metrics["guide"]["rcm_residual_max_mm"]
    assert (rcm < 0.1) == (gain == GUIDE_OBSERVER_GAIN), rcm


@pytest.mark.parametrize(("name", "solver"), [("closed-form-compiled", None), ("qp", "proxsuite")])
def test_every_backend_follows_the_same_reference(name, solver):
    # the admittance is the tip task's reference: a compiled step and a QP take it as the closed form does
    scenario = GuideScenario(duration=1.0, tissue_stiffness=300.0, tissue_damping=5.0)
    force = Pulses(((0.1, 0.8, (4.0, -3.0, -3.0)),))
    tips = [guide_case(b, scenario, Realism.ideal(), "observer", force, OBSERVER_GAIN,
                       BackendChoice(b, s).build(scenario.robot())).arrays["p_tip"]
            for b, s in (("closed-form", None), (name, solver))]
    assert np.linalg.norm(tips[0][-1] - tips[0][0]) > 5e-3
    assert np.abs(tips[1] - tips[0]).max() < 1e-9


@pytest.mark.parametrize("duration", [5.0, 20.0])
def test_hand_pushes_scale_with_the_duration(duration):
    t = np.linspace(0.0, duration, 4001)
    f = np.array([hand_push(5.0, duration)(x) for x in t])
    for axis, (start, stop) in enumerate(((0.1, 0.3), (0.4, 0.6), (0.7, 0.9))):
        inside = (t >= start * duration) & (t <= stop * duration)
        assert np.abs(f[inside, axis]).max() == pytest.approx(5.0, rel=1e-3)
        assert np.all(f[~inside, axis] == 0.0)


def test_the_experiment_writes_every_case(tmp_path):
    setup = Setup(base=base_scenario(duration=0.4), out=tmp_path, realism=Realism.ideal(), progress=False)
    outcome = EXPERIMENTS["hand-guide"](setup)
    assert set(outcome.runs) == set(CASES)
    assert all((tmp_path / case / "admittance.png").is_file() for case in CASES)
    assert "tip_vs_admittance_max_mm" in (tmp_path / "summary.md").read_text()
