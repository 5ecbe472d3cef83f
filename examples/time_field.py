"""Arrival-time field and shortest path on an imported real occupancy map.

Solves the Eikonal equation ``S |grad T| = 1`` with the clearance speed of neural time fields on
``scenes/lse_arena.usda`` (a ROS map_server map of a real lab arena, imported with ``pcntf scene import-rosmap``)
from its first episode's goal, follows ``-grad T`` from the start and writes a PNG of the field with the path.

Run: ``.venv/bin/python -m examples.time_field [--out out/examples/time_field.png]``

Success looks like: the path reaches the goal, its length is at least the straight-line distance, and the PNG
shows the path bending around the arena's obstacles.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from pcntf_warp.eikonal import extract_path, geometric_speed, save_time_field_png, solve_eikonal
from pcntf_warp.scenes import load_scene

SCENE = Path(__file__).resolve().parents[1] / "scenes" / "lse_arena.usda"


def main(out: str = "out/examples/time_field.png") -> dict:
    scene = load_scene(SCENE)
    episode = scene.episodes[0]
    speed = geometric_speed(scene.grid, scene.robot.footprint_radius)
    solution = solve_eikonal(scene.grid, episode.goal, speed)
    path = extract_path(solution, episode.start[:2])
    straight = float(np.hypot(*(np.subtract(episode.goal, episode.start[:2]))))
    save_time_field_png(solution, out, paths=[path.points], title="T [s] on the imported arena map")
    print(f"path reached the goal: {path.reached}; length {path.length:.2f} m (straight line {straight:.2f} m)")
    print(f"wrote {out}")
    return {"reached": bool(path.reached), "length_m": float(path.length), "straight_m": straight, "png": out}


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="out/examples/time_field.png")
    main(parser.parse_args().out)
