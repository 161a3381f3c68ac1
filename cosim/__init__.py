"""Co-simulation of robotic milling: shared framework (scenarios, time series, CLI, monolithic reference)."""

__version__ = "0.1.0"
