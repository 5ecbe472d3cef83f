"""PC-NTF navigation: the replanning cycle, its candidates, predictors, time-to-go fields and the projection
``Pi_C``, the methods of the paper (ANTF, Generic WM + MPC, PC-NTF) plus the oracle and the grid-field variants,
and the closed-loop benchmark of ``pcntf eval nav``.

Example (success: ``out["methods"]["oracle"]["success_rate"]`` near 1, ANTF's time-SPL below the oracle's)::

    from pathlib import Path
    from pcntf_warp.planning import NavConfig, NavModels, evaluate_nav, suite_scenes
    paths, scenes = suite_scenes("terrain", 1, 6, Path("runs/fields"))
    out = evaluate_nav(paths, scenes, NavConfig(episodes=6, scenes=1, methods=("antf-grid", "oracle")), NavModels())
"""

from ._src.planning.candidates import CandidateConfig, CommandLimits, candidate_commands, unicycle, wrap
from ._src.planning.evaluate import (
    MAP_KINDS,
    REGIME_MIX,
    SUITES,
    NavConfig,
    NavEpisode,
    NavModels,
    blank_scene,
    draw_regimes,
    episode_scores,
    evaluate_nav,
    load_world_models,
    nav_workers,
    optimal_time,
    plan_episodes,
    run_episodes,
    scene_field,
    suite_scenes,
    summarise,
    wilson_interval,
)
from ._src.planning.maps import KnownMaps, OnlineMaps
from ._src.planning.methods import ABLATION_METHODS, DEFAULT_METHODS, METHODS, MethodSpec
from ._src.planning.planner import (
    STAGES,
    CostConfig,
    Planner,
    PlannerConfig,
    candidate_costs,
    drop_stopped,
    ground_margin_speed,
    latency_summary,
    speed_change,
    terminal_turn_time,
)
from ._src.planning.predictors import (
    History,
    KinematicPredictor,
    Prediction,
    SimulatorPredictor,
    WorldModelPredictor,
    to_world,
)
from ._src.planning.projection import (
    ADMITTED,
    EMERGENCY_STOP,
    SLOWED,
    TURN_ONLY,
    ProjectionConfig,
    arc_is_safe,
    cells_hit,
    project,
    projection_flags,
    unsafe_mask,
)
from ._src.planning.timefield import GridTimeToGo, NeuralTimeToGo

__all__ = [
    "ABLATION_METHODS", "ADMITTED", "DEFAULT_METHODS", "EMERGENCY_STOP", "MAP_KINDS", "METHODS", "REGIME_MIX", "SLOWED",
    "STAGES", "SUITES", "TURN_ONLY", "CandidateConfig", "CommandLimits", "CostConfig", "GridTimeToGo", "History",
    "KinematicPredictor", "KnownMaps", "MethodSpec", "NavConfig", "NavEpisode", "NavModels", "NeuralTimeToGo",
    "OnlineMaps", "Planner", "PlannerConfig", "Prediction", "ProjectionConfig", "SimulatorPredictor",
    "WorldModelPredictor", "arc_is_safe", "blank_scene", "candidate_commands", "candidate_costs", "cells_hit",
    "draw_regimes", "drop_stopped", "episode_scores", "evaluate_nav", "ground_margin_speed", "latency_summary",
    "load_world_models", "nav_workers", "optimal_time", "plan_episodes", "project", "projection_flags", "run_episodes",
    "scene_field", "speed_change", "suite_scenes", "summarise", "terminal_turn_time", "to_world", "unicycle",
    "unsafe_mask", "wilson_interval", "wrap",
]
