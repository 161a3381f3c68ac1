"""``python -m robot_node``: the robot participant process."""

import sys

from cosim import interrupts


def _main() -> int:
    from cosim.node import main  # after the signal handlers: Ctrl-C while importing is one line too
    from robot_node.participant import RobotParticipant

    return main(sys.argv[1:], "robot", RobotParticipant, RobotParticipant.from_scenario)


if __name__ == "__main__":
    sys.exit(interrupts.guard(_main, "robot"))
