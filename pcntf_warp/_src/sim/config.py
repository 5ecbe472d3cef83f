"""Simulation settings shared by a batch of rollouts."""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..errors import ArgumentError
from ..scenes.robot import GRAVITY


@dataclass(frozen=True)
class SimConfig:
    """Shared simulation settings.

    Attributes:
        dt: control period [s]; one command per period.
        substeps: physics substeps per control period.
        gravity: [m/s^2].
        slip_velocity: regularisation of the friction circle [m/s]; traction reaches 71% of its bound at this slip.
        rolling_velocity: regularisation of the rolling-resistance sign [m/s].
        clamp_sharpness: the speed / yaw-rate / slew / torque clamps are C1: the identity up to
            ``limit (1 - 1/sharpness)``, a quadratic blend, and constant from ``limit (1 + 1/sharpness)``.
    """

    dt: float = 0.1
    substeps: int = 4
    gravity: float = GRAVITY
    slip_velocity: float = 0.05
    rolling_velocity: float = 0.05
    clamp_sharpness: float = 20.0

    def __post_init__(self):
        for name in ("dt", "gravity", "slip_velocity", "rolling_velocity", "clamp_sharpness"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ArgumentError(f"SimConfig.{name} must be finite and > 0, got {v}")
        if int(self.substeps) != self.substeps or self.substeps < 1:
            raise ArgumentError(f"SimConfig.substeps must be an integer >= 1, got {self.substeps}")

    @property
    def h(self) -> float:
        """Substep length [s]."""
        return self.dt / self.substeps

    def settings(self, steps: int):
        from kernels import rollout as k

        s = k.SimSettings()
        s.dt, s.substeps, s.steps, s.gravity = float(self.dt), int(self.substeps), int(steps), float(self.gravity)
        s.slip_velocity, s.rolling_velocity = float(self.slip_velocity), float(self.rolling_velocity)
        s.clamp_sharpness = float(self.clamp_sharpness)
        return s
