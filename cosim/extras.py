"""The optional dependencies (pyproject.toml extras): a node runs without any of them, so the
container image and ``pip install .`` leave them out; the commands that need one say which."""

from __future__ import annotations

import importlib.util

# module -> the extra that installs it
EXTRAS = {"rerun": "view", "matplotlib": "report", "pyarrow": "export", "fmpy": "fmu"}


class MissingExtraError(Exception):
    """An optional dependency a command needs is not installed (one line: what to install)."""


def missing(module: str) -> str | None:
    """What to install when ``module`` (a key of EXTRAS) cannot be imported, else None."""
    if importlib.util.find_spec(module) is not None:
        return None
    return f"needs the {module} package, not installed: python -m pip install 'cosim-milling[{EXTRAS[module]}]'"


def require(module: str, command: str) -> None:
    """Raise :class:`MissingExtraError`, naming ``command``, unless ``module`` can be imported."""
    problem = missing(module)
    if problem:
        raise MissingExtraError(f"{command} {problem}")
