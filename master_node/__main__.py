"""``python -m master_node SCENARIO --out DIR``: the master process."""

import sys

from master_node.process import main

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
