"""End-to-end fine-tuning: PC-NTF's closed loop made differentiable (soft candidate selection, masked projection,
the Warp simulator's adjoint), and the loop that tunes ELWM, its physics decoders and the time fields with it.

Example::

    from pathlib import Path
    from pcntf_warp.finetune import FinetuneConfig, finetune, scene_fields, save_finetuned
    from pcntf_warp.scenes import load_scene
    from pcntf_warp.wm import load_checkpoint
    from pcntf_warp._src.wm.physics import load_physics_decoders
    scenes = [load_scene("scenes/terrain_0.usda")]
    fields, sources = scene_fields(scenes, Path("runs/fields"), quick=False)
    result = finetune(load_checkpoint("runs/elwm"), load_physics_decoders("runs/physics/elwm_physics.pt"),
                      scenes, fields, FinetuneConfig(steps=120))
    # result.history: per-step losses (time-to-go + elapsed, clearance, consistency, Eikonal), gradient norms

One differentiable segment (what the finite-difference tests check)::

    from pcntf_warp.finetune import SoftPlanner, WarpStep, drive_segment, segment_losses, detached_parameters
    seg = drive_segment(planner, WarpStep(worlds, world, params), sensing, state0, past0, cycles=8, temperature=0.2)
    losses = segment_losses(planner, seg, params, detached_parameters(planner.field), eikonal_points)
    losses["total"].backward()
"""

from ._src.finetune.closed_loop import (
    RecordedSensing,
    ReferenceStep,
    Segment,
    Sensed,
    SoftPlanConfig,
    SoftPlanner,
    WarpStep,
    candidate_heads_loss,
    consistency_group,
    consistency_loss,
    detached_parameters,
    drive_segment,
    segment_losses,
    sense,
    soft_weights,
)
from ._src.finetune.train import (
    DEFAULT_FINETUNE,
    DEFAULT_SCENES,
    FinetuneConfig,
    FinetuneResult,
    finetune,
    plot_losses,
    save_finetuned,
    scene_fields,
    training_episodes,
)

__all__ = [
    "DEFAULT_FINETUNE", "DEFAULT_SCENES", "FinetuneConfig", "FinetuneResult", "RecordedSensing", "ReferenceStep",
    "Segment", "Sensed", "SoftPlanConfig", "SoftPlanner", "WarpStep", "candidate_heads_loss", "consistency_group",
    "consistency_loss", "detached_parameters",
    "drive_segment", "finetune", "plot_losses", "save_finetuned", "scene_fields", "segment_losses", "sense",
    "soft_weights", "training_episodes",
]
