"""The physics decoders of a frozen world model: labels, bounds and that fitting them lowers the error."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from pcntf_warp._src.wm.physics import (
    PhysicsDecoderConfig,
    PhysicsDecoders,
    SceneSpeeds,
    consequence_targets,
    evaluate_physics_decoders,
    train_physics_decoders,
    window_latents,
)
from pcntf_warp._src.wm.synthetic import synthetic_windows


def test_consequence_labels_on_a_hand_made_window():
    b = synthetic_windows(2, history=4, horizon=4, seed=0)
    L, K, dt = 4, 4, b.dt
    actions = torch.zeros_like(b.actions)
    actions[:, L - 1 : L - 1 + K, 0] = 1.0  # 1 m/s commanded: 0.4 m over the horizon
    progress = torch.zeros_like(b.progress)
    progress[:, L : L + K] = 0.05  # 0.2 m executed: half the commanded progress
    twist = torch.zeros_like(b.twist)
    twist[:, L : L + K, 0] = 0.5
    energy = torch.zeros_like(b.energy)
    energy[:, L - 1 : L - 1 + K, 0] = 2.0  # actuator work
    energy[:, L - 1 : L - 1 + K, 1] = 0.5  # slip
    contact = torch.zeros_like(b.contact)
    contact[1, L + 1] = 1.0
    b = replace(b, actions=actions, progress=progress, twist=twist, energy=energy, contact=contact)
    t = consequence_targets(b, K)
    np.testing.assert_allclose(t["dT"].numpy(), K * dt * 0.5, rtol=1e-5)  # the lost half of 0.4 s
    np.testing.assert_allclose(t["tracking"].numpy(), 0.5, rtol=1e-6)
    np.testing.assert_allclose(t["slip"].numpy(), 0.25, rtol=1e-6)
    assert t["contact"].tolist() == [0.0, 1.0]
    # no commanded motion: no delay
    b0 = replace(b, actions=torch.zeros_like(actions))
    assert (consequence_targets(b0, K)["dT"] == 0).all()


def test_speed_is_bounded_by_the_robot_speed():
    dec = PhysicsDecoders(ctx_dim=4, latent_dim=6, n_materials=3, max_speed=1.2)
    s = dec.speed(torch.randn(50, 4) * 100, torch.eye(3)[torch.randint(3, (50,))], torch.ones(50, 3),
                  torch.rand(50) * 5)
    assert (s > 0).all() and (s <= 1.2).all()


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from pcntf_warp._src.data import DatasetConfig, generate_dataset, load_manifest, load_split
    from pcntf_warp._src.wm.config import quick_config
    from pcntf_warp._src.wm.train import train_world_model

    root = tmp_path_factory.mktemp("phys") / "d"
    generate_dataset(root, DatasetConfig(steps=24, train_rooms=1, train_terrain=1, heldout_scenes=1,
                                         episodes_train=16, episodes_val=4, episodes_extrap=4,
                                         episodes_heldout_scene=4), progress=False)
    train = load_split(root, "train", history=8, horizon=8, stride=8)
    mcfg, tcfg = quick_config()
    model = train_world_model("elwm", train, train, None, mcfg, replace(tcfg, steps=2, eval_every=2)).model
    return root, load_manifest(root), model, train


def test_fitting_lowers_the_speed_error_and_reports_the_regime_breakdown(tiny):
    root, manifest, model, train = tiny
    speeds = SceneSpeeds(root, manifest)
    lat = window_latents(model, train)
    max_speed = float(speeds.scenes[0].robot.max_speed)
    torch.manual_seed(0)
    untrained = PhysicsDecoders(lat["ctx"].shape[1], lat["z0"].shape[1], speeds.n_materials, max_speed).eval()
    before = evaluate_physics_decoders(untrained, lat, speeds)
    dec = train_physics_decoders(lat, speeds, max_speed, PhysicsDecoderConfig(steps=150, batch_windows=16))
    after = evaluate_physics_decoders(dec, lat, speeds)
    assert after["s_eff_mae"] < 0.5 * before["s_eff_mae"]
    assert after["dT_mae"] < before["dT_mae"]
    assert set(after["by_payload"]) and all(set(v) == {"decoded", "true"} for v in after["by_payload"].values())
    assert all(0 < v["true"] <= max_speed and 0 < v["decoded"] <= max_speed for v in after["by_payload"].values())
