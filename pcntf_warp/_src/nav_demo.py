"""The main job, ``pcntf demo``: PC-NTF against ANTF (and the simulator oracle) on the default scene, under a
changed payload and ground.

The default scene is the terrain suite's seed 0 (a gravel short cut, a wet corner, a narrow passage); its first
three episodes (one per bay) are driven closed loop in the Warp simulator with a 40 kg payload (beyond the 32 kg of
the world model's training) on ground whose friction is halved, by ANTF and PC-NTF on the scene's neural time field,
the same two on the grid solver's field (``antf-grid``, ``pcntf-grid``: what the planner does when the field is
exact) and the simulator oracle. ELWM, its physics decoders and the scene's time
field load from the small checkpoints shipped in ``checkpoints/`` (a field for another scene is trained on the spot
and cached in the output folder, the time it takes said).

Success looks like: the oracle and ``pcntf-grid`` reach the goals and keep off the grass field that ``antf-grid``
crosses (``trajectories.png``); the decoded ``s_eff`` in ``fields.png`` resembles the oracle's true envelope;
PC-NTF, following its neural field's route (README, "Route following in the closed loop"), reaches all three goals
as well, and ANTF, on the geometric field, crosses the grass like ``antf-grid`` or misses a goal. ``fields.png``
shows the geometric field ANTF plans on beside the field conditioned on the decoded ``s_eff``;
``trajectories.usda`` animates every run over the scene in any USD viewer; ``summary.json`` holds the figures.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

#: The small checkpoints the demo ships with (regenerate: README "Shipped checkpoints").
CHECKPOINTS = Path(__file__).resolve().parents[2] / "checkpoints"


@dataclass(frozen=True)
class NavDemoConfig:
    suite: str = "terrain"
    seed: int = 0
    episodes: int = 3
    payload: float = 40.0  # [kg]
    friction_scale: float = 0.5
    methods: tuple[str, ...] = ("antf", "pcntf", "antf-grid", "pcntf-grid", "oracle")
    max_steps: int | None = None  # cap on control steps per episode (default: the benchmark's 2 t* + 10 s)
    field_steps: int | None = 300  # neural-field training steps (the shipped field of the default scene has 300)
    # torch threads of the run. 1: on an idle 2-core machine 2 threads are 1.5x faster (52 against 79 s for the whole
    # demo), but beside two busy processes they ran PC-NTF's episodes in 1,039 s against 23 s alone (oversubscribed
    # OpenMP waits), where 1 thread ran about 10x faster than 2 (README, "The two commands")
    threads: int = 1


def run_nav_demo(out_dir, config: NavDemoConfig = NavDemoConfig(), scene_path=None, elwm=None, physics=None,
                 log=print) -> dict:
    """Run the demo into ``out_dir`` (see the module docstring) with ``config.threads`` torch threads (the caller's
    count restored afterwards); returns the summary."""
    from .runtime import torch_threads

    with torch_threads(config.threads):
        return _run_nav_demo(out_dir, config, scene_path, elwm, physics, log)


def _run_nav_demo(out_dir, config: NavDemoConfig, scene_path, elwm, physics, log) -> dict:
    from .env.vector import Regime
    from .io import write_json
    from .planning.evaluate import (
        NavConfig,
        NavEpisode,
        episode_rows,
        load_world_models,
        optimal_time,
        plot_trajectories,
        run_episodes,
        scene_field,
        summarise,
    )
    from .planning.methods import METHODS
    from .scenes.authoring import write_scene
    from .scenes.loader import load_scene
    from .scenes.suites import generate
    from .sim.usd_export import write_rollouts_usd

    out = Path(out_dir)
    wms = {METHODS[m].world_model for m in config.methods} - {None}
    models = load_world_models(wms, elwm or CHECKPOINTS / "elwm.pt", None, physics or CHECKPOINTS)
    default_scene = scene_path is None
    scene = None if default_scene else load_scene(scene_path)  # a bad file fails before anything is written
    out.mkdir(parents=True, exist_ok=True)
    if default_scene:
        scene_path = out / "scene.usda"
        write_scene(generate(config.suite, config.seed, episodes=max(config.episodes, 3)), scene_path)
        scene = load_scene(scene_path)
    regime = Regime(payload_mass=config.payload, friction_scale=config.friction_scale)
    queries = [(e.start, e.goal) for e in scene.episodes][: config.episodes]
    if not queries:
        from .env.gym_env import sample_queries

        queries = sample_queries(scene, config.episodes, np.random.default_rng(config.seed))
    eps = [NavEpisode(0, tuple(s), tuple(g), regime, "demo", i) for i, (s, g) in enumerate(queries)]
    for e in eps:
        e.t_star, e.geodesic = optimal_time(scene, e)
    nav_cfg = NavConfig(episodes=len(eps), methods=tuple(config.methods), scenes=1, field_steps=config.field_steps)
    t0 = time.perf_counter()
    models.fields[0] = scene_field(scene, CHECKPOINTS if default_scene else out / "cache", nav_cfg, log=log)
    field_s = time.perf_counter() - t0
    rows, trajectories, planners, timing = {}, {}, {}, {}
    for name in config.methods:
        t0 = time.perf_counter()
        res = run_episodes(METHODS[name], scene, eps, models, nav_cfg, seed=config.seed, max_cycles=config.max_steps)
        timing[name] = time.perf_counter() - t0
        rows[name] = episode_rows(res, eps, seeds=range(len(eps)))
        trajectories[name], planners[name] = res["trajectory"], res["planner"]
        log(f"{name}: {sum(r['success'] for r in rows[name])}/{len(eps)} reached, {timing[name]:.0f} s")
    plot_trajectories(scene, eps, trajectories, out / "trajectories.png")
    _plot_fields(scene, eps[0], planners, out / "fields.png")
    names = [f"{m.replace('-', '_')}_ep{j}" for m in config.methods for j in range(len(eps))]
    steps = max(trajectories[m].shape[1] for m in config.methods)
    # a finished robot stays where it ended: pad every run with its last pose to the longest run
    poses = np.concatenate([np.concatenate([tr, np.repeat(tr[:, -1:], steps - tr.shape[1], 1)], 1)
                            for tr in (trajectories[m] for m in config.methods)])
    write_rollouts_usd(out / "trajectories.usda", scene_path, poses, 0.1, scene.robot.footprint_radius, names)
    summary = {
        "scene": str(scene_path), "regime": regime.vector(), "episodes": len(eps),
        "t_star": [e.t_star for e in eps], "field_seconds": field_s, "method_seconds": timing,
        "methods": {m: {**summarise(rows[m]), "per_episode": rows[m]} for m in config.methods},
        "outputs": {"trajectories": str(out / "trajectories.png"), "fields": str(out / "fields.png"),
                    "usd": str(out / "trajectories.usda"), "json": str(out / "summary.json")},
    }
    write_json(out / "summary.json", summary)
    return summary


def _plot_fields(scene, ep, planners: dict, dest: Path) -> None:
    """The time-to-go of the first episode's goal as each method's field gives it, and its planning speed."""
    from .io import new_figure, save_figure

    g = scene.grid
    xs, ys = g.cell_centers()
    pts = np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2)
    names = list(planners)
    fig, axes = new_figure(2, len(names), figsize=(4.2 * len(names), 7.5))
    axes = np.asarray(axes).reshape(2, len(names))
    extent = (g.origin[0], g.origin[0] + g.shape[1] * g.resolution, g.origin[1],
              g.origin[1] + g.shape[0] * g.resolution)
    for j, name in enumerate(names):
        p = planners[name]
        t, _ = p.field.query_subset([0], pts[None], grad=False, along_route=False)  # the field, not a route
        t = t.reshape(g.shape)
        t[~np.isfinite(t)] = np.nan
        im = axes[0, j].imshow(t, origin="lower", extent=extent, cmap="viridis")
        axes[0, j].plot(*ep.goal, "r*", ms=10)
        axes[0, j].set_title(f"{name}: T to goal [s] ({p.field.kind} field)", fontsize=8)
        fig.colorbar(im, ax=axes[0, j], shrink=0.7)
        s = np.where(g.free, p.speed_grids[0], np.nan)
        im = axes[1, j].imshow(s, origin="lower", extent=extent, cmap="magma", vmin=0.0,
                               vmax=float(scene.robot.max_speed))
        axes[1, j].set_title(f"{name}: planning speed [m/s]", fontsize=8)
        fig.colorbar(im, ax=axes[1, j], shrink=0.7)
    save_figure(fig, dest)


__all__ = ["CHECKPOINTS", "NavDemoConfig", "run_nav_demo"]
