"""``rcmqp robot`` with faults injected into its FR3 adapter on chosen control cycles, for the
franka-sim tests: ``python tests/robot_with_faults.py [--delay CYCLE:SECONDS]...
[--torque-step CYCLE:NM]... -- robot --ip ...``. A delay holds the command of that cycle back (a
controller that overran its period); a torque step is added to every joint's command of that cycle
after the safety layer (a discontinuity that reaches the robot)."""

from __future__ import annotations

import argparse
import sys
import time


def _pairs(values: list[str]) -> dict[int, float]:
    return {int(cycle): float(value) for cycle, value in (v.split(":") for v in values)}


def main() -> int:
    argv = sys.argv[1:]
    split = argv.index("--") if "--" in argv else len(argv)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--delay", action="append", default=[], help="CYCLE:SECONDS (repeatable)")
    parser.add_argument("--torque-step", action="append", default=[], help="CYCLE:NM (repeatable)")
    args = parser.parse_args(argv[:split])
    delays, steps = _pairs(args.delay), _pairs(args.torque_step)

    from rcmqp.cli.main import main as rcmqp_main
    from rcmqp.runtime.franka import FrankaRobot

    write = FrankaRobot.write

    def faulty_write(self: FrankaRobot, command):
        cycle = self.cycles  # the state of this cycle was the cycles-th read
        if cycle in delays:
            time.sleep(delays[cycle])
        if cycle in steps:
            command = command + steps[cycle]
        write(self, command)

    FrankaRobot.write = faulty_write
    return rcmqp_main(argv[split + 1:])


if __name__ == "__main__":
    sys.exit(main())
