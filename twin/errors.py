"""The exception family: each is a user-facing failure with a one-line message.

The CLI catches `TwinError` once and prints `twin: <message>` with exit code 2.
"""

from __future__ import annotations


class TwinError(Exception):
    """Base of all user-facing errors."""


class ModelError(TwinError):
    """The MJCF model is missing, broken, or lacks a part the twin needs."""


class ScenarioError(TwinError):
    """A scenario, TOML file or --set override is malformed or out of range."""


class SinkError(TwinError):
    """An output sink (file, viewer) cannot be opened."""


class SimulationDiverged(TwinError):
    """The physics went unstable. Carries the sim time and MuJoCo's warning."""

    def __init__(self, time_s: float, reason: str) -> None:
        super().__init__(f"simulation diverged at t = {time_s:.3f} s: {reason}")
        self.time_s = time_s
        self.reason = reason
