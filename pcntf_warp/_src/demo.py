"""The main job, ``pcntf demo``: one scene, a batch of rollouts under different payloads and grounds, and what
they show (PNG over the map, animated USD over the scene, JSON summary).

Success looks like: the same open-loop commands give visibly different trajectories; heavier payloads travel less
far on high-rolling-resistance ground and slide wider where friction is low; no rollout passes through a wall; the
energy balance of every rollout closes to float32 round-off (``max_energy_residual`` ~1e-6 of the kinetic energy).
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
    steps: int = 60  # control steps (dt = 0.1 s)
    speed: float = 0.9  # commanded forward speed [m/s]


def open_loop_commands(start, goal, robot, steps: int, speed: float, dt: float) -> np.ndarray:
    """``[steps, 2]`` commands: turn on the spot towards the goal, then drive straight at ``speed``."""
    heading = math.atan2(goal[1] - start[1], goal[0] - start[0])
    err = math.atan2(math.sin(heading - start[2]), math.cos(heading - start[2]))
    turn_rate = 0.8 * robot.max_yaw_rate
    turn_steps = min(steps, int(math.ceil(abs(err) / (turn_rate * dt))))
    cmd = np.zeros((steps, 2), np.float32)
    if turn_steps:
        cmd[:turn_steps, 1] = err / (turn_steps * dt)
    cmd[turn_steps:, 0] = speed
    return cmd


def run_demo(out_dir, config: DemoConfig = DemoConfig(), scene_path=None, device: str = "cpu") -> dict:
    """Run the demo, writing ``scene.usda`` (unless a scene is given), ``rollouts.png``, ``rollouts.usda`` and
    ``summary.json`` to ``out_dir``; return the summary."""
    from .io import write_json
    from .scenes.authoring import write_scene
    from .scenes.loader import load_scene
    from .scenes.suites import generate
    from .sim.rollout import SimConfig, WorldStack, initial_state, robot_params, simulate
    from .sim.usd_export import write_rollouts_usd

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
    rows, params, commands, state0 = [], [], [], []
    for ep in episodes:
        cmd = open_loop_commands(ep.start, ep.goal, scene.robot, config.steps, config.speed, sim.dt)
        for payload in config.payloads:
            for mu_scale in config.friction_scales:
                rows.append(dict(episode=ep.name, payload_mass=payload, friction_scale=mu_scale, goal=list(ep.goal)))
                params.append(robot_params(scene.robot, payload_mass=payload, friction_scale=mu_scale))
                commands.append(cmd)
                state0.append(initial_state(*ep.start))
    worlds = WorldStack(scene.grid, device=device)
    t0 = time.perf_counter()
    roll = simulate(worlds, 0, np.stack(params), np.stack(commands), state0=np.stack(state0), config=sim)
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
    names = [f"{r['episode']}_p{int(r['payload_mass'])}_mu{r['friction_scale']:.1f}".replace(".", "_") for r in rows]
    write_rollouts_usd(out / "rollouts.usda", scene_path, states[..., :3], sim.dt, scene.robot.footprint_radius, names)
    write_json(out / "summary.json", summary)
    return summary


def _min_clearance(scene, states) -> float:
    """Smallest distance [m] between a robot centre and an obstacle over all rollouts (>= footprint radius when
    nothing penetrates)."""
    return float(scene.grid.sample("sdf", states[:, :, :2].reshape(-1, 2)).min())


def _plot(scene, states, rows, dest) -> None:
    import matplotlib.pyplot as plt

    from .io import save_figure
    from .scenes.render import plot_scene

    ax = plot_scene(scene, episodes=False, title="same commands, different payloads and grounds")
    payloads = sorted({r["payload_mass"] for r in rows})
    scales = sorted({r["friction_scale"] for r in rows}, reverse=True)
    cmap = plt.get_cmap("viridis")
    for i, r in enumerate(rows):
        color = cmap(payloads.index(r["payload_mass"]) / max(1, len(payloads) - 1))
        style = ["-", "--", ":"][scales.index(r["friction_scale"]) % 3]
        ax.plot(states[i, :, 0], states[i, :, 1], style, color=color, lw=1.4,
                label=f"payload {r['payload_mass']:.0f} kg, mu x{r['friction_scale']:.1f}" if i < len(payloads) * len(
                    scales) else None)
        ax.plot(states[i, -1, 0], states[i, -1, 1], "o", color=color, ms=3)
    ax.plot([], [], " ", label="start of each group: episode start")
    handles, labels = ax.get_legend_handles_labels()
    legend = ax.get_legend()
    ax.legend(handles, labels, loc="lower left", bbox_to_anchor=(1.01, 0.0), fontsize=7, frameon=False)
    if legend is not None:
        ax.add_artist(legend)
    save_figure(ax.figure, dest)
