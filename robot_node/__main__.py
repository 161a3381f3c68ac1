"""``python -m robot_node``: the robot participant process."""

import sys

from cosim import interrupts


def _main() -> int:
    from cosim.fmu import factory
    from cosim.node import main  # after the signal handlers: Ctrl-C while importing is one line too
    from robot_node.participant import RobotParticipant

    # the scenario's [robot] fmu, if it names one, takes the native model's place
    return main(sys.argv[1:], "robot", RobotParticipant, factory(RobotParticipant))


if __name__ == "__main__":
    sys.exit(interrupts.guard(_main, "robot"))
