"""Overlay plots tell coinciding runs apart and keep log axes readable; every controller's metrics
have the same shape."""

from __future__ import annotations

import json

import matplotlib.pyplot as plt
import numpy as np

from rcmqp.app.plots import coincidence_labels, overlay, run_style
from rcmqp.cli.main import main
from rcmqp.runtime.metrics import summarize


def test_coinciding_curves_are_named_and_drawn_differently():
    t = np.linspace(0.0, 1.0, 200)
    a = np.sin(6 * t) + 2.0
    labels = coincidence_labels({"P": a, "Z": a + 1e-6, "UK": a + 0.5, "X": a.copy()})
    assert labels == {"P": "P", "Z": "Z (= P)", "UK": "UK", "X": "X (= P, Z)"}
    styles = [run_style(i, 200) for i in range(6)]
    assert len({(s["color"], s["linestyle"], s.get("marker", "")) for s in styles}) == 6
    assert styles[0]["linestyle"] != styles[1]["linestyle"]


def test_log_panel_leaves_out_t0_and_spans_six_decades():
    t = np.linspace(0.0, 1.0, 101)
    y = np.concatenate([[1e-14], np.full(50, 1e-12), np.linspace(1.0, 10.0, 50)])
    fig, ax = plt.subplots()
    overlay(ax, {"P": t, "Z": t}, {"P": y, "Z": 2 * y}, log_scale=True)
    lines = ax.get_lines()
    assert [line.get_xdata()[0] for line in lines] == [t[1], t[1]]
    assert ax.get_yscale() == "log"
    low, high = ax.get_ylim()
    assert low >= 20.0 * 1e-6 / 1.5 * 0.999 and high >= 20.0
    assert [text.get_text() for text in ax.get_legend().get_texts()] == ["P", "Z"]
    plt.close(fig)


def test_three_component_residual_reported_as_its_two_lateral_components():
    steps = 100
    log = {
        "t": np.arange(steps) * 1e-3, "tau": np.zeros((steps, 7)), "gravity": np.zeros((steps, 7)),
        "tip_task": np.array("tip"), "error:tip": np.zeros((steps, 3)),
        "rcm_task": np.array("rcm"), "error:rcm": np.tile([1e-4, -2e-4, 0.0], (steps, 1)),
        "compute_time": np.full(steps, 1e-5), "status": np.array(["ok"] * steps),
        "constraint_acc_error": np.full((steps, 3), np.nan), "task_acc_error": np.full((steps, 3), np.nan),
    }
    m = summarize(log, 1e-3, 1.0, "UK", 0.5)
    np.testing.assert_allclose(m["rcm_residual_mean_abs_m"], [1e-4, 2e-4])


def test_compare_gives_every_controller_the_same_metric_shape(tmp_path):
    out = tmp_path / "cmp"
    assert main(["compare", "spiral", "--controllers", "P,UK", "--duration", "0.3", "--turns", "0.3", "--out", str(out),
                 "--no-progress"]) == 0
    results = json.loads((out / "comparison.json").read_text())
    assert [len(results[c]["rcm_residual_mean_abs_m"]) for c in ("P", "UK")] == [2, 2]
    rows = [line for line in (out / "comparison.md").read_text().splitlines() if line.startswith(("| P", "| UK"))]
    assert [row.split("|")[3].count("/") for row in rows] == [1, 1]
