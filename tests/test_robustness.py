"""The robustness grid on a tiny grid: cells in parallel processes, robustness.json per cell with
the documented stability criterion, and the heatmap."""

from __future__ import annotations

import json

import pytest

from rcmqp.app.robustness import CRITERION, grid, run_cell
from rcmqp.cli.main import main
from rcmqp.exceptions import InvalidInputError


def test_tiny_grid_writes_json_and_heatmap(tmp_path, capsys):
    out = tmp_path / "rob"
    argv = ["robustness", "--out", str(out), "--duration", "0.5", "--jobs", "2", "--delays", "0",
            "--observer", "off,on", "--noises", "0", "--mass-errors", "0", "--cases", "a", "--no-progress"]
    assert main(argv) == 0
    data = json.loads((out / "robustness.json").read_text())
    assert data["criterion"] == CRITERION and data["duration_s"] == 0.5
    assert [c["name"] for c in data["cells"]] == ["a_delay0_noobs_noise0_mass+0%", "a_delay0_obs_noise0_mass+0%"]
    for cell in data["cells"]:
        assert cell["stable"] and cell["stop_reason"] is None and cell["steps"] == 500
        assert cell["rcm_residual_max_abs_m"] < 1e-4 and 0 < cell["torque_peak_nm"] < 87
        assert len(cell["tip_error_mean_abs_m"]) == 3
    assert data["stable_cells"] == 2 and data["unstable_cells"] == []
    assert (out / "robustness.png").stat().st_size > 0
    assert "2 of 2 cells stable" in capsys.readouterr().out


def test_unstable_cell_is_reported(tmp_path):
    """A cell the monitor stops counts as unstable: here the paper's P-law on the sensing's filtered
    velocity (observer mode raw) with 20 % too little model mass, two periods of delay and 1e-5 rad
    noise at α = 0.25 with the moving trocar (stopped at 0.08 s)."""
    out = tmp_path / "rob"
    argv = ["robustness", "--out", str(out), "--duration", "1", "--jobs", "1", "--delays", "2", "--observer", "raw",
            "--noises", "1e-5", "--mass-errors", "-0.2", "--cases", "d", "--no-progress"]
    assert main(argv) == 0
    (cell,) = json.loads((out / "robustness.json").read_text())["cells"]
    assert cell["name"] == "d_delay2_raw_noise1e-05_mass-20%" and cell["state_estimate_gain"] is None
    assert not cell["stable"] and "RCM residual" in cell["stop_reason"] and cell["stop_time_s"] < 1.0


def test_observer_off_runs_the_p_law_on_the_delay_predicted_estimate():
    """Case d with two periods of delay and the default 5e-7 rad noise, no compensation: on the
    sensing's filtered velocity (raw) the monitor stops it at 0.31 s; on the state estimate
    predicted over the delay (off, α = 0.3 for this noise) it runs through with the RCM residual
    below 0.1 mm."""
    results = {cell.observer: run_cell(cell, 0.5) for cell in grid(["d"], [2], ["raw", "off"], [5e-7], [0.0])}
    assert not results["raw"]["stable"] and results["raw"]["stop_time_s"] < 0.4
    off = results["off"]
    assert off["stable"] and off["steps"] == 500 and off["rcm_residual_max_abs_m"] < 1e-4
    assert off["state_estimate_gain"] == pytest.approx(0.3, abs=1e-3)


@pytest.mark.parametrize(("kwargs", "match"), [({"cases": ["e"]}, "cases"), ({"delays": [-1]}, "delays"),
                                               ({"noises": [float("nan")]}, "noises"),
                                               ({"mass_errors": [-1.0]}, "mass errors"),
                                               ({"observers": ["maybe"]}, "observers")])
def test_bad_grid(kwargs, match):
    with pytest.raises(InvalidInputError, match=match):
        grid(**kwargs)


def test_robustness_json_says_how_it_was_made(tmp_path):
    """Its cells write no metrics.json: robustness.json itself carries the run section (version, command)."""
    argv = ["robustness", "--out", str(tmp_path), "--duration", "0.1", "--jobs", "1", "--delays", "0", "--observer",
            "off", "--noises", "0", "--mass-errors", "0", "--cases", "a", "--no-progress"]
    assert main(argv) == 0
    run = json.loads((tmp_path / "robustness.json").read_text())["run"]
    assert run["command"] == ["rcmqp", *argv] and run["rcmqp_version"] and run["packages"]["mujoco"]
