"""Simulator defects fixed in the robustness issue: implicit lateral friction for every friction coefficient, the
heading the stored lateral velocity is measured in, the reference clamp's gradient at zero, non-finite inputs and
friction beyond the verified range."""

from __future__ import annotations

import numpy as np
import pytest

from pcntf_warp._src.errors import ArgumentError
from pcntf_warp._src.scenes.grid import MAX_FRICTION, SceneGrid
from pcntf_warp.scenes import RobotSpec
from pcntf_warp.sim import (
    PARAM_FIELDS,
    WorldStack,
    initial_state,
    reference_fields,
    robot_params,
    rollout_reference,
    simulate,
)


def uniform_grid(mu: float, n: int = 50, crr: float = 0.012) -> SceneGrid:
    """An open ``n x n`` field of 0.1 m cells, 100 m from any obstacle, of friction ``mu``."""
    shape = (n, n)
    return SceneGrid((-n * 0.05, -n * 0.05), 0.1, np.zeros(shape, np.int8), np.full(shape, 100.0, np.float32),
                     np.full(shape, mu, np.float32), np.full(shape, crr, np.float32), np.zeros(shape, np.int16))


@pytest.mark.parametrize("mu", [0.0, 0.05, 0.65, 1.5, 2.0, 3.0])
def test_a_sideways_slide_stops_and_dissipates_its_kinetic_energy(mu):
    """The issue's repro: sliding sideways at 0.2 m/s with zero commands. The slide decays monotonically (at
    ``mu g`` while sliding), never reverses, and all of its kinetic energy is slip dissipation."""
    robot = RobotSpec()
    state0 = np.zeros(10, np.float32)
    state0[4] = 0.2
    r = simulate(WorldStack(uniform_grid(mu)), 0, robot_params(robot), np.zeros((1, 20, 2), np.float32),
                 state0=state0)
    vy = r.substates[0, :, 4]
    assert np.all(vy >= 0.0) and np.all(np.diff(vy) <= 1e-7)  # sign-preserving, monotone
    assert np.all(r.energy[0, :, 1] >= -1e-7)  # slip dissipation never negative
    ke0 = 0.5 * robot.mass * 0.2**2
    if mu > 0:
        assert vy[-1] < 1e-3
        # while the slide is much faster than v_slip it decelerates at mu g
        first = (vy[0] - vy[1]) / 0.025
        if mu * 9.81 * 0.025 < 0.1:
            assert first == pytest.approx(mu * 9.81, rel=0.05)
        assert r.energy[0, :, 1].sum() == pytest.approx(ke0 * (1 - (vy[-1] / 0.2) ** 2), rel=1e-3)
    else:
        assert vy[-1] == pytest.approx(0.2, rel=1e-2)  # no friction: the slide goes on
    assert np.abs(r.energy_residual()).max() < 1e-6


def test_slides_into_walls_never_create_energy():
    """After wall hits (the issue saw -0.2 to -2.6 J of slip per substep at mu = 2) the flows stay physical."""
    n = 40
    occ = np.zeros((n, n), np.int8)
    occ[:, :3] = occ[:, -3:] = 1
    x = -n * 0.05 + (np.arange(n) + 0.5) * 0.1
    sdf = np.broadcast_to(np.minimum(x - x[2] - 0.05, x[-3] - 0.05 - x), (n, n)).astype(np.float32)
    grid = SceneGrid((-n * 0.05, -n * 0.05), 0.1, occ, sdf, np.full((n, n), 2.0, np.float32),
                     np.full((n, n), 0.012, np.float32), np.zeros((n, n), np.int16))
    robot = RobotSpec()
    rng = np.random.default_rng(3)
    state0 = np.stack([initial_state(0.0, y, psi, 0.8, 0.0, robot) for y, psi in
                       zip(rng.uniform(-1, 1, 16), rng.uniform(-0.6, 0.6, 16))])
    state0[:, 4] += rng.uniform(-0.5, 0.5, 16)  # and sliding sideways
    cmd = rng.uniform([0.6, -1.0], [1.0, 1.0], (16, 30, 2)).astype(np.float32)
    r = simulate(WorldStack(grid), 0, robot_params(robot), cmd, state0=state0)
    assert r.contact.sum() > 0
    assert r.energy[..., 1].min() >= -1e-6 and r.energy[..., 3].min() >= 0.0
    imu_accel = np.diff(r.substates[..., 3:5], axis=1) / 0.025
    assert np.abs(imu_accel).max() < 3.0 * 9.81 + 1.5 * 2 * 100  # no chattering spikes beyond physical bounds
    assert np.abs(r.energy_residual()).max() < 2e-5


def test_stored_lateral_velocity_is_the_tyres_slip_in_a_steady_turn():
    """At 1 m/s and 2 rad/s on tile the centripetal force needs ~1.3 cm/s of lateral slip; the stored state used
    to read 4-5 cm/s because it lagged the heading by a substep."""
    robot = RobotSpec()
    cmd = np.tile(np.array([1.0, 2.0], np.float32), (1, 30, 1))
    r = simulate(WorldStack(uniform_grid(0.65, n=200)), 0, robot_params(robot), cmd,
                 prev_command=np.array([1.0, 0.0], np.float32), state0=initial_state(v=1.0, robot=robot))
    s = r.substates[0, -40:]
    lateral = -np.sin(s[:, 2]) * s[:, 3] + np.cos(s[:, 2]) * s[:, 4]
    assert np.abs(lateral).max() < 0.02
    assert np.abs(lateral).min() > 0.003  # the slip is there: tyres need it for the centripetal force


def test_reference_clamp_has_unit_slope_at_zero():
    """``sign(x) |x|`` has derivative 0 at 0 under torch autograd; the reference must give 1 (like the kernel)."""
    import torch

    from pcntf_warp._src.sim.reference import _Ops, smooth_clamp

    x = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    smooth_clamp(_Ops(torch), x, torch.tensor(2.0, dtype=torch.float64), 20.0).sum().backward()
    np.testing.assert_array_equal(x.grad.numpy(), [1.0, 1.0, 1.0])


def test_reference_gradient_at_zero_yaw_command_matches_the_kernel():
    """d y / d omega_cmd with omega_cmd = 0 exactly: the issue measured 0 from the reference, 0.00284 from FD."""
    import torch

    from pcntf_warp.sim import rollout_torch

    grid = uniform_grid(0.65)
    robot = RobotSpec(actuation_delay=0.0)
    cmd = np.zeros((1, 6, 2), np.float32)
    cmd[..., 0] = 0.5
    fields = reference_fields(grid, torch, dtype=torch.float64)
    c64 = torch.tensor(cmd, dtype=torch.float64, requires_grad=True)
    states, _, _ = rollout_reference(torch, fields, torch.tensor(grid.origin, dtype=torch.float64), grid.resolution,
                                     torch.tensor(robot_params(robot)[None], dtype=torch.float64), c64,
                                     torch.zeros((1, 2), dtype=torch.float64),
                                     torch.zeros((1, 10), dtype=torch.float64))
    states[0, -1, 1].backward()
    c32 = torch.tensor(cmd, requires_grad=True)
    r = rollout_torch(WorldStack(grid), 0, torch.tensor(robot_params(robot)), c32, state0=torch.zeros(10))
    r.substates[0, -1, 1].backward()
    want = c64.grad[0, :, 1].numpy()
    assert np.abs(want).max() > 1e-4
    np.testing.assert_allclose(c32.grad[0, :, 1].numpy(), want, rtol=2e-2, atol=1e-6)


@pytest.mark.parametrize("name", ["commands", "state0", "prev_command"])
def test_non_finite_inputs_are_rejected_with_the_rollout_named(name):
    grid = uniform_grid(0.65)
    inputs = dict(commands=np.zeros((4, 3, 2), np.float32), state0=np.zeros((4, 10), np.float32),
                  prev_command=np.zeros((4, 2), np.float32))
    inputs[name][2].flat[0] = np.nan
    with pytest.raises(ArgumentError, match=rf"{name} must be finite; non-finite values in rollout\(s\) \[2\]"):
        simulate(WorldStack(grid), 0, robot_params(RobotSpec()), **inputs)


def test_torch_rollouts_reject_non_finite_inputs_too():
    import torch

    from pcntf_warp.sim import rollout_torch

    cmd = torch.zeros((2, 3, 2))
    cmd[1, 0, 0] = float("inf")
    with pytest.raises(ArgumentError, match=r"rollout\(s\) \[1\]"):
        rollout_torch(WorldStack(uniform_grid(0.65)), 0, torch.tensor(robot_params(RobotSpec())), cmd)


def test_friction_beyond_the_verified_range_is_rejected():
    with pytest.raises(ArgumentError, match=f"ground friction must lie in \\[0, {MAX_FRICTION}\\]"):
        WorldStack(uniform_grid(3.5))
    params = robot_params(RobotSpec(), friction_scale=2.0)
    with pytest.raises(ArgumentError, match="friction_scale times the ground's largest friction"):
        simulate(WorldStack(uniform_grid(2.0)), 0, params, np.zeros((1, 2, 2), np.float32))
    assert PARAM_FIELDS.index("friction_scale") >= 0


def test_scene_with_friction_beyond_the_range_is_rejected_at_load(tmp_path):
    from pcntf_warp._src.errors import SceneError
    from pcntf_warp._src.scenes.grid import Material
    from pcntf_warp._src.scenes.suites import add_outer_walls
    from pcntf_warp.scenes import Box, SceneDescription, load_scene, write_scene

    d = SceneDescription()
    add_outer_walls(d, 4.0, 4.0)
    d.add_terrain("ground", Box((0.0, 0.0), (4.0, 4.0)), Material("glue", 4.0, 0.01, (0.5, 0.5, 0.5)))
    d.robot_pose = (0.0, 0.0, 0.0)
    path = tmp_path / "glue.usda"
    write_scene(d, path)
    with pytest.raises(SceneError, match=r"physics:dynamicFriction.*friction must lie in \[0, 3.0\], got 4.0"):
        load_scene(path)
