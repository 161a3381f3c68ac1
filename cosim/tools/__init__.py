"""The tools on top of the framework: the ``cosim`` command line and what only it uses (sweeps,
reports, recordings and their readers, the live view, the monolithic reference). A tool may
import the framework (``cosim``, ``master_node``, ``schemas``) and the models; nothing below
imports a tool (docs/architecture.md, tests/test_architecture.py)."""
