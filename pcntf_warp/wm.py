"""World models: ELWM (energy-structured latent world model) and the capacity-matched Generic WM.

Typical use::

    from pcntf_warp import wm

    model = wm.load_checkpoint("runs/elwm")                      # a training folder or a .pt file
    state = model.encode(rgbd_history, proprio_history, meta)    # LatentState at the current time
    motion = model.predict_motion(state.repeat_interleave(C), candidate_actions)  # [N*C, K, ...] poses, twists

Training and evaluation::

    result = wm.train_world_model("elwm", train_batch, val_batch, "runs/elwm", *wm.quick_config())
    tables = wm.evaluate_world_models(elwm, generic, {"heldout_regime": b1, "heldout_scene": b2})
"""

from ._src.errors import CheckpointError, DatasetError
from ._src.wm.batch import META_FIELDS, PROPRIO_FIELDS, WMBatch
from ._src.wm.checkpoint import check_compatible, check_state_dict, load_checkpoint, read_checkpoint, save_checkpoint
from ._src.wm.config import ELWMConfig, TrainConfig, default_config, quick_config
from ._src.wm.decoders import Motion, compose_increments, motion_targets, relative_pose
from ._src.wm.evaluate import (
    check_targets,
    evaluate_from_dirs,
    evaluate_model,
    evaluate_world_models,
    format_tables,
    random_init_like,
)
from ._src.wm.integrator import StepTerms, discrete_gradient_step, integrate_control_step
from ._src.wm.losses import wm_objective
from ._src.wm.models import ELWM, GenericWM, LatentRollout, LatentState, WorldModel, build_model
from ._src.wm.sigreg import sigreg
from ._src.wm.synthetic import synthetic_windows
from ._src.wm.train import TrainResult, train_from_root, train_world_model

__all__ = [
    "ELWM",
    "META_FIELDS",
    "PROPRIO_FIELDS",
    "CheckpointError",
    "DatasetError",
    "ELWMConfig",
    "GenericWM",
    "LatentState",
    "Motion",
    "LatentRollout",
    "StepTerms",
    "TrainConfig",
    "TrainResult",
    "WMBatch",
    "WorldModel",
    "build_model",
    "check_compatible",
    "check_state_dict",
    "check_targets",
    "compose_increments",
    "default_config",
    "discrete_gradient_step",
    "evaluate_from_dirs",
    "evaluate_model",
    "evaluate_world_models",
    "format_tables",
    "integrate_control_step",
    "load_checkpoint",
    "motion_targets",
    "quick_config",
    "random_init_like",
    "read_checkpoint",
    "relative_pose",
    "save_checkpoint",
    "sigreg",
    "synthetic_windows",
    "train_from_root",
    "train_world_model",
    "wm_objective",
]
