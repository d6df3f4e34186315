"""Long sessions: every stop signal is a clean stop, a kill -9 leaves a readable log up to the last
chunk, memory does not grow with the duration, and an open-ended session holds its last reference."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from rcmqp.app.scenarios import SpiralScenario
from rcmqp.cli.main import main
from rcmqp.runtime.logfile import CHUNK, open_log, read_log
from rcmqp.runtime.loop import Interrupted, SimulatedRobot, run_session
from rcmqp.runtime.safety import SafetyLayer
from rcmqp.solvers.compiled.closed_form import CompiledClosedForm

ROOT = Path(__file__).resolve().parents[1]


def _dry_run(out: Path, *options: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    code = "import sys; from rcmqp.cli.main import main; sys.exit(main(sys.argv[1:]))"
    return subprocess.Popen([sys.executable, "-c", code, "robot", "--dry-run", "--backend", "compiled", "--out",
                             str(out), "--no-progress", *options], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _wait_for_rows(process: subprocess.Popen, path: Path, rows: int, timeout: float = 120.0) -> int:
    """Wait until the streamed log at ``path`` holds at least ``rows`` steps; returns how many."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        assert process.poll() is None, process.communicate()
        if path.exists():
            try:
                with open_log(path) as file:
                    if len(file["rows"]) >= rows:
                        return len(file["rows"])
            except OSError:  # created but not yet in SWMR mode
                pass
        time.sleep(0.2)
    raise AssertionError(f"{path} did not reach {rows} rows")


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGHUP, signal.SIGINT])
def test_each_stop_signal_ends_the_session_cleanly(signum, tmp_path):
    """Exit status 128 + signal, the stop reason in metrics.json and in the log, the log closed."""
    process = _dry_run(tmp_path, "--duration", "0")
    _wait_for_rows(process, tmp_path / "log.h5", CHUNK)
    process.send_signal(signum)
    _, err = process.communicate(timeout=60)
    assert process.returncode == 128 + signum, err
    name = "Ctrl-C" if signum == signal.SIGINT else signal.Signals(signum).name
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["stop_reason"] == metrics["safety"]["stop_reason"] == f"interrupted ({name})"
    with h5py.File(tmp_path / "log.h5", "r") as file:  # opens without SWMR: it was closed
        assert file["stop_reason"][0].decode() == f"interrupted ({name})"
        assert len(file["rows"]) == metrics["steps"] >= CHUNK


def test_sigterm_ramps_the_command_to_zero():
    """In process: a SIGTERM at step 600 (the command well away from zero) is followed by commands
    that fall to exactly zero at the torque-rate limit, then the stop propagates."""
    scenario = SpiralScenario(duration=2.0)
    controller, simulation = scenario.build(CompiledClosedForm(jit=False))
    written = []

    class Signalling(SimulatedRobot):
        def write(self, command):
            written.append(np.array(command))
            super().write(command)
            if len(written) == 600:
                os.kill(os.getpid(), signal.SIGTERM)

    safety = SafetyLayer.from_limits(controller.robot.limits, ramp_time=0.1)
    with pytest.raises(Interrupted):
        run_session(controller, Signalling(simulation), scenario.steps, safety, progress=False)
    assert safety.stop_reason == "interrupted (SIGTERM)" and signal.getsignal(signal.SIGTERM) is signal.SIG_DFL
    ramp = np.array(written[599:])
    assert np.abs(ramp[0]).max() > 1.0 and len(ramp) > 2
    assert np.all(ramp[-1] == 0.0)
    assert np.all(np.abs(np.diff(ramp, axis=0)) <= safety.tau_rate_max * scenario.dt + 1e-12)


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGHUP])
def test_a_stop_signal_on_the_robot_ramps_to_zero_and_ends_the_motion(signum, tmp_path):
    """The FR3 adapter (pylibfranka's interface, faked): after the signal the commands fall at the rate
    limit to zero, the motion ends with ``motion_finished``, the streamed log holds the stop reason."""
    from tests.test_franka import assert_commands_safe, setup

    scenario, controller, fake, io = setup(duration=1.0)
    write = io.write

    def write_then_signal(command):
        write(command)
        if len(fake.commands) == 400:
            os.kill(os.getpid(), signum)

    io.write = write_then_signal
    with pytest.raises(Interrupted):
        run_session(controller, io, scenario.steps, SafetyLayer(ramp_time=0.1), tmp_path, progress=False)
    assert_commands_safe(fake, io)
    assert len(fake.commands) > 401 and np.abs(fake.commands[399]).max() > 1.0  # a ramp, not a jump
    reason = f"interrupted ({signal.Signals(signum).name})"
    assert json.loads((tmp_path / "metrics.json").read_text())["stop_reason"] == reason
    with h5py.File(tmp_path / "log.h5", "r") as file:
        assert file["stop_reason"][0].decode() == reason and len(file["rows"]) == 400


def test_kill_9_leaves_the_log_up_to_the_last_chunk(tmp_path):
    """SIGKILL mid-session: the log opens with whole chunks of finite steps, and ``rcmqp report``
    recomputes the metrics and plots from it."""
    process = _dry_run(tmp_path, "--duration", "0", "--no-pace")
    _wait_for_rows(process, tmp_path / "log.h5", 5 * CHUNK)
    process.kill()
    process.communicate(timeout=30)
    assert process.returncode == -signal.SIGKILL
    arrays = read_log(tmp_path / "log.h5")
    steps = len(arrays["t"])
    assert steps >= 5 * CHUNK and steps % CHUNK == 0
    assert np.all(np.isfinite(arrays["tau"])) and np.all(np.diff(arrays["t"]) >= 0)
    assert main(["report", str(tmp_path)]) == 0
    metrics = json.loads((tmp_path / "report" / "metrics.json").read_text())
    assert metrics["steps"] == steps and metrics["stop_reason"] is None
    assert metrics["rcm_residual_max_abs_m"] < 1e-3
    assert (tmp_path / "report" / "overview.png").stat().st_size > 0


def _peak_rss_mb(out: Path, duration: float) -> float:
    code = ("import resource, sys; from rcmqp.cli.main import main; rc = main(sys.argv[1:]); "
            "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss); sys.exit(rc)")
    done = subprocess.run([sys.executable, "-c", code, "robot", "--dry-run", "--no-pace", "--backend", "compiled",
                           "--duration", str(duration), "--out", str(out), "--no-progress"],
                          env={**os.environ, "PYTHONPATH": str(ROOT)}, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    writer = json.loads((out / "metrics.json").read_text())["log_writer_peak_rss_mb"]
    return int(done.stdout.splitlines()[-1]) / 1024 + writer  # the command and its log writer


def test_memory_of_a_600_s_session_stays_near_a_30_s_one(tmp_path):
    """Peak RSS of an unpaced 600 s dry run within 30 MB of a 30 s one (the log is streamed, the
    metrics are computed over blocks of the file)."""
    short = _peak_rss_mb(tmp_path / "short", 30.0)
    long = _peak_rss_mb(tmp_path / "long", 600.0)
    with h5py.File(tmp_path / "long" / "log.h5", "r") as file:
        assert len(file["rows"]) == 600_500  # the whole session is on disk
    assert long - short < 30.0, (short, long)


def test_an_open_ended_session_holds_the_last_reference(tmp_path):
    """``--duration 0``: beyond the trajectory (20 s) the tip reference is held; the tip error and
    the RCM residual stay small and the joints come to rest."""
    process = _dry_run(tmp_path, "--duration", "0", "--no-pace")
    _wait_for_rows(process, tmp_path / "log.h5", 26 * CHUNK)
    process.send_signal(signal.SIGTERM)
    process.communicate(timeout=60)
    assert process.returncode == 128 + signal.SIGTERM
    arrays = read_log(tmp_path / "log.h5")
    after = arrays["t"] > 22.0
    assert after.sum() > 2 * CHUNK
    assert np.abs(arrays["tip_error"][after]).max() < 1e-4
    assert np.abs(arrays["rcm_residual"][after]).max() < 1e-4
    assert np.abs(arrays["dq"][after][-CHUNK:]).max() < 1e-3


def test_report_names_what_is_missing(tmp_path, capsys):
    assert main(["report", str(tmp_path)]) == 2
    (tmp_path / "log.h5").write_bytes(b"not hdf5")
    assert main(["report", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "no log.h5 there" in err and "cannot be read as a log" in err


def test_report_shows_its_progress_unless_told_not_to_and_plots_every_kth_step(tmp_path, capsys, monkeypatch):
    """Bars over the log's blocks for the metrics and the plots' rows (every k-th step of a long log, read a block
    at a time: the rows ``read_log(path, k)`` gives)."""
    from rcmqp.cli import report

    assert main(["robot", "--dry-run", "--no-pace", "--duration", "0.3", "--turns", "0.05", "--ramp-time", "0",
                 "--out", str(tmp_path), "--no-progress"]) == 0
    monkeypatch.setattr(report, "PLOT_POINTS", 80)  # every 4th of the 300 steps, in blocks of 32 x 4 rows
    monkeypatch.setattr("rcmqp.runtime.logfile.READ_BLOCK", 32)
    drawn = []
    monkeypatch.setattr("rcmqp.app.plots.plot_run", lambda arrays, *a, **k: drawn.append(arrays))
    capsys.readouterr()
    assert main(["report", str(tmp_path)]) == 0
    err = capsys.readouterr().err
    assert "report metrics: 100%" in err and "report plots: 100%|██████████| 3/3" in err
    expected = read_log(tmp_path / "log.h5", 4)
    assert len(expected["t"]) == 75 and drawn[0].keys() == expected.keys()
    for key, value in expected.items():
        np.testing.assert_array_equal(drawn[0][key], value)
    assert main(["report", str(tmp_path), "--no-progress"]) == 0 and "report" not in capsys.readouterr().err


def test_report_names_an_unwritable_out_and_claims_no_solver(tmp_path, capsys):
    """A report into a file is a one-line error naming --out; the run section of a report of a QP session does not say
    "closed form" (the report ran no controller; its metrics name the one that did)."""
    session = tmp_path / "session"
    assert main(["robot", "--dry-run", "--no-pace", "--duration", "0.3", "--turns", "0.05", "--ramp-time", "0",
                 "--backend", "qp", "--solver", "daqp", "--out", str(session), "--no-progress"]) in (0, 3)
    (tmp_path / "a_file").write_text("x")
    capsys.readouterr()
    assert main(["report", str(session), "--out", str(tmp_path / "a_file")]) == 2
    err = capsys.readouterr().err
    assert "--out" in err and "not a writable directory" in err and "Traceback" not in err
    assert main(["report", str(session), "--out", str(tmp_path / "report")]) == 0
    metrics = json.loads((tmp_path / "report" / "metrics.json").read_text(), parse_constant=pytest.fail)  # strict
    assert metrics["controller"] == "qp-daqp" and metrics["run"]["time_bound"] is None
    assert metrics["wall_time_s"] is None  # no loop ran
