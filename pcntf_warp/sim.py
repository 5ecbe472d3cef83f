"""Simulation: batched differentiable differential-drive rollouts in Warp, energy bookkeeping and sensors."""

from kernels.layout import ENERGY_FIELDS, GROUND_FIELDS, PARAM_FIELDS, STATE_FIELDS

from ._src.sim.autograd import rollout_torch
from ._src.sim.config import SimConfig
from ._src.sim.params import initial_state, robot_params
from ._src.sim.reference import reference_fields, rollout_reference
from ._src.sim.result import Rollout
from ._src.sim.rollout import RolloutEngine, simulate
from ._src.sim.sensors import CameraConfig, ImuConfig, SceneRenderer, imu_odometry
from ._src.sim.speed import effective_speed_grid
from ._src.sim.worlds import WorldStack

__all__ = [
    "ENERGY_FIELDS",
    "GROUND_FIELDS",
    "PARAM_FIELDS",
    "STATE_FIELDS",
    "CameraConfig",
    "ImuConfig",
    "Rollout",
    "RolloutEngine",
    "SceneRenderer",
    "SimConfig",
    "WorldStack",
    "effective_speed_grid",
    "imu_odometry",
    "initial_state",
    "reference_fields",
    "robot_params",
    "rollout_reference",
    "rollout_torch",
    "simulate",
]
