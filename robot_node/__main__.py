"""``python -m robot_node``: the robot participant process."""

import sys

from cosim.node import main
from robot_node.participant import RobotParticipant

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:], "robot", RobotParticipant, RobotParticipant.from_scenario))
