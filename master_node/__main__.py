"""``python -m master_node SCENARIO --out DIR``: the master process."""

import sys

from cosim import interrupts


def _main() -> int:
    from master_node.process import main  # after the signal handlers: Ctrl-C while importing is one line too

    return main(sys.argv[1:])


if __name__ == "__main__":
    sys.exit(interrupts.guard(_main, "master"))
