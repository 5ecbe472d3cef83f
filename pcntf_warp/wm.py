"""World models: ELWM (energy-structured latent world model) and the capacity-matched Generic WM.

Typical use::

    from pcntf_warp import wm

    model = wm.load_checkpoint("runs/elwm")                      # a training folder or a .pt file
    state = model.encode(rgbd_history, proprio_history, meta)    # LatentState at the current time
    motion = model.predict_motion(state.repeat_interleave(C), candidate_actions)  # [N*C, K, ...] poses, twists

Training and evaluation (``train`` / ``val``: a ``WMBatch`` or a window dataset such as
``pcntf_warp.data.load_split``'s, whose windows a DataLoader cuts on demand)::

    result = wm.train_world_model("elwm", train, val, "runs/elwm", *wm.quick_config())
    result = wm.train_world_model("elwm", train, val, "runs/elwm", *wm.quick_config(), stop_after=10)
    result = wm.resume_training("runs/elwm", train, val)            # continues from runs/elwm/last.pt
    loss = model(batch, train_cfg, generator).loss                  # forward() is the training objective
    tables = wm.evaluate_benchmark({"elwm": [elwm], "generic": [generic]}, {"val": w1, "extrap": w2})
    tables = wm.evaluate_from_dirs({"elwm": ["runs/elwm"], "generic": ["runs/generic"]}, "data/wm")

Reference rows (no latent, no images): ``wm.train_reference(windows, wm.ReferenceConfig(kind="mlp" | "oracle"))``.
"""

from ._src.errors import CheckpointError, DatasetError
from ._src.io import claim_output, write_json
from ._src.wm.batch import META_FIELDS, PROPRIO_FIELDS, WMBatch
from ._src.wm.benchmark import (
    ABLATIONS,
    BENCH_MODELS,
    BENCH_SPLITS,
    benchmark_targets,
    benchmark_windows,
    discrimination,
    evaluate_benchmark,
    evaluate_from_dirs,
    format_tables,
    probe_slow_latent,
    regime_identifiability,
)
from ._src.wm.checkpoint import check_compatible, check_state_dict, load_checkpoint, read_checkpoint, save_checkpoint
from ._src.wm.config import ELWMConfig, TrainConfig, default_config, quick_config
from ._src.wm.decoders import Motion, compose_increments, motion_targets, relative_pose
from ._src.wm.evaluate import LONG_HORIZON, evaluate_model, random_init_like
from ._src.wm.integrator import StepTerms, discrete_gradient_step, integrate_control_step
from ._src.wm.losses import gather_windows, wm_objective
from ._src.wm.models import ELWM, GenericWM, LatentRollout, LatentState, WorldModel, build_model
from ._src.wm.physics import (
    SPEED_HEADS,
    EnvelopeConstants,
    PhysicsDecoderConfig,
    PhysicsDecoders,
    SceneSpeeds,
    consequence_targets,
    envelope_speed,
    evaluate_physics_decoders,
    load_physics_decoders,
    material_classes,
    save_physics_decoders,
    speed_inputs,
    train_physics_decoders,
    window_latents,
)
from ._src.wm.reference import ReferenceConfig, ReferenceMLP, load_reference, save_reference, train_reference
from ._src.wm.sigreg import sigreg
from ._src.wm.synthetic import synthetic_windows
from ._src.wm.train import (
    TrainResult,
    check_training_folder,
    default_loader,
    read_resume_state,
    resume_training,
    train_from_root,
    train_world_model,
)
from ._src.wm.windows import (
    BatchWindows,
    DatasetWindows,
    GlobalBatchSampler,
    as_windows,
    collate_windows,
    load_windows,
)

__all__ = [
    "EnvelopeConstants",
    "SPEED_HEADS",
    "envelope_speed",
    "PhysicsDecoderConfig",
    "PhysicsDecoders",
    "SceneSpeeds",
    "consequence_targets",
    "load_physics_decoders",
    "material_classes",
    "save_physics_decoders",
    "speed_inputs",
    "evaluate_physics_decoders",
    "train_physics_decoders",
    "window_latents",
    "ABLATIONS",
    "BENCH_MODELS",
    "BENCH_SPLITS",
    "LONG_HORIZON",
    "ReferenceConfig",
    "ReferenceMLP",
    "benchmark_targets",
    "benchmark_windows",
    "discrimination",
    "evaluate_benchmark",
    "load_reference",
    "probe_slow_latent",
    "regime_identifiability",
    "save_reference",
    "train_reference",
    "BatchWindows",
    "DatasetWindows",
    "CheckpointError",
    "DatasetError",
    "ELWM",
    "ELWMConfig",
    "GenericWM",
    "GlobalBatchSampler",
    "LatentRollout",
    "LatentState",
    "META_FIELDS",
    "Motion",
    "PROPRIO_FIELDS",
    "StepTerms",
    "TrainConfig",
    "TrainResult",
    "WMBatch",
    "WorldModel",
    "as_windows",
    "load_windows",
    "build_model",
    "check_compatible",
    "check_state_dict",
    "check_training_folder",
    "claim_output",
    "collate_windows",
    "compose_increments",
    "default_config",
    "default_loader",
    "discrete_gradient_step",
    "evaluate_from_dirs",
    "evaluate_model",
    "format_tables",
    "gather_windows",
    "integrate_control_step",
    "load_checkpoint",
    "motion_targets",
    "quick_config",
    "random_init_like",
    "read_checkpoint",
    "read_resume_state",
    "relative_pose",
    "resume_training",
    "save_checkpoint",
    "sigreg",
    "synthetic_windows",
    "train_from_root",
    "train_world_model",
    "wm_objective",
    "write_json",
]
