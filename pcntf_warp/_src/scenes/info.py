"""Summaries of loaded scenes (``pcntf scene info``)."""

from __future__ import annotations

import numpy as np

from .grid import FREE, OBSTACLE, UNKNOWN


def scene_info(scene) -> dict:
    """A JSON-able summary: size, resolution, free fraction, obstacles, materials, robot, episodes."""
    g = scene.grid
    cells = g.occupancy.size
    materials = []
    for i, m in enumerate(g.materials):
        share = float(np.mean((g.material == i) & (g.occupancy == FREE)))
        materials.append({"name": m.name, "friction": m.friction, "rolling_resistance": m.rolling_resistance,
                          "color": list(m.color), "free_area_fraction": share})
    return {
        "path": scene.path,
        "suite": scene.suite,
        "seed": scene.seed,
        "description": scene.description,
        "size_m": [float(v) for v in g.size],
        "resolution_m": g.resolution,
        "grid": g.to_json(),
        "free_fraction": float(np.sum(g.occupancy == FREE) / cells),
        "obstacle_fraction": float(np.sum(g.occupancy == OBSTACLE) / cells),
        "unknown_fraction": float(np.sum(g.occupancy == UNKNOWN) / cells),
        "obstacle_count": len(scene.obstacles),
        "terrain_patch_count": len(scene.terrain),
        "materials": materials,
        "robot": scene.robot.to_dict(),
        "robot_pose": list(scene.robot_pose),
        "episodes": [{"name": e.name, "start": list(e.start), "goal": list(e.goal), "payload_mass": e.payload_mass}
                     for e in scene.episodes],
    }


def info_lines(info: dict) -> list[str]:
    """Human-readable lines of :func:`scene_info`."""
    r = info["robot"]
    lines = [
        f"scene       {info['path']}  ({info['suite']}, seed {info['seed']})",
        f"            {info['description']}",
        f"size        {info['size_m'][0]:.2f} x {info['size_m'][1]:.2f} m at {info['resolution_m']:.3f} m/cell "
        f"({info['grid']['shape'][1]} x {info['grid']['shape'][0]} cells)",
        f"free        {100 * info['free_fraction']:.1f}%   obstacle {100 * info['obstacle_fraction']:.1f}%   "
        f"unknown {100 * info['unknown_fraction']:.1f}%",
        f"obstacles   {info['obstacle_count']}   terrain patches {info['terrain_patch_count']}",
        "materials   " + ", ".join(f"{m['name']} (mu {m['friction']:.2f}, C_rr {m['rolling_resistance']:.3f}, "
                                   f"{100 * m['free_area_fraction']:.0f}% of the map)" for m in info["materials"]),
        f"robot       mass {r['mass']:.1f} kg + payload {r['payload_mass']:.1f} kg, "
        f"wheel base {r['wheel_base']:.2f} m, "
        f"wheel radius {r['wheel_radius']:.3f} m, footprint {r['footprint_radius']:.2f} m",
        f"            limits {r['max_speed']:.2f} m/s, {r['max_yaw_rate']:.2f} rad/s, {r['max_accel']:.2f} m/s^2, "
        f"{r['max_wheel_torque']:.2f} N m; motor tau {r['motor_time_constant']:.3f} s, delay "
        f"{r['actuation_delay']:.3f} s",
        f"episodes    {len(info['episodes'])}",
    ]
    return lines
