"""Instructions per call of the numpy closed-form step and its pieces, counted by callgrind.

Timings on a shared machine are noisy; instruction counts are deterministic, so they compare two
versions of the code exactly (though an instruction is not a fixed time: T0, pinocchio's
``computeAllTerms``, runs more instructions per µs than the step's Python and small numpy calls).
Method: one state of the spiral (α = 0.5, as in ``benchmarks/numpy_step_pieces.py``) is saved;
then, for each piece, a fresh Python under ``valgrind --tool=callgrind`` calls that piece
``--calls`` times inside ``itertools.starmap``, collecting instructions only there
(``--toggle-collect=starmap_next``, hash seed fixed), so imports and set-up are not counted.

Pieces: ``t0`` (computeAllTerms), ``update`` (:meth:`ModelTerms.update`), each task's rows by its
name (:meth:`RowTask.evaluate`), ``posture``, ``evaluate`` (:meth:`TaskStack.evaluate`), ``solve``
(:meth:`ClosedForm.solve`) and ``step`` (update + evaluate + solve).

Usage: ``python benchmarks/step_instructions.py [--stack paper|four] [--pieces t0,step]`` (a few
minutes: each piece is one valgrind run). Needs valgrind. Not a test.
"""

from __future__ import annotations

import argparse
import collections
import itertools
import os
import re
import subprocess
import sys
import tempfile
from dataclasses import replace

import numpy as np
import pinocchio as pin

from rcmqp.app.scenarios import SpiralScenario
from rcmqp.app.session import simulate
from rcmqp.bench.suite import four_level_stack
from rcmqp.formulation.ops import NUMPY
from rcmqp.runtime.controller import Controller
from rcmqp.solvers.closed_form import ClosedForm


def save_state(path: str, duration: float = 3.0) -> None:
    """A state (q, q̇, t) from the second half of a closed-form spiral of ``duration`` [s]."""
    arrays, _ = simulate(replace(SpiralScenario(duration=20.0), duration=duration), ClosedForm(), progress=False)
    k = len(arrays["t"]) * 3 // 4
    np.savez(path, q=arrays["q"][k], dq=arrays["dq"][k], t=float(arrays["t"][k]))


def run_piece(state: str, stack_name: str, piece: str, calls: int) -> None:
    """Call ``piece`` ``calls`` times inside itertools.starmap (what callgrind collects)."""
    saved = np.load(state)
    q, dq, t = saved["q"], saved["dq"], float(saved["t"])
    scenario = SpiralScenario(duration=20.0)
    robot = scenario.robot()
    stack = scenario.stack(robot) if stack_name == "paper" else four_level_stack(robot, scenario)
    controller = Controller(robot, stack, ClosedForm())
    controller.reset(scenario.q0)
    terms, backend = controller.terms, controller.backend
    model, data = robot.model, robot.model.createData()
    terms.update(q, dq, t)
    problem = stack.evaluate(terms)
    pieces = {"t0": lambda: pin.computeAllTerms(model, data, q, dq),
              "update": lambda: terms.update(q, dq, t),
              "evaluate": lambda: stack.evaluate(terms),
              "solve": lambda: backend.solve(problem),
              "step": lambda: backend.solve(stack.evaluate(terms.update(q, dq, t) or terms))}
    for task in stack.row_tasks:
        pieces[task.name] = lambda task=task: task.evaluate(terms, NUMPY)
    if stack.posture is not None:
        pieces["posture"] = lambda: stack.posture.torque(terms)
    fn = pieces[piece]
    fn()  # first calls (checks, caches) are not counted
    collections.deque(itertools.starmap(fn, itertools.repeat((), calls)), maxlen=0)


def count(state: str, stack_name: str, piece: str, calls: int) -> float:
    """Instructions per call of ``piece``, from one callgrind run."""
    env = dict(os.environ, PYTHONHASHSEED="0")
    command = ["valgrind", "--tool=callgrind", "--collect-atstart=no", "--toggle-collect=starmap_next",
               "--callgrind-out-file=/dev/null", sys.executable, __file__, "--run", piece, "--stack", stack_name,
               "--state", state, "--calls", str(calls)]
    out = subprocess.run(command, env=env, capture_output=True, text=True, check=True).stderr
    return int(re.search(r"Collected : (\d+)", out).group(1)) / calls


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--stack", choices=("paper", "four"), default="paper")
    parser.add_argument("--pieces", default="t0,update,evaluate,solve,step")
    parser.add_argument("--calls", type=int, default=200)
    parser.add_argument("--state", help="a saved state (default: simulate one)")
    parser.add_argument("--run", help=argparse.SUPPRESS)  # inside valgrind: call one piece
    args = parser.parse_args()
    if args.run:
        run_piece(args.state, args.stack, args.run, args.calls)
        return
    with tempfile.TemporaryDirectory() as tmp:
        state = args.state or os.path.join(tmp, "state.npz")
        if not args.state:
            save_state(state)
        counts = {p: count(state, args.stack, p, args.calls) for p in args.pieces.split(",")}
    t0 = counts.get("t0")
    print(f"\n{args.stack} stack\n\n| piece | instructions per call |" + (" ×T0 |" if t0 else "")
          + "\n|---|---|" + ("---|" if t0 else ""))
    for piece, n in counts.items():
        print(f"| {piece} | {n:.0f} |" + (f" {n / t0:.2f} |" if t0 else ""))


if __name__ == "__main__":
    main()
