"""The plant interface, for the closed loop's readers: defined in :mod:`vsplan.plant` (below the simulator
and the loop, which both use it)."""

from vsplan.plant import ActuationResult, Observation, Plant

__all__ = ["ActuationResult", "Observation", "Plant"]
