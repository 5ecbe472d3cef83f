"""The closed-loop environment: gymnasium's checker, step-for-step agreement with the raw simulator, terminations,
paired batches that never autoreset."""

from __future__ import annotations

import numpy as np
import pytest

from pcntf_warp.env import EnvConfig, NavEnv, NavVectorEnv, Regime, check_query
from pcntf_warp.errors import ArgumentError


def test_gymnasium_check_env_passes(flat_scene):
    from gymnasium.utils.env_checker import check_env

    env = NavEnv(flat_scene, Regime(payload_mass=10.0), EnvConfig(max_steps=20))
    check_env(env, skip_render_check=True)


def test_env_matches_the_raw_simulator_step_for_step(flat_scene):
    """Random commands through the vector env and through one multi-step simulator launch give the same
    substates bit for bit (the simulator is deterministic and the env adds nothing to the dynamics)."""
    from pcntf_warp.sim import SimConfig, WorldStack, initial_state, simulate

    rng = np.random.default_rng(0)
    regimes = [Regime(payload_mass=20.0, actuation_delay=0.2), Regime(friction_scale=0.3, rolling_scale=2.0)]
    params = np.stack([r.params(flat_scene.robot) for r in regimes])
    starts = np.array([[0.8, 0.8, 0.0], [1.0, 2.0, 0.5]])
    cmds = rng.uniform([-0.2, -1.0], [1.0, 1.0], size=(2, 25, 2)).astype(np.float32)
    env = NavVectorEnv([flat_scene], EnvConfig(terminate_on_collision=False, render=False, history=2))
    env.reset(starts, params)
    subs = [env.state[:, None]]
    for t in range(cmds.shape[1]):
        _, _, _, _, info = env.step(cmds[:, t])
        subs.append(info["substates"])
    ref = simulate(WorldStack(flat_scene.grid), 0, params, cmds, prev_command=np.zeros((2, 2, 2), np.float32),
                   state0=np.stack([initial_state(*s) for s in starts]), config=SimConfig())
    np.testing.assert_array_equal(np.concatenate(subs, 1), ref.substates)


def test_goal_termination_freezes_the_robot_and_stays_set(flat_scene):
    env = NavVectorEnv([flat_scene], EnvConfig(max_steps=40, render=False))
    p = Regime().params(flat_scene.robot)
    env.reset([[0.8, 0.8, 0.0], [0.8, 0.8, 0.0]], p, goals=[[1.3, 0.8], [5.5, 0.8]])
    reached_at = None
    for t in range(40):
        obs, reward, term, trunc, info = env.step(np.array([[0.6, 0.0], [0.0, 0.0]], np.float32))
        if term[0] and reached_at is None:
            reached_at, frozen = t, info["state"][0].copy()
        if reached_at is not None:
            assert term[0] and info["goal_reached"][0]
            np.testing.assert_array_equal(info["state"][0], frozen)
            assert reward[0] == (-0.1 if t == reached_at else 0.0)
    assert reached_at is not None and 5 <= reached_at <= 20
    assert trunc[1] and not term[1] and info["done_step"][1] == 40
    assert np.linalg.norm(obs["pose"][0, :2] - [1.3, 0.8]) < 0.3


def test_collision_terminates(flat_scene):
    env = NavVectorEnv([flat_scene], EnvConfig(max_steps=80, render=False))
    env.reset([[4.4, 1.2, 0.0]], Regime().params(flat_scene.robot), goals=[[5.8, 3.8]])
    for _ in range(80):
        _, _, term, _, info = env.step(np.array([[0.8, 0.0]], np.float32))
        if term[0]:
            break
    assert info["collision"][0] and not info["goal_reached"][0]


def test_observations_carry_the_sensors(flat_scene):
    env = NavEnv(flat_scene, Regime(), EnvConfig(max_steps=5))
    obs, info = env.reset(seed=3)
    assert obs["rgb"].dtype == np.uint8 and obs["rgb"].shape == (3, 24, 32)
    assert obs["depth"].shape == (24, 32) and (obs["depth"] >= 0).all()
    assert env.observation_space.contains(obs)
    obs2, _ = env.reset(seed=3)
    for k in obs:
        np.testing.assert_array_equal(obs[k], obs2[k])  # seeded


@pytest.mark.parametrize("start, goal, message", [
    ((5.0, 1.2, 0.0), (1.0, 1.0), "start"),  # inside the thin wall
    ((1.0, 1.0, 0.0), (3.0, 3.2), "goal"),  # inside the pillar
    ((1.0, 1.0, 0.0), (40.0, 1.0), "goal"),  # outside the scene
    ((1.0, 1.0), (2.0, 2.0), "start"),
])
def test_bad_queries_are_named(flat_scene, start, goal, message):
    with pytest.raises(ArgumentError, match=message):
        check_query(flat_scene, start, goal)


def test_bad_actions_and_options(flat_scene):
    env = NavEnv(flat_scene, Regime(), EnvConfig(max_steps=5, render=False))
    env.reset(seed=0)
    with pytest.raises(ArgumentError, match="outside the robot's limits"):
        env.step([5.0, 0.0])
    with pytest.raises(ArgumentError, match="unknown keys"):
        env.reset(options={"begin": (1, 1, 0)})
    with pytest.raises(ArgumentError, match="delay"):
        env.reset(options={"regime": Regime(actuation_delay=2.0)})
    with pytest.raises(ArgumentError, match="step before reset"):
        NavVectorEnv([flat_scene]).step(np.zeros((1, 2)))
