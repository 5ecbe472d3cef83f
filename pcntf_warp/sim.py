"""Simulation: batched differentiable differential-drive rollouts in Warp, energy bookkeeping and sensors."""

from ._src.sim.reference import rollout_reference
from ._src.sim.rollout import (
    ENERGY_FIELDS, PARAM_FIELDS, STATE_FIELDS, Rollout, RolloutEngine, SimConfig, WorldStack, initial_state, robot_params,
    rollout_torch, simulate,
)
from ._src.sim.sensors import CameraConfig, ImuConfig, SceneRenderer, imu_odometry
from ._src.sim.speed import effective_speed_grid

__all__ = [
    "ENERGY_FIELDS", "PARAM_FIELDS", "STATE_FIELDS", "CameraConfig", "ImuConfig", "Rollout", "RolloutEngine", "SceneRenderer",
    "SimConfig", "WorldStack", "effective_speed_grid", "imu_odometry", "initial_state", "robot_params", "rollout_reference", "rollout_torch",
    "simulate",
]
