"""Gradients of rollouts through Warp's adjoint kernel: against torch autograd of the float64 reference and against
finite differences, with respect to commands, initial state and physical parameters."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pcntf_warp.sim import (
    PARAM_FIELDS,
    RolloutEngine,
    SimConfig,
    WorldStack,
    initial_state,
    reference_fields,
    robot_params,
    rollout_reference,
    rollout_torch,
)


def workload(scene, rng, b=6, steps=10):
    params = np.stack([robot_params(scene.robot, payload_mass=rng.uniform(0, 25), friction_scale=rng.uniform(0.5, 1.2))
                       for _ in range(b)])
    cmd = rng.uniform([0.2, -1.5], [1.0, 1.5], (b, steps, 2)).astype(np.float32)
    x0 = np.stack([initial_state(rng.uniform(0.8, 2.2), rng.uniform(0.8, 1.4), rng.uniform(-0.5, 0.5), v=0.3,
                                 robot=scene.robot) for _ in range(b)])
    return params, cmd, x0


def loss_of(states, energy):
    """A scalar touching positions, heading, velocities and the energy flows."""
    return (states[:, -1, 0] ** 2 + 2 * states[:, -1, 1] + states[:, :, 2].sum(1) + states[:, -1, 3]).sum() \
        + 0.1 * energy[..., 1].sum() + 0.01 * energy[..., 0].sum()


def test_adjoint_matches_torch_autograd_of_the_reference(flat_scene, rng):
    g = flat_scene.grid
    params, cmd, x0 = workload(flat_scene, rng)
    p = torch.tensor(params, requires_grad=True)
    c = torch.tensor(cmd, requires_grad=True)
    s0 = torch.tensor(x0, requires_grad=True)
    r = rollout_torch(WorldStack(g), 0, p, c, state0=s0)
    assert r.contact.sum() == 0  # a smooth region of the dynamics
    loss_of(r.substates, r.energy).backward()

    fields = reference_fields(g, torch, dtype=torch.float64)
    p64 = torch.tensor(params, dtype=torch.float64, requires_grad=True)
    c64 = torch.tensor(cmd, dtype=torch.float64, requires_grad=True)
    s64 = torch.tensor(x0, dtype=torch.float64, requires_grad=True)
    states, energy, _ = rollout_reference(torch, fields, torch.tensor(g.origin, dtype=torch.float64), g.resolution,
                                          p64, c64, torch.zeros((len(cmd), 2), dtype=torch.float64), s64)
    loss_of(states, energy).backward()

    for got, want, name in ((c.grad, c64.grad, "commands"), (s0.grad, s64.grad, "state0"), (p.grad, p64.grad,
                                                                                             "params")):
        want = want.numpy()
        scale = np.abs(want).max()
        assert scale > 0
        np.testing.assert_allclose(got.numpy(), want, atol=2e-3 * scale, err_msg=name)


def test_gradients_match_finite_differences(flat_scene, rng):
    """Central differences of the float32 kernel itself, on a few entries of each input."""
    worlds = WorldStack(flat_scene.grid)
    params, cmd, x0 = workload(flat_scene, rng, b=3, steps=8)

    def loss(p, c, s):
        r = rollout_torch(worlds, 0, p, c, state0=s)
        return loss_of(r.substates, r.energy)

    p = torch.tensor(params, requires_grad=True)
    c = torch.tensor(cmd, requires_grad=True)
    s = torch.tensor(x0, requires_grad=True)
    loss(p, c, s).backward()
    eps = 1e-2
    checks = [("commands", c, (0, 2, 0)), ("commands", c, (1, 5, 1)), ("commands", c, (2, 0, 0)),
              ("state0", s, (0, 0)), ("state0", s, (1, 2)), ("state0", s, (2, 3)),
              ("payload mass", p, (0, PARAM_FIELDS.index("mass"))),
              ("friction scale", p, (1, PARAM_FIELDS.index("friction_scale"))),
              ("servo gain", p, (2, PARAM_FIELDS.index("servo_gain")))]
    for name, tensor, idx in checks:
        with torch.no_grad():
            base = [p.detach().clone(), c.detach().clone(), s.detach().clone()]
            which = {"commands": 1, "state0": 2}.get(name, 0)
            plus, minus = [t.clone() for t in base], [t.clone() for t in base]
            plus[which][idx] += eps
            minus[which][idx] -= eps
            fd = (loss(*plus) - loss(*minus)).item() / (2 * eps)
        ad = tensor.grad[idx].item()
        assert ad == pytest.approx(fd, rel=0.03, abs=2e-3), f"{name} {idx}: adjoint {ad} vs finite difference {fd}"


def test_payload_gradient_flows_through_mass_and_inertia(flat_scene):
    """Heavier robots accelerate more slowly: d(distance)/d(payload) < 0, and it matches finite differences."""
    worlds = WorldStack(flat_scene.grid)
    cmd = torch.tensor(np.tile([0.8, 0.0], (1, 10, 1)), dtype=torch.float32)
    x0 = torch.tensor(initial_state(1.0, 1.0, 0.0))[None]

    def distance(payload):
        r = rollout_torch(worlds, 0, robot_params(flat_scene.robot, payload_mass=payload, xp=torch)[None], cmd,
                          state0=x0)
        return r.states[0, -1, 0]

    payload = torch.tensor(10.0, requires_grad=True)
    distance(payload).backward()
    with torch.no_grad():
        fd = (distance(torch.tensor(10.5)) - distance(torch.tensor(9.5))).item()
    assert payload.grad.item() < 0
    assert payload.grad.item() == pytest.approx(fd, rel=0.05)


def test_smooth_clamps_keep_gradients_alive_at_the_limits(open_grid):
    """A command at the speed limit still gets a gradient (smooth clamp, not a hard clip)."""
    from pcntf_warp.scenes import RobotSpec

    robot = RobotSpec(actuation_delay=0.0)
    worlds = WorldStack(open_grid)
    cmd = torch.tensor(np.tile([robot.max_speed, 0.0], (1, 10, 1)), dtype=torch.float32, requires_grad=True)
    r = rollout_torch(worlds, 0, torch.tensor(robot_params(robot))[None], cmd)
    r.states[0, -1, 0].backward()
    assert cmd.grad[0, :, 0].abs().max() > 1e-3


def test_engine_backward_matches_autograd_function(flat_scene, rng):
    worlds = WorldStack(flat_scene.grid)
    params, cmd, x0 = workload(flat_scene, rng, b=4, steps=6)
    engine = RolloutEngine(worlds, 4, 6, SimConfig(), requires_grad=True)
    engine.set_inputs(world=0, params=params, commands=cmd, prev_command=np.zeros(2), state0=x0)
    engine.forward()
    g_states = np.zeros_like(engine.result.substates)
    g_states[:, -1, 0] = 1.0
    _, g_cmd, _, g_x0 = engine.backward(grad_states=g_states)

    c = torch.tensor(cmd, requires_grad=True)
    s = torch.tensor(x0, requires_grad=True)
    r = rollout_torch(worlds, 0, torch.tensor(params), c, state0=s)
    r.substates[:, -1, 0].sum().backward()
    np.testing.assert_allclose(g_cmd, c.grad.numpy(), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(g_x0, s.grad.numpy(), rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("capture", [False, True])
def test_engine_graph_capture_replays_the_same_rollout(flat_scene, rng, capture):
    worlds = WorldStack(flat_scene.grid)
    params, cmd, x0 = workload(flat_scene, rng, b=4, steps=6)
    engine = RolloutEngine(worlds, 4, 6, threads=1, capture=capture)
    engine.set_inputs(world=0, params=params, commands=cmd, prev_command=np.zeros(2), state0=x0)
    engine.forward()
    first = engine.result.substates.copy()
    engine.inputs["commands"][:] = cmd[:, :, ::-1]  # refill in place, as a planner does
    engine.forward()
    engine.inputs["commands"][:] = cmd
    engine.forward()
    np.testing.assert_array_equal(engine.result.substates, first)
