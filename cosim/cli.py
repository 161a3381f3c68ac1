"""Entry shim: ``python -m cosim.cli`` and the ``cosim`` console script, which scripts, containers
and the master's observer processes call by that name. The command line itself is a tool,
:mod:`cosim.tools.cli`; this is the one framework module that imports a tool, and only to keep
that name working (tests/test_architecture.py allows exactly this)."""

from __future__ import annotations

import sys

from cosim.tools.cli import main

__all__ = ["main"]

if __name__ == "__main__":
    sys.exit(main())
