"""The paper's experiments as scenarios: RCM reconstruction, flange push with/without observer,
moving trocar with/without feed-forward, Table I output and the CLI hooks."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from rcmqp.app.experiments import (
    PAPER_TABLE_I,
    BodyPush,
    Pulses,
    PushPull,
    Realism,
    base_scenario,
    case_scenario,
    simulate_case,
)
from rcmqp.app.plots import reconstruct_rcm
from rcmqp.cli.experiments import realism_from
from rcmqp.cli.main import build_parser, main
from rcmqp.solvers.observer import DEFAULT_GAIN


def test_reconstructed_rcm_is_the_trocar_projected_on_the_shaft():
    rng = np.random.default_rng(1)
    L = 0.59
    p_r = rng.normal(size=(5, 3))
    axis = rng.normal(size=(5, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    p_t = p_r + L * axis
    on_shaft = p_r + 0.3 * axis
    np.testing.assert_allclose(reconstruct_rcm(p_r, p_t, on_shaft, L), on_shaft, atol=1e-12)
    lateral = np.cross(axis, rng.normal(size=(5, 3)))
    np.testing.assert_allclose(reconstruct_rcm(p_r, p_t, on_shaft + lateral, L), on_shaft, atol=1e-12)


def test_force_profiles():
    bump = Pulses(((1.0, 2.0, (4.0, 0.0, 0.0)),))
    np.testing.assert_allclose(bump(2.0), [4.0, 0.0, 0.0])
    np.testing.assert_allclose(bump(0.5), 0.0)
    pp = PushPull((1.0, 2.0, 0.0), 0.25, 1.0, 9.0, ramp=0.5)
    np.testing.assert_allclose(pp(2.0), [1.0, 2.0, 0.0], atol=1e-12)  # sin(π/2), faded in
    np.testing.assert_allclose(pp(10.0), 0.0)


def test_flange_push_errors_smaller_with_observer_compensation():
    scenario = replace(base_scenario(2.0, turns=0.5), alpha=0.5)
    push = [BodyPush("panda_link8", Pulses(((0.4, 1.2, (8.0, 0.0, 0.0)),)))]
    off = simulate_case("off", scenario, Realism(), None, push, progress=False).metrics
    push = [BodyPush("panda_link8", Pulses(((0.4, 1.2, (8.0, 0.0, 0.0)),)))]
    on = simulate_case("on", scenario, Realism(), DEFAULT_GAIN, push, progress=False).metrics
    assert np.mean(on["tip_error_mean_abs_m"]) < 0.5 * np.mean(off["tip_error_mean_abs_m"])
    assert np.mean(on["rcm_residual_mean_abs_m"]) < 0.5 * np.mean(off["rcm_residual_mean_abs_m"])
    assert on["tip_error_max_abs_m"] < off["tip_error_max_abs_m"]


def test_moving_trocar_feed_forward_reduces_the_rcm_residual():
    base = base_scenario(3.0, turns=0.5)
    res = {}
    for ff in (True, False):
        m = simulate_case("d", case_scenario("d", base, feed_forward=ff), Realism(), progress=False).metrics
        assert m["trocar_amplitude_m"] == 0.04 and m["alpha"] == 0.25
        res[ff] = np.mean(m["rcm_residual_mean_abs_m"])
    assert res[True] < 0.5 * res[False]


def test_realism_switches():
    parser = build_parser()
    args = parser.parse_args(["run", "insertion", "--out", "x", "--no-delay", "--no-mismatch", "--seed", "7"])
    r = realism_from(args)
    assert r.sensing.delay_steps == 0 and r.sensing.seed == 7 and r.link_mass_scale == 1.0
    assert r.joints is not None and r.sensing.torque_rate_limit == 1000.0
    assert not realism_from(parser.parse_args(["run", "insertion", "--out", "x", "--ideal"])).active
    assert Realism().active


def test_table_command_writes_table_one(tmp_path):
    assert main(["table", "--out", str(tmp_path), "--duration", "0.25", "--turns", "0.1", "--no-progress"]) == 0
    data = json.loads((tmp_path / "table.json").read_text())
    assert set(data["cases"]) == {"a", "b", "c", "d", "d_no_feedforward"}
    for case, paper in PAPER_TABLE_I.items():
        entry = data["cases"][case]
        assert entry["paper_fr3"]["rcm_residual_mean_abs"] == list(paper[3:])
        assert len(entry["simulation"]["tip_error_mean_abs"]) == 3
    assert data["cases"]["d"]["trocar_feed_forward"] and not data["cases"]["d_no_feedforward"]["trocar_feed_forward"]
    md = (tmp_path / "table.md").read_text()
    assert "paper (FR3)" in md and "0.4152" in md
    for sub in ("a_alpha0.75", "b_alpha0.50", "c_alpha0.25", "d_alpha0.25", "d_alpha0.25_no_feedforward"):
        assert (tmp_path / sub / "rcm_3d.png").is_file() and (tmp_path / sub / "tip_error.png").is_file()


def test_the_guides_new_experiment_is_one_file_and_one_registration(tmp_path, monkeypatch):
    """The example of docs/experiments.md, registered, runs as ``rcmqp run flange-tap``."""
    import re
    import types
    from pathlib import Path

    from rcmqp.app import experiments

    text = (Path(__file__).parent.parent / "docs" / "experiments.md").read_text()
    source = re.search(r"## Adding an experiment.*?```python\n(.*?)```", text, re.S).group(1)
    module = types.ModuleType("flange_tap")
    exec(source, module.__dict__)
    monkeypatch.setitem(experiments.EXPERIMENTS, "flange-tap", module.EXPERIMENT)
    out = tmp_path / "tap"
    assert main(["run", "flange-tap", "--duration", "0.3", "--turns", "0.05", "--push-force", "3", "--no-progress",
                 "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary) == {"without_observer", "with_observer"} and summary["with_observer"]["steps"] == 300
    assert (out / "with_observer" / "log.npz").is_file()


def test_both_scenarios_follow_the_scenario_protocol():
    from rcmqp.app.platform import PlatformScenario
    from rcmqp.app.scenarios import Scenario, SpiralScenario

    for scenario in (SpiralScenario(duration=1.0), PlatformScenario(duration=1.0)):
        assert isinstance(scenario, Scenario) and scenario.steps == 1000


@pytest.mark.parametrize("duration", [5.0, 20.0, 60.0])
def test_timed_pushes_keep_their_place_in_a_run_of_any_duration(duration):
    """The flange push and the link-2 push–pull sit at the same fractions of the run whatever --duration
    (at 5 s the paper's fixed 5–8 s and 11–14 s pushes fell outside it): the whole peak inside the run,
    nothing before its first or after its last event."""
    from rcmqp.app.experiments.flange_push import flange_push
    from rcmqp.app.experiments.nullspace_push import link2_push_pull

    t = np.linspace(0.0, duration, 4001)
    flange = np.array([flange_push(8.0, duration).force(x) for x in t])
    assert np.abs(flange[:, 0]).max() == pytest.approx(8.0, rel=1e-3)
    assert np.abs(flange[:, 1]).max() == pytest.approx(8.0, rel=1e-3)
    assert np.all(flange[t < 0.25 * duration] == 0.0) and np.all(flange[t > 0.7 * duration] == 0.0)
    push_pull = np.array([link2_push_pull(6.0, duration).force(x) for x in t])
    assert np.abs(push_pull[:, 0]).max() > 0.95 * 6.0
    assert np.all(push_pull[t < 0.15 * duration] == 0.0) and np.all(push_pull[t > 0.85 * duration] == 0.0)
    crossings = np.count_nonzero(np.diff(np.sign(push_pull[(t > 0.15 * duration) & (t < 0.85 * duration), 0])))
    assert crossings == 6  # 3.5 cycles (7 half-cycles of push or pull), as in the paper's 20 s


def test_a_failing_case_keeps_the_others_and_the_summary_names_it(tmp_path, monkeypatch, capsys):
    """flange-push whose second case raises: the first case's outputs and the summary (naming the failure and
    the first case's warning) are written, then the command fails naming the case."""
    from rcmqp.app.experiments import common

    def simulate_or_fail(name, *args, **kwargs):
        if name == "with_observer":
            raise RuntimeError("observer exploded")
        return simulate_case(name, *args, **kwargs)

    monkeypatch.setattr(common, "simulate_case", simulate_or_fail)
    out = tmp_path / "push"
    assert main(["run", "flange-push", "--duration", "0.3", "--ideal", "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "case(s) failed: with_observer: RuntimeError: observer exploded" in err and str(out) in err
    for name in ("log.npz", "metrics.json", "table.md", "overview.png"):
        assert (out / "without_observer" / name).stat().st_size > 0
    assert not (out / "with_observer").exists()
    summary = (out / "summary.md").read_text()
    assert "- with_observer: failed, RuntimeError: observer exploded" in summary
    assert "| without_observer |" in summary and "- without_observer: warning: at the start pose" in summary
    data = json.loads((out / "summary.json").read_text())
    assert set(data) == {"without_observer", "failed_cases"} and "exploded" in data["failed_cases"]["with_observer"]
    assert (out / "comparison.png").stat().st_size > 0


def test_a_stopped_case_keeps_its_outputs_and_the_summary_names_the_stop(tmp_path, capsys):
    """Case c in 1 s is warned of, then stopped by the RCM monitor: exit 3, its log up to the stop and plots kept."""
    out = tmp_path / "insertion"
    assert main(["run", "insertion", "--alpha", "0.25", "--duration", "1", "--ideal", "--out", str(out),
                 "--no-progress"]) == 3
    err = capsys.readouterr().err
    metrics = json.loads((out / "c_alpha0.25" / "metrics.json").read_text())
    assert metrics["stop_reason"].startswith("RCM residual") and 0 < metrics["stop_step"] < 999
    assert f"safety stop in c at step {metrics['stop_step']}" in err and "rcmqp: warning (c)" in err
    assert len(np.load(out / "c_alpha0.25" / "log.npz")["t"]) == metrics["stop_step"] + 1
    assert (out / "c_alpha0.25" / "overview.png").stat().st_size > 0
    summary = (out / "summary.md").read_text()
    assert f"- c: safety stop at step {metrics['stop_step']}: RCM residual" in summary and "- c: warning:" in summary
    assert "c — safety stop at step" in summary and "no (stopped)" in summary  # Table I marks the stopped run
