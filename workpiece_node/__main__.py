"""``python -m workpiece_node``: the workpiece participant process."""

import sys

from cosim import interrupts


def _main() -> int:
    from cosim.node import main  # after the signal handlers: Ctrl-C while importing is one line too
    from workpiece_node.participant import WorkpieceParticipant

    return main(sys.argv[1:], "workpiece", WorkpieceParticipant, WorkpieceParticipant.from_scenario)


if __name__ == "__main__":
    sys.exit(interrupts.guard(_main, "workpiece"))
