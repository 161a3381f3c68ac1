"""``python -m fixture_node``: the fixture participant process."""

import sys

from cosim import interrupts


def _main() -> int:
    from cosim.node import main  # after the signal handlers: Ctrl-C while importing is one line too
    from fixture_node.participant import FixtureParticipant

    return main(sys.argv[1:], "fixture", FixtureParticipant, FixtureParticipant.from_scenario)


if __name__ == "__main__":
    sys.exit(interrupts.guard(_main, "fixture"))
