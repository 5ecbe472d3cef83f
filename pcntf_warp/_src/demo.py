"""The main job, ``pcntf demo``: one scene, a batch of rollouts under different payloads and grounds, and what
they show (PNG over the map, animated USD over the scene, JSON summary).

For each episode the demo plans the geometric shortest path (grid Eikonal solve with the clearance speed, footprint
inflated) and tracks it closed-loop with pure pursuit in the physical simulator, under every payload and ground
friction: the same plan and the same tracker meet different physics.

Success looks like: the robots reach their goals (``time_to_goal``), later when heavy on high rolling resistance,
sliding and bumping where friction is low (a geometry-only plan is not physically consistent, which is what
PC-NTF corrects); no rollout passes through a wall (``min_clearance_m`` stays at the footprint radius); the energy
balance of every rollout closes to float32 round-off (``max_energy_residual`` about 1e-6 of the kinetic energy).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class DemoConfig:
    """What the demo runs."""

    suite: str = "terrain"
    seed: int = 0
    episodes: int = 3  # episodes of the scene to drive from (one per terrain bay)
    payloads: tuple[float, ...] = (0.0, 15.0, 35.0)  # [kg]
    friction_scales: tuple[float, ...] = (1.0, 0.4)  # nominal and slippery ground
    steps: int = 120  # control steps (dt = 0.1 s)
    speed: float = 0.9  # commanded forward speed [m/s]


def pursuit_command(path: np.ndarray, arc: np.ndarray, pose, robot, speed: float, lookahead: float = 0.5):
    """Pure-pursuit command ``(v, omega)`` that steers the pose ``(x, y, yaw)`` along the polyline ``path [M, 2]``
    (cumulative arc length ``arc [M]``) at ``speed`` [m/s], towards the point ``lookahead`` [m] ahead of the nearest
    path point; it turns on the spot while the heading error exceeds 60 degrees and stops within 0.15 m of the end."""
    x, y, yaw = (float(v) for v in pose[:3])
    if np.hypot(path[-1, 0] - x, path[-1, 1] - y) < 0.15:
        return 0.0, 0.0
    nearest = int(np.argmin(np.linalg.norm(path - (x, y), axis=1)))
    target = [np.interp(arc[nearest] + lookahead, arc, path[:, i]) for i in range(2)]
    err = math.atan2(target[1] - y, target[0] - x) - yaw
    err = math.atan2(math.sin(err), math.cos(err))
    omega = float(np.clip(2.5 * err, -robot.max_yaw_rate, robot.max_yaw_rate))
    return (0.0 if abs(err) > math.radians(60) else speed * math.cos(err)), omega


def track_paths(worlds, world, params, paths, starts, robot, steps: int, speed: float, sim):
    """Drive every robot closed-loop along its path with :func:`pursuit_command`, one control step at a time
    through :class:`~pcntf_warp._src.env.vector.NavVectorEnv` (``worlds``: the scenes); returns the
    :class:`~.sim.result.Rollout` of all steps."""
    from ..sim import PARAM_FIELDS, Rollout
    from .env.vector import EnvConfig, NavVectorEnv, history_for

    n = len(paths)
    arcs = [np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))]) for p in paths]
    delays = np.asarray(params)[:, PARAM_FIELDS.index("actuation_delay")]
    env = NavVectorEnv(worlds, EnvConfig(max_steps=steps, terminate_on_collision=False, render=False,
                                         history=history_for(delays, sim.dt)), sim)
    env.reset(np.asarray(starts), params, world=world)
    subs, energy, contact = [env.state[:, None]], [], []
    for _ in range(steps):
        cmd = np.array([pursuit_command(paths[i], arcs[i], env.state[i], robot, speed) for i in range(n)], np.float32)
        _, _, _, _, info = env.step(cmd)
        subs.append(info["substates"])
        energy.append(info["energy"])
        contact.append(info["contact"])
    return Rollout(np.concatenate(subs, 1), np.concatenate(energy, 1), np.concatenate(contact, 1), sim.substeps,
                   np.asarray(params), sim.dt)


def geometric_path(scene, start, goal) -> np.ndarray:
    """The geometric shortest path ``[M, 2]`` [m] for the robot's centre from ``start`` to ``goal``."""
    from .eikonal.query import extract_path
    from .eikonal.solver import solve_eikonal
    from .eikonal.speed import footprint_blocked, geometric_speed

    r = scene.robot.footprint_radius
    solution = solve_eikonal(scene.grid, goal, geometric_speed(scene.grid, r), blocked=footprint_blocked(scene.grid, r))
    return extract_path(solution, start[:2]).points


def run_demo(out_dir, config: DemoConfig = DemoConfig(), scene_path=None, device: str = "cpu") -> dict:
    """Run the demo, writing ``scene.usda`` (unless a scene is given), ``rollouts.png``, ``rollouts.usda`` and
    ``summary.json`` to ``out_dir``; return the summary."""
    from ..sim import SimConfig, robot_params
    from .io import write_json
    from .scenes.authoring import write_scene
    from .scenes.loader import load_scene
    from .scenes.suites import generate
    from .sim.usd_export import write_rollouts_usd

    if config.steps < 1:
        from .errors import ArgumentError

        raise ArgumentError(f"steps must be >= 1, got {config.steps}")
    from .runtime import resolve_device

    device = resolve_device(device)  # before anything is written
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if scene_path is None:
        scene_path = out / "scene.usda"
        write_scene(generate(config.suite, config.seed, episodes=max(config.episodes, 3)), scene_path)
    scene = load_scene(scene_path, device=device)
    sim = SimConfig()
    episodes = scene.episodes[: config.episodes] or ()
    if not episodes:
        from .scenes.authoring import Episode

        x, y, yaw = scene.robot_pose
        episodes = (Episode("robot_pose", (x, y, yaw), (x + 3 * math.cos(yaw), y + 3 * math.sin(yaw))),)
    rows, params, paths, starts = [], [], [], []
    for ep in episodes:
        path = geometric_path(scene, ep.start, ep.goal)
        for payload in config.payloads:
            for mu_scale in config.friction_scales:
                rows.append(dict(episode=ep.name, payload_mass=payload, friction_scale=mu_scale, goal=list(ep.goal),
                                 planned_path_length=float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())))
                params.append(robot_params(scene.robot, payload_mass=payload, friction_scale=mu_scale))
                paths.append(path)
                starts.append(ep.start)
    t0 = time.perf_counter()
    roll = track_paths([scene], 0, np.stack(params), paths, starts, scene.robot, config.steps, config.speed, sim)
    elapsed = time.perf_counter() - t0

    states = roll.states
    ke = roll.kinetic_energy()
    residual = np.abs(roll.energy_residual()).max(axis=1) / np.maximum(ke.max(axis=1), 1e-9)
    flows = roll.energy.sum(axis=1)
    for i, row in enumerate(rows):
        xy = states[i, :, :2]
        row.update(
            final_pose=[float(v) for v in states[i, -1, :3]],
            distance_travelled=float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum()),
            final_distance_to_goal=float(np.linalg.norm(xy[-1] - np.asarray(row["goal"]))),
            time_to_goal=_arrival_time(xy, row["goal"], sim.dt),
            max_speed=float(np.hypot(states[i, :, 3], states[i, :, 4]).max()),
            contact_steps=int(roll.step_contact[i].sum()),
            actuator_work=float(flows[i, 0]), slip_dissipation=float(flows[i, 1]),
            rolling_dissipation=float(flows[i, 2]), contact_dissipation=float(flows[i, 3]),
            max_energy_residual=float(residual[i]),
        )
    summary = {
        "scene": str(scene_path),
        "rollouts": len(rows),
        "steps": config.steps,
        "dt": sim.dt,
        "substeps": sim.substeps,
        "simulate_seconds": elapsed,
        "max_energy_residual": float(residual.max()),
        "min_clearance_m": float(_min_clearance(scene, states)),
        "results": rows,
        "outputs": {"png": str(out / "rollouts.png"), "usd": str(out / "rollouts.usda"),
                    "json": str(out / "summary.json")},
    }
    _plot(scene, states, rows, out / "rollouts.png")
    names = [f"{r['episode']}_p{r['payload_mass']:g}_mu{r['friction_scale']:g}".replace(".", "_") for r in rows]
    write_rollouts_usd(out / "rollouts.usda", scene_path, states[..., :3], sim.dt, scene.robot.footprint_radius, names)
    write_json(out / "summary.json", summary)
    return summary


def _arrival_time(xy: np.ndarray, goal, dt: float, radius: float = 0.3):
    """First time [s] the robot comes within ``radius`` [m] of the goal, or None."""
    near = np.nonzero(np.linalg.norm(xy - np.asarray(goal), axis=1) < radius)[0]
    return float(near[0] * dt) if len(near) else None


def _min_clearance(scene, states) -> float:
    """Smallest distance [m] between a robot centre and an obstacle over all rollouts (>= footprint radius when
    nothing penetrates)."""
    return float(scene.grid.sample("sdf", states[:, :, :2].reshape(-1, 2)).min())


def _plot(scene, states, rows, dest) -> None:
    import matplotlib

    from .io import save_figure
    from .scenes.render import plot_scene

    ax = plot_scene(scene, episodes=True, title="geometric plan executed under different payloads and grounds")
    payloads = sorted({r["payload_mass"] for r in rows})
    scales = sorted({r["friction_scale"] for r in rows}, reverse=True)
    cmap = matplotlib.colormaps["viridis"]
    for i, r in enumerate(rows):
        color = cmap(payloads.index(r["payload_mass"]) / max(1, len(payloads) - 1))
        style = ["-", "--", ":"][scales.index(r["friction_scale"]) % 3]
        ax.plot(states[i, :, 0], states[i, :, 1], style, color=color, lw=1.4,
                label=f"payload {r['payload_mass']:.0f} kg, mu x{r['friction_scale']:.1f}" if i < len(payloads) * len(
                    scales) else None)
        ax.plot(states[i, -1, 0], states[i, -1, 1], "o", color=color, ms=3)
    handles, labels = ax.get_legend_handles_labels()
    legend = ax.get_legend()
    ax.legend(handles, labels, loc="lower left", bbox_to_anchor=(1.01, 0.0), fontsize=7, frameon=False)
    if legend is not None:
        ax.add_artist(legend)
    save_figure(ax.figure, dest)
