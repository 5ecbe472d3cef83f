"""Gradients through the simulator: find the braking command that stops a loaded robot on a mark.

A robot with a 30 kg payload cruises at 0.8 m/s; one constant command ``v`` is applied for 2 s. The Warp adjoint
kernels (``rollout_torch``) give ``d(final position) / d v``, and a few steps of gradient descent find the ``v``
that ends the run 1.0 m further along (a target that depends on the payload's inertia and the motor lag).

Run: ``.venv/bin/python -m examples.differentiable_stop``

Success looks like: the position error shrinks from about 0.5 m to below 1 cm within 30 steps.
"""

from __future__ import annotations

import numpy as np
import torch

from pcntf_warp.scenes import MATERIALS, Box, SceneDescription, description_grid
from pcntf_warp.sim import WorldStack, initial_state, robot_params, rollout_torch


def open_floor():
    """A 20 m x 20 m tile floor without obstacles, rasterised directly from a description (no USD file)."""
    desc = SceneDescription()
    desc.add_terrain("floor", Box((0.0, 0.0), (20.0, 20.0)), MATERIALS["tile"])
    return desc.robot, description_grid(desc, resolution=0.1)


def main(target: float = 1.0, steps: int = 30, lr: float = 0.6) -> dict:
    robot, grid = open_floor()
    worlds = WorldStack(grid)
    params = torch.tensor(robot_params(robot, payload_mass=30.0))
    state0 = torch.tensor(initial_state(0.0, 0.0, 0.0, 0.8, 0.0, robot))
    history = torch.tensor([[0.8, 0.0]])
    v = torch.tensor(0.0, requires_grad=True)
    errors = []
    for _ in range(steps):
        commands = torch.stack([v, torch.tensor(0.0)]).expand(1, 20, 2)
        final_x = rollout_torch(worlds, 0, params, commands, history, state0).states[0, -1, 0]
        error = final_x - target
        errors.append(float(error.detach()))
        (0.5 * error**2).backward()
        with torch.no_grad():
            v -= lr * v.grad
            v.grad.zero_()
    print(f"command {float(v.detach()):.3f} m/s; position error {abs(errors[0]):.3f} m -> {abs(errors[-1]):.4f} m")
    return {"command": float(v.detach()), "errors": errors}


if __name__ == "__main__":
    np.set_printoptions(precision=3)
    main()
