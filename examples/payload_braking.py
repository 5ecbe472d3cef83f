"""Payload changes how far a robot needs to stop: author a USD scene, load it through Newton, roll out a batch.

Authors a 12 m x 4 m tiled hall as USD (``pcntf_warp.scenes``), loads it back through ``newton.ModelBuilder``,
drives the robot along the hall at 0.9 m/s under four payloads, commands a stop, and prints each stopping
distance with the energy balance of the whole batch.

Run: ``.venv/bin/python -m examples.payload_braking [--out out/examples/hall.usda]``

Success looks like: stopping distances that grow with the payload, about 0.43 m bare to 0.72 m with 60 kg (the servo
gain is set for the bare robot), and an energy-balance residual of a few microjoules: the kinetic energy lost
is exactly the work and dissipation the simulator recorded.
"""

from __future__ import annotations

import argparse

import numpy as np

from pcntf_warp.scenes import MATERIALS, Box, SceneDescription, load_scene, write_scene
from pcntf_warp.sim import WorldStack, initial_state, robot_params, simulate


def hall() -> SceneDescription:
    desc = SceneDescription(description="a 12 m x 4 m tiled hall")
    desc.add_terrain("floor", Box((6.0, 2.0), (12.0, 4.0)), MATERIALS["tile"])
    for name, center, size in (("south", (6.0, 0.05), (12.0, 0.1)), ("north", (6.0, 3.95), (12.0, 0.1)),
                               ("west", (0.05, 2.0), (0.1, 4.0)), ("east", (11.95, 2.0), (0.1, 4.0))):
        desc.add_obstacle(name, Box(center, size), 1.0)
    desc.robot_pose = (1.0, 2.0, 0.0)
    return desc


def main(out: str = "out/examples/hall.usda", payloads=(0.0, 20.0, 40.0, 60.0), speed: float = 0.9) -> dict:
    write_scene(hall(), out)
    scene = load_scene(out)
    x, y, psi = scene.robot_pose
    params = np.stack([robot_params(scene.robot, payload_mass=p) for p in payloads])
    state0 = initial_state(x, y, psi, speed, 0.0, scene.robot)
    commands = np.zeros((len(payloads), 30, 2), np.float32)  # stop at t = 0 ...
    history = np.tile(np.array([speed, 0.0], np.float32), (len(payloads), 1))  # ... after cruising at `speed`
    rollout = simulate(WorldStack(scene.grid), 0, params, commands, prev_command=history, state0=state0)
    distances = rollout.states[:, -1, 0] - x
    for payload, d in zip(payloads, distances):
        print(f"payload {payload:4.0f} kg: stops after {d:.3f} m")
    residual = float(np.abs(rollout.energy_residual()).max())
    print(f"largest energy-balance residual of a substep: {residual:.1e} J")
    return {"stopping_distance_m": distances.tolist(), "energy_residual_j": residual}


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="out/examples/hall.usda")
    main(parser.parse_args().out)
