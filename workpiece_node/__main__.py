"""``python -m workpiece_node``: the workpiece participant process."""

import sys

from cosim.node import main
from workpiece_node.participant import WorkpieceParticipant

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:], "workpiece", WorkpieceParticipant, WorkpieceParticipant.from_scenario))
