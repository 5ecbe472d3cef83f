"""The tensors a world model consumes: interaction windows cut from simulated rollouts.

A window holds ``L + K`` consecutive control steps (period ``dt`` [s]) of one robot: the history of the first
``L`` steps is what the encoder sees at time ``t`` (the last history step), and the ``K`` steps after it are the
future to predict. The history at ``t + k`` (frames ``k .. k + L - 1``) gives the same-encoder latent targets.

Shapes use ``N`` windows, ``S = L + K`` steps, camera ``H x W``. All float32.

- ``rgbd[N, S, 4, H, W]``: RGB in [0, 1] and depth [m] (0 = no return) of the forward camera at each step.
- ``proprio[N, S, 7]``: IMU (longitudinal and lateral acceleration [m/s^2], yaw rate [rad/s]), wheel odometry
  (forward speed [m/s], yaw rate [rad/s]), and the command executed over the previous step (v [m/s], omega
  [rad/s]) -- the ``a_{t-1}`` of the paper's history.
- ``actions[N, S, 2]``: command ``(v_cmd [m/s], omega_cmd [rad/s])`` issued at each step, held until the next.
- ``meta[N, M]``: robot meta-information ``mu_r`` (``data.fields.META_COLUMNS``: masses, geometry, limits). Ground
  properties, actuation delay and motor lag are *not* in ``meta``: the model must infer them from the history.
- ``pose[N, S, 3]``: ground-truth world pose ``(x [m], y [m], psi [rad])`` at each step (psi unwrapped).
- ``twist[N, S, 2]``: ground-truth body twist ``(v [m/s], omega [rad/s])`` at each step.
- ``progress[N, S]``: ground-truth path length [m] travelled during the step that ends at each step index.
- ``scene_id[N]``, ``surface_id[N]``, ``config_id[N]``, ``episode_id[N]`` (int64): labels of the splits and
  the episode (its index in its split).
- ``kinetic[N, S]``: ground-truth kinetic energy of the body [J] at each step; ``energy[N, S, 4]``: the energy
  flows [J] during the step starting at each index (actuator work, slip, rolling and contact dissipation,
  ``kernels.layout.ENERGY_FIELDS``); ``contact[N, S]``: 1 where the robot touched an obstacle during the step
  starting at each index; ``regime[N, 5]``: the episode's regime values (``data.fields.REGIME_FIELDS``).
  All four are simulator ground truth: training targets and probes, never inputs.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch

from ..data.fields import META_FIELDS, PROPRIO_FIELDS  # noqa: F401  (the dataset's layout, declared there)


@dataclass
class WMBatch:
    """A batch of interaction windows (see the module docstring for shapes and units)."""

    rgbd: torch.Tensor
    proprio: torch.Tensor
    actions: torch.Tensor
    meta: torch.Tensor
    pose: torch.Tensor
    twist: torch.Tensor
    progress: torch.Tensor
    scene_id: torch.Tensor
    surface_id: torch.Tensor
    config_id: torch.Tensor
    episode_id: torch.Tensor
    kinetic: torch.Tensor
    energy: torch.Tensor
    contact: torch.Tensor
    regime: torch.Tensor
    history: int  # L
    dt: float  # control period [s]

    @property
    def horizon(self) -> int:
        """K, the number of future steps after the history."""
        return self.actions.shape[1] - self.history

    def __len__(self) -> int:
        return self.actions.shape[0]

    def to(self, device) -> "WMBatch":
        """Copy of the batch with every tensor on ``device``."""
        return self.map(lambda t: t.to(device))

    def index(self, idx) -> "WMBatch":
        """Sub-batch of the windows selected by ``idx`` (slice, index tensor or boolean mask)."""
        return self.map(lambda t: t[idx])

    def map(self, fn) -> "WMBatch":
        values = {}
        for f in fields(self):
            v = getattr(self, f.name)
            values[f.name] = fn(v) if isinstance(v, torch.Tensor) else v
        return WMBatch(**values)
