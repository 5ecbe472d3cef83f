"""The result of a batch of rollouts."""

from __future__ import annotations

from dataclasses import dataclass

from kernels.layout import PARAM_FIELDS


@dataclass
class Rollout:
    """Result of a batch of rollouts (NumPy arrays, or torch tensors from :func:`rollout_torch`).

    Attributes:
        substates: ``[B, T*S+1, 10]`` state after every substep (``STATE_FIELDS``).
        energy: ``[B, T*S, 4]`` energy flows per substep [J] (``ENERGY_FIELDS``).
        contact: ``[B, T*S]`` 1 where the footprint touched an obstacle during the substep.
        substeps: ``S``.
        params: ``[B, P]`` the parameter rows used.
        dt: control period [s].
    """

    substates: object
    energy: object
    contact: object
    substeps: int
    params: object = None
    dt: float = 0.1  # control period [s]

    @property
    def states(self):
        """``[B, T+1, 10]`` state at each control step."""
        return self.substates[:, :: self.substeps]

    @property
    def steps(self) -> int:
        return (self.substates.shape[1] - 1) // self.substeps

    def per_step(self, values):
        """Sum ``[B, T*S, ...]`` substep values into ``[B, T, ...]`` control-step values."""
        b, n = values.shape[:2]
        return values.reshape(b, n // self.substeps, self.substeps, *values.shape[2:]).sum(axis=2)

    @property
    def step_energy(self):
        """``[B, T, 4]`` energy flows per control step [J]."""
        return self.per_step(self.energy)

    @property
    def step_contact(self):
        """``[B, T]`` 1 where the robot touched an obstacle during the control step."""
        c = self.per_step(self.contact)
        return (c > 0) * 1.0

    def kinetic_energy(self):
        """``[B, T*S+1]`` kinetic energy [J] of the body after every substep (the wheels are massless)."""
        s, p = self.substates, self.params
        mass, inertia = (p[:, PARAM_FIELDS.index(n)][:, None] for n in ("mass", "yaw_inertia"))
        return 0.5 * (mass * (s[..., 3] ** 2 + s[..., 4] ** 2) + inertia * s[..., 5] ** 2)

    def energy_residual(self):
        """``[B, T*S]`` kinetic-energy change minus (work - dissipation) per substep [J]: zero to round-off."""
        ke = self.kinetic_energy()
        e = self.energy
        return (ke[:, 1:] - ke[:, :-1]) - (e[..., 0] - e[..., 1] - e[..., 2] - e[..., 3])
