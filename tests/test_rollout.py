"""Dynamics of the differential-drive rollout kernel: analytic cases, energy balance, contacts, reference match."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pcntf_warp._src.errors import ArgumentError
from pcntf_warp.scenes import RobotSpec
from pcntf_warp.sim import (
    PARAM_FIELDS,
    SimConfig,
    WorldStack,
    initial_state,
    reference_fields,
    robot_params,
    rollout_reference,
    simulate,
)

G = 9.81
TILE_MU, TILE_CRR = 0.65, 0.012


def speed(states):
    return np.hypot(states[..., 3], states[..., 4])


def ideal_robot(**kw) -> RobotSpec:
    """A robot whose motors never saturate and that responds instantly to commands."""
    base = dict(max_accel=100.0, max_wheel_torque=200.0, motor_no_load_speed=100.0, actuation_delay=0.0)
    base.update(kw)
    return RobotSpec(**base)


def run(grid, robot, commands, state0=None, config=SimConfig(), **param_kw):
    commands = np.asarray(commands, np.float32)
    if commands.ndim == 2:
        commands = commands[None]
    return simulate(WorldStack(grid), 0, robot_params(robot, **param_kw), commands,
                    state0=initial_state() if state0 is None else state0, config=config)


def rim_speed(substates, robot):
    """Mean wheel-rim speed [m/s]: what the servo tracks."""
    return 0.5 * robot.wheel_radius * (substates[..., 6] + substates[..., 7])


def rise_time(values, target, t):
    """Time at which ``values`` first reach 63.2% of ``target``."""
    return float(np.interp(1 - math.exp(-1), values / target, t))


@pytest.mark.parametrize("substeps, rise_tolerance", [(4, 0.16), (16, 0.09)])
def test_step_command_reaches_speed_with_motor_time_constant(open_grid, substeps, rise_tolerance):
    robot = ideal_robot()
    tau = robot.motor_time_constant
    config = SimConfig(substeps=substeps)
    r = run(open_grid, robot, np.tile([0.5, 0.0], (20, 1)), rolling_scale=0.0, config=config)
    v = speed(r.substates[0])
    n = np.arange(len(v))
    # the body follows the exact implicit-Euler solution of a first-order lag with the motor time constant
    # (plus a few ms of tyre compliance), which converges to the exponential as the substep shrinks
    implicit = 0.5 * (1 - (1 + config.h / tau) ** (-n))
    assert np.max(np.abs(v - implicit)) < 0.02 * 0.5
    assert rise_time(v, 0.5, n * config.h) == pytest.approx(tau, rel=rise_tolerance)
    assert v[-1] == pytest.approx(0.5, rel=1e-3)


def test_payload_slows_the_servo_response_as_its_inertia_predicts(open_grid):
    robot = ideal_robot()
    config = SimConfig(substeps=16)

    def rise(payload):
        r = run(open_grid, robot, np.tile([0.5, 0.0], (20, 1)), rolling_scale=0.0, payload_mass=payload,
                config=config)
        return rise_time(speed(r.substates[0]), 0.5, np.arange(r.substates.shape[1]) * config.h)

    # massless wheels: each servo drives half the loaded body, so the time constant scales with the total mass;
    # the few ms of tyre compliance do not (friction and mass grow together)
    tau = robot.motor_time_constant
    lag = rise(0.0) - tau
    assert 0 < lag < 0.15 * tau
    assert rise(30.0) == pytest.approx((robot.mass + 30.0) / robot.mass * tau + lag, rel=0.03)


def test_rolling_resistance_decelerates_a_coasting_robot(open_grid):
    # motors too weak to matter: only rolling resistance acts, decelerating the body at C_rr g
    robot = ideal_robot(max_wheel_torque=1e-6)
    crr = TILE_CRR * 10.0
    v0 = 1.0
    r = run(open_grid, robot, np.tile([v0, 0.0], (10, 1)), state0=initial_state(v=v0, robot=robot),
            rolling_scale=10.0)
    decel = crr * G
    v = speed(r.states[0])
    t = np.arange(len(v)) * SimConfig().dt
    expected = v0 - decel * t
    fast = expected > 0.25  # well above the 0.05 m/s regularisation of the rolling-resistance sign
    assert fast.sum() >= 6
    np.testing.assert_allclose(v[fast], expected[fast], atol=0.005)
    assert v[-1] < 0.05


def test_steady_driving_on_gravel_pays_rolling_resistance_power(open_grid):
    robot = ideal_robot()
    crr = TILE_CRR * 12.5  # gravel-like 0.15
    r = run(open_grid, robot, np.tile([0.6, 0.0], (60, 1)), rolling_scale=12.5)
    e = r.step_energy[0]
    v = speed(r.states[0])
    # over the last second the motor work equals the rolling loss C_rr m g v dt (plus a little slip)
    work = e[-10:, 0].sum()
    expected = crr * robot.mass * G * v[-10:].mean() * 1.0
    assert work == pytest.approx(expected, rel=0.03)
    assert e[-10:, 2].sum() == pytest.approx(expected, rel=0.03)
    # the proportional servo droops under the load torque: v = v_cmd - C_rr N r^2 / K
    droop = crr * 0.5 * robot.mass * G * robot.wheel_radius**2 / robot.servo_gain
    assert v[-1] == pytest.approx(0.6 - droop, abs=0.005)


def test_torque_speed_envelope_limits_speed_on_gravel_with_payload(open_grid):
    robot = RobotSpec(actuation_delay=0.0)
    payload = 10.0
    r = run(open_grid, robot, np.tile([1.0, 0.0], (80, 1)), rolling_scale=12.5, payload_mass=payload)
    # steady state where the motor envelope meets the rolling torque: v = v_nl (1 - C_rr N r / tau_stall)
    load = 0.15 * 0.5 * (robot.mass + payload) * G * robot.wheel_radius
    v_env = robot.motor_no_load_speed * (1 - load / robot.max_wheel_torque)
    v = speed(r.states[0])
    assert v_env < 0.8
    assert v[-1] == pytest.approx(v_env, abs=0.03)


def test_low_friction_makes_a_hard_turn_slip(open_grid):
    robot = RobotSpec(actuation_delay=0.0)
    cmd = np.tile([1.0, 2.0], (30, 1))
    dry = run(open_grid, robot, cmd).states[0]
    ice = run(open_grid, robot, cmd, friction_scale=0.12 / TILE_MU).states[0]

    def slip_angle(states):
        c, s = np.cos(states[..., 2]), np.sin(states[..., 2])
        return np.abs(np.arctan2(-s * states[..., 3] + c * states[..., 4], c * states[..., 3] + s * states[..., 4]))

    # the centripetal force m v omega = 40 N exceeds mu m g = 23.5 N on ice: the robot slides sideways and the
    # wheels spin without carrying it; on dry tile (mu m g = 127 N) it tracks the command
    assert slip_angle(dry[5:]).max() < np.radians(5)
    assert slip_angle(ice[5:]).max() > np.radians(25)
    assert speed(dry[-1]) > 0.9
    assert speed(ice[-1]) < 0.75


def test_heavier_payload_lengthens_stopping_distance(open_grid):
    robot = RobotSpec(actuation_delay=0.0)
    cmd = np.concatenate([np.zeros((40, 2))], 0)

    def stopping_distance(payload):
        r = run(open_grid, robot, cmd, state0=initial_state(v=0.9, robot=robot), payload_mass=payload)
        return float(r.states[0, -1, 0])

    d0, d20, d40 = stopping_distance(0.0), stopping_distance(20.0), stopping_distance(40.0)
    assert d0 < d20 < d40
    assert d40 > 1.3 * d0


def test_actuation_delay_holds_the_previous_command(open_grid):
    robot = ideal_robot(actuation_delay=0.2)
    r = run(open_grid, robot, np.tile([0.5, 0.0], (10, 1)))
    v = speed(r.states[0])
    assert np.all(v[:3] < 1e-6)  # nothing happens before 0.2 s
    assert v[4] > 0.1


def test_energy_balances_to_round_off_with_contacts(flat_scene, rng):
    b, steps = 64, 40
    params = np.stack([robot_params(flat_scene.robot, payload_mass=rng.uniform(0, 30),
                                    friction_scale=rng.uniform(0.2, 1.2)) for _ in range(b)])
    cmd = rng.uniform([-0.5, -2.5], [1.5, 2.5], (b, steps, 2)).astype(np.float32)
    x0 = np.stack([initial_state(rng.uniform(0.6, 2.5), rng.uniform(0.5, 1.7), rng.uniform(-3, 3))
                   for _ in range(b)])
    r = simulate(WorldStack(flat_scene.grid), 0, params, cmd, state0=x0)
    assert r.contact.sum() > 0, "the test should exercise contacts"
    scale = r.kinetic_energy().max(axis=1)
    residual = np.abs(r.energy_residual()).max(axis=1) / scale
    assert residual.max() < 2e-6
    # dissipation terms are dissipative
    e = r.step_energy
    assert e[..., 2].min() >= -1e-6 and e[..., 3].min() >= 0.0


def test_thin_wall_is_not_tunnelled_and_nothing_penetrates(flat_scene):
    robot = flat_scene.robot
    grid = flat_scene.grid
    # drive at full speed straight at the 2 cm wall at x = 5
    starts = np.stack([initial_state(3.5, y, 0.0, v=1.0, robot=robot) for y in (0.6, 1.0, 1.4, 1.8)])
    r = simulate(WorldStack(grid), 0, robot_params(robot.with_(max_speed=1.5)), np.tile([1.5, 0.0], (4, 30, 1)),
                 state0=starts)
    x = r.substates[..., 0]
    assert x.max() < 5.0 - robot.footprint_radius + 1e-3
    assert r.contact.sum(axis=1).min() > 0
    clearance = grid.sample("sdf", r.substates[..., :2].reshape(-1, 2))
    assert clearance.min() > robot.footprint_radius - 2e-3


def test_kernel_matches_float64_reference(flat_scene, rng):
    g = flat_scene.grid
    b, steps = 32, 25
    params = np.stack([robot_params(flat_scene.robot, payload_mass=rng.uniform(0, 30),
                                    actuation_delay=rng.uniform(0, 0.15)) for _ in range(b)])
    cmd = rng.uniform([-0.3, -2.0], [1.2, 2.0], (b, steps, 2)).astype(np.float32)
    x0 = np.stack([initial_state(rng.uniform(0.6, 2.0), rng.uniform(0.6, 1.5), rng.uniform(-3, 3)) for _ in range(b)])
    prev = rng.uniform(-0.3, 0.3, (b, 2, 2)).astype(np.float32)  # two steps of history: delays up to 0.2 s
    r = simulate(WorldStack(g), 0, params, cmd, prev, x0)
    fields = reference_fields(g).astype(np.float64)
    ref, energy, contact = rollout_reference(np, fields, np.array(g.origin), g.resolution, params.astype(np.float64),
                                             cmd.astype(np.float64), prev.astype(np.float64), x0.astype(np.float64))
    clean = contact.sum(axis=1) == 0  # contacts are a discontinuity where float32 and float64 may part ways
    assert clean.sum() > b // 2
    np.testing.assert_allclose(r.substates[clean][..., :6], ref[clean][..., :6], atol=2e-3)
    np.testing.assert_allclose(r.energy[clean], energy[clean], atol=2e-3)
    np.testing.assert_array_equal(r.contact, contact)


def test_rollouts_are_deterministic(flat_scene, rng):
    cmd = rng.uniform(-1, 1, (8, 10, 2)).astype(np.float32)
    a = simulate(WorldStack(flat_scene.grid), 0, robot_params(flat_scene.robot), cmd,
                 state0=initial_state(1.0, 1.0))
    b = simulate(WorldStack(flat_scene.grid), 0, robot_params(flat_scene.robot), cmd,
                 state0=initial_state(1.0, 1.0), threads=1)
    np.testing.assert_array_equal(a.substates, b.substates)


def test_several_worlds_in_one_batch(flat_scene, open_grid):
    worlds = WorldStack([flat_scene.grid, open_grid])
    cmd = np.tile([0.8, 0.0], (2, 20, 1)).astype(np.float32)
    x0 = initial_state(3.8, 1.2, 0.0)
    r = simulate(worlds, [0, 1], robot_params(flat_scene.robot), cmd, state0=x0)
    assert r.contact[0].sum() > 0 and r.contact[1].sum() == 0  # the wall exists only in world 0
    assert r.states[1, -1, 0] > r.states[0, -1, 0]


@pytest.mark.parametrize("bad, message", [
    (dict(commands=np.zeros((2, 5))), "commands must have shape"),
    (dict(world=[0, 3]), "world indices"),
    (dict(params_change={"mass": -1.0}), "bad columns: \\['mass'\\]"),
    (dict(params_change={"wheel_radius": float("nan")}), "finite"),
    (dict(state0=np.zeros(4)), "state0 must broadcast"),
])
def test_bad_inputs_are_rejected_with_the_argument_named(flat_scene, bad, message):
    params = robot_params(flat_scene.robot)
    for name, value in bad.get("params_change", {}).items():
        params[PARAM_FIELDS.index(name)] = value
    kwargs = dict(world=bad.get("world", 0), params=params, commands=bad.get("commands", np.zeros((2, 5, 2))),
                  state0=bad.get("state0", initial_state(1, 1)))
    with pytest.raises(ArgumentError, match=message):
        simulate(WorldStack(flat_scene.grid), **kwargs)


def test_too_long_substep_is_rejected(flat_scene):
    with pytest.raises(ArgumentError, match="substep too long"):
        simulate(WorldStack(flat_scene.grid), 0, robot_params(flat_scene.robot.with_(max_speed=4.0)),
                 np.zeros((1, 3, 2)), config=SimConfig(substeps=1))


@pytest.mark.parametrize("device", __import__("conftest").available_devices())
def test_same_rollout_on_every_device(flat_scene, device, rng):
    cmd = rng.uniform([-0.2, -1.5], [1.0, 1.5], (16, 12, 2)).astype(np.float32)
    x0 = initial_state(1.5, 1.2, 0.3)
    ref = simulate(WorldStack(flat_scene.grid), 0, robot_params(flat_scene.robot), cmd, state0=x0)
    got = simulate(WorldStack(flat_scene.grid, device=device), 0, robot_params(flat_scene.robot), cmd, state0=x0)
    np.testing.assert_allclose(got.substates, ref.substates, atol=1e-4)


def test_unknown_device_is_rejected(flat_scene):
    with pytest.raises(ArgumentError, match="not available"):
        WorldStack(flat_scene.grid, device="cuda:7")


def test_stepping_one_control_step_at_a_time_matches_one_launch(flat_scene, rng):
    """Closed-loop drivers step a one-step engine with the command history; with a delay longer than the control
    period (0.15 s > 0.1 s) that history must reproduce the open-loop rollout exactly."""
    from pcntf_warp.sim import RolloutEngine

    robot = flat_scene.robot.with_(actuation_delay=0.15)
    b, steps = 4, 12
    cmd = rng.uniform([0.0, -1.0], [1.0, 1.0], (b, steps, 2)).astype(np.float32)
    x0 = initial_state(1.5, 1.2, 0.2)
    worlds = WorldStack(flat_scene.grid)
    whole = simulate(worlds, 0, robot_params(robot), cmd, state0=x0)
    engine = RolloutEngine(worlds, b, 1, history=2)
    state, past = np.tile(x0, (b, 1)), np.zeros((b, 2, 2), np.float32)
    for t in range(steps):
        engine.set_inputs(world=0, params=robot_params(robot), commands=cmd[:, t:t + 1], prev_command=past,
                          state0=state)
        engine.forward()
        state = engine.result.substates[:, -1].copy()
        past = np.concatenate([past[:, 1:], cmd[:, t:t + 1]], axis=1)
    np.testing.assert_array_equal(state, whole.substates[:, -1])
    # and one step of history is not enough for this delay
    short = RolloutEngine(worlds, b, 1, history=1)
    short.set_inputs(world=0, params=robot_params(robot), commands=cmd[:, 1:2], prev_command=cmd[:, 0],
                     state0=whole.states[:, 1])
    short.forward()
    assert not np.array_equal(short.result.substates[:, -1], whole.states[:, 2])


def test_reference_mirrors_the_kernel_constants():
    from kernels import rollout as k
    from kernels.layout import PARAM_DIM, STATE_DIM
    from pcntf_warp._src.sim import reference

    assert reference.NEWTON_ITERATIONS == k.NEWTON_ITERATIONS
    assert reference.LATERAL_ITERATIONS == k.LATERAL_ITERATIONS
    assert reference.MIN_FRICTION_FORCE == pytest.approx(k.MIN_FRICTION_FORCE)
    assert (STATE_DIM, PARAM_DIM) == (k.STATE_DIM, k.PARAM_DIM)


@pytest.mark.parametrize("failing_shard", [0, 1])
def test_run_sharded_waits_for_every_shard_before_raising(failing_shard):
    """A failing shard never leaves another one running: the caller frees the shards' arrays as soon as the
    exception unwinds it, and a kernel still writing into them would corrupt the heap."""
    import threading
    import time

    from pcntf_warp._src.runtime import run_sharded

    finished = []

    def fn(start, count):
        if (start > 0) == bool(failing_shard):
            raise ValueError(f"shard at {start} fails")
        time.sleep(0.2)  # the surviving shard is still running when the failure is raised
        finished.append((start, threading.get_ident()))

    with pytest.raises(ValueError, match="fails"):
        run_sharded(fn, 4, "cpu", threads=2)
    assert len(finished) == 1


def test_torch_threads_restores_the_callers_count_also_on_an_error():
    """torch's thread count is process-wide: a library call that sets its own gives the caller's back."""
    import torch

    from pcntf_warp._src.runtime import torch_threads

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        with torch_threads(1):
            assert torch.get_num_threads() == 1
        assert torch.get_num_threads() == 2
        with pytest.raises(ValueError, match="inside"), torch_threads(1):
            raise ValueError("inside")
        assert torch.get_num_threads() == 2
        for bad in (0, -1, 1.5, True, "2", None):
            with pytest.raises(ArgumentError, match="torch threads must be an integer >= 1"), torch_threads(bad):
                pass
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


@pytest.mark.parametrize("history, delay", [(1, 0.0), (1, 0.2), (3, 0.2)])
def test_adjoint_writes_nothing_beyond_the_command_history(flat_scene, history, delay):
    """The kernel once loaded ``prev_commands[b, H + ci]`` even for ``ci >= 0`` (a command from this rollout's own
    sequence), so the adjoint launch added zero into slots past the history's end: past the last row that was the
    heap (``-0.0 + 0.0`` flips the sign bit, and a concurrent writer's update is lost), the corruption that crashed
    test runs now and then. Here the history is a strided view of a wider buffer whose extra columns hold ``-0.0``;
    after the backward they must be bitwise untouched."""
    from kernels.layout import PARAM_DIM, STATE_DIM
    from pcntf_warp._src.runtime import init_warp
    from pcntf_warp._src.sim.rollout import launch_rollouts

    wp = init_warp()
    b, steps, guard = 3, 6, 16
    config = SimConfig()
    n = steps * config.substeps
    worlds = WorldStack(flat_scene.grid)
    robot = ideal_robot(actuation_delay=delay)
    params = np.tile(robot_params(robot), (b, 1)).astype(np.float32)
    state0 = np.tile(initial_state(x=1.0, y=1.0), (b, 1)).astype(np.float32)
    commands = np.tile(np.float32([0.4, 0.3]), (b, steps, 1))

    def arr(values, dtype=float):
        return wp.array(np.ascontiguousarray(values), dtype=dtype, device="cpu")

    wide = np.full((b, history + guard, 2), -0.0, np.float32)
    adj_wide = arr(wide, wp.vec2)
    inputs = [arr(np.zeros(b, np.int32), int), arr(params), arr(commands, wp.vec2), arr(wide, wp.vec2)[:, :history],
              arr(state0)]
    out = (wp.zeros((b, n + 1, STATE_DIM), dtype=float), wp.zeros((b, n, 4), dtype=float),
           wp.zeros((b, n), dtype=float))
    launch_rollouts(worlds, config, *inputs, out=out, threads=1)
    adj = dict(params=wp.zeros((b, PARAM_DIM), dtype=float), commands=wp.zeros((b, steps), dtype=wp.vec2),
               prev_commands=adj_wide[:, :history], state0=wp.zeros((b, STATE_DIM), dtype=float),
               states=arr(np.ones((b, n + 1, STATE_DIM), np.float32)), energy=wp.zeros((b, n, 4), dtype=float),
               contact=wp.zeros((b, n), dtype=float))
    launch_rollouts(worlds, config, *inputs, out=out, adj=adj, threads=1)

    beyond = adj_wide.numpy()[:, history:]
    assert np.all(beyond == 0.0) and np.all(np.signbit(beyond)), "the adjoint wrote past the command history"
    assert np.any(adj["commands"].numpy() != 0.0)  # the backward did run
