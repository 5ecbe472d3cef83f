"""World-model datasets: generation, on-disk format, windows and split leakage."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pcntf_warp._src.data import DatasetConfig, generate_dataset, load_manifest, load_split
from pcntf_warp._src.data.generate import SPLITS
from pcntf_warp._src.data.store import load_episodes
from pcntf_warp._src.errors import ArgumentError

TINY = DatasetConfig(steps=20, train_rooms=1, train_terrain=1, heldout_scenes=1, episodes_train=8, episodes_val=4,
                     episodes_extrap=6, episodes_heldout_scene=4)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("dataset")
    generate_dataset(root, TINY, progress=False)
    return root


def test_manifest_and_arrays(dataset):
    m = load_manifest(dataset)
    assert m["episodes"] == {"train": 8, "val": 4, "extrap_actuation": 6, "extrap_payload": 6, "extrap_ground": 6,
                              "heldout_scene": 4}
    assert m["config"]["scenes"] == ["rooms:0", "terrain:0", "heldout:0"]
    a = load_episodes(dataset, "train")
    assert a["rgb"].shape == (8, 20, 3, 24, 32) and a["rgb"].dtype == np.uint8
    assert a["depth"].shape == (8, 20, 24, 32) and a["proprio"].shape == (8, 20, 7)
    assert np.all(np.isfinite(a["proprio"])) and np.all(a["depth"] >= 0)
    # the recorded previous command is the action of the step before
    np.testing.assert_array_equal(a["proprio"][:, 1:, 5:], a["actions"][:, :-1])
    # progress is the path length between consecutive poses (straight segments: at least the chord)
    chord = np.linalg.norm(np.diff(a["pose"][:, :, :2], axis=1), axis=2)
    assert np.all(a["progress"][:, 1:] >= chord - 1e-4)
    # the robots move and the energy flows are dissipative
    assert np.abs(a["twist"][..., 0]).mean() > 0.05
    assert a["energy"][..., 1:].min() > -1e-4


def test_splits_do_not_leak(dataset):
    """Every extrapolation split has its factor outside the training range and the other factors inside it."""
    m = load_manifest(dataset)
    cfg = DatasetConfig(**{k: (tuple(tuple(x) if isinstance(x, list) else x for x in v) if isinstance(v, list) else v)
                           for k, v in m["config"].items() if k in DatasetConfig.__dataclass_fields__})
    scenes = m["config"]["scenes"]
    arrays = {s: load_episodes(dataset, s) for s in SPLITS}
    payload, delay, tau, friction, rolling = arrays["train"]["regime"].T
    inside = {"payload": payload.max(), "delay": delay.max(), "tau": tau.max()}
    assert inside["payload"] <= 32 and inside["delay"] <= 0.1 + 1e-6 and inside["tau"] <= 0.18 + 1e-6
    assert friction.min() >= 0.5 - 1e-6 and rolling.max() <= 1.8 + 1e-6
    train_grounds = {tuple(np.round(g, 4)) for g in cfg.ground_modifiers}
    for split in ("val", "heldout_scene"):
        r = arrays[split]["regime"]
        assert r[:, 0].max() <= 32 and r[:, 1].max() <= 0.1 + 1e-6 and r[:, 2].max() <= 0.18 + 1e-6
        assert {tuple(np.round(g, 4)) for g in r[:, 3:].astype(np.float64)} <= train_grounds
    act = arrays["extrap_actuation"]["regime"]
    assert np.all((act[:, 1] >= 0.2 - 1e-6) | (act[:, 2] >= 0.35 - 1e-6)) and act[:, 0].max() <= 32
    pay = arrays["extrap_payload"]["regime"]
    assert np.all(pay[:, 0] >= 48) and pay[:, 1].max() <= 0.1 + 1e-6 and pay[:, 2].max() <= 0.18 + 1e-6
    gr = arrays["extrap_ground"]["regime"]
    from pcntf_warp._src.scenes.materials import MATERIALS
    from pcntf_warp.scenes import RobotSpec

    max_mu = max(mat.friction for mat in MATERIALS.values())
    binds = gr[:, 3] * max_mu * 9.81 < RobotSpec().max_accel
    assert np.all(binds | (gr[:, 4] >= 2.0)) and gr[:, 0].max() <= 32 and gr[:, 1].max() <= 0.1 + 1e-6
    train_scenes = set(arrays["train"]["scene_id"]) | set(arrays["val"]["scene_id"])
    assert all(scenes[i].startswith("heldout") for i in arrays["heldout_scene"]["scene_id"])
    assert not train_scenes & set(arrays["heldout_scene"]["scene_id"])
    seeds = [set(a["episode_seed"]) for a in arrays.values()]
    assert sum(len(s) for s in seeds) == len(set().union(*seeds)), "an episode appears in two splits"
    for a in arrays.values():
        np.testing.assert_array_equal(a["episode_id"], np.arange(len(a["episode_id"])))
        # the regime vector is the one of the episode's config and surface ids
        np.testing.assert_allclose(a["regime"], [cfg.regime(c, g) for c, g in zip(a["config_id"], a["surface_id"])],
                                   rtol=1e-6)


def test_kinetic_energy_closes_the_recorded_energy_balance(dataset):
    """KE(t+1) - KE(t) = actuator work - slip - rolling - contact dissipation of step t (the simulator's
    bookkeeping, which the world model's physical energy loss is trained on)."""
    a = load_episodes(dataset, "train")
    d_ke = np.diff(a["kinetic"], axis=1)
    e = a["energy"][:, :-1]
    flow = e[..., 0] - e[..., 1:].sum(-1)
    assert np.abs(d_ke - flow).max() <= 1e-4 * max(1.0, np.abs(a["kinetic"]).max())
    assert np.abs(d_ke).max() > 0.1


def test_windows_stay_inside_episodes(dataset):
    ds = load_split(dataset, "val", history=6, horizon=8, stride=3)
    steps = 20
    assert len(ds) == 4 * len(range(0, steps - 14 + 1, 3))
    assert np.all(ds.index[:, 1] + 14 <= steps)
    b = ds.cut([0, len(ds) - 1])
    assert b["rgbd"].shape == (2, 14, 4, 24, 32) and b["history"] == 6
    assert float(b["rgbd"][:, :, :3].max()) <= 1.0
    e, s = ds.index[-1]
    np.testing.assert_allclose(b["pose"][1].numpy(), ds.arrays["pose"][e, s:s + 14])
    from pcntf_warp.wm import as_windows  # the world models' view of the same windows

    b = as_windows(ds).batch([0, len(ds) - 1])
    assert b.rgbd.shape == (2, 14, 4, 24, 32) and b.history == 6 and b.horizon == 8
    assert float(b.rgbd[:, :, :3].max()) <= 1.0
    e, s = ds.index[-1]
    np.testing.assert_allclose(b.pose[1].numpy(), ds.arrays["pose"][e, s:s + 14])
    with pytest.raises(ArgumentError, match="do not fit"):
        load_split(dataset, "val", history=10, horizon=11)


def test_generation_is_deterministic(tmp_path):
    tiny = DatasetConfig(steps=6, train_rooms=1, train_terrain=1, heldout_scenes=1, episodes_train=2,
                         episodes_val=1, episodes_extrap=1, episodes_heldout_scene=1)
    generate_dataset(tmp_path / "a", tiny, progress=False)
    generate_dataset(tmp_path / "b", tiny, progress=False)
    for split in ("train", "heldout_scene"):
        a, b = load_episodes(tmp_path / "a", split), load_episodes(tmp_path / "b", split)
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_not_a_dataset(tmp_path):
    with pytest.raises(ArgumentError, match="no manifest.json"):
        load_split(tmp_path, "train")
    (tmp_path / "manifest.json").write_text(json.dumps({"format_version": 99}))
    with pytest.raises(ArgumentError, match="regenerate"):
        load_split(tmp_path, "train")
    with pytest.raises(ArgumentError, match="unknown split"):
        load_episodes(tmp_path, "test")


def test_regeneration_needs_force_and_swaps_the_folder_whole(tmp_path):
    tiny = DatasetConfig(steps=6, train_rooms=1, train_terrain=1, heldout_scenes=1, episodes_train=2,
                         episodes_val=1, episodes_extrap=1, episodes_heldout_scene=1)
    root = tmp_path / "ds"
    generate_dataset(root, tiny, progress=False)
    (root / "stray.txt").write_text("from an older run")
    with pytest.raises(ArgumentError, match="--force"):
        generate_dataset(root, tiny, progress=False)
    assert load_manifest(root)["config"]["seed"] == 0 and (root / "stray.txt").exists()
    generate_dataset(root, DatasetConfig(**{**tiny.__dict__, "seed": 3}), progress=False, force=True)
    assert load_manifest(root)["config"]["seed"] == 3
    assert not (root / "stray.txt").exists()  # replaced whole, not mixed
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]  # no temporaries beside it
    with pytest.raises(ArgumentError, match="seed"):
        DatasetConfig(seed=-1)


def test_the_simulator_reference_replays_the_recorded_physics_and_needs_the_true_regime(dataset):
    """Whole episodes replayed from their start reproduce the recordings (the dataset is the simulator's); the
    simulator row, which must estimate the unrecorded wheel and servo state over the history, stays close, and
    given the training regime in place of the true one it is further off on extrapolated actuation."""
    from dataclasses import replace

    import torch

    from pcntf_warp._src.data.store import load_dataset_scenes
    from pcntf_warp._src.env.vector import Regime
    from pcntf_warp._src.sim.params import initial_state
    from pcntf_warp._src.sim.rollout import simulate
    from pcntf_warp._src.sim.worlds import WorldStack
    from pcntf_warp._src.wm.decoders import motion_targets
    from pcntf_warp._src.wm.evaluate import nrmse, observable
    from pcntf_warp._src.wm.reference import SimulatorReference
    from pcntf_warp._src.wm.windows import as_windows

    ep, scenes = load_episodes(dataset, "extrap_actuation"), load_dataset_scenes(dataset)
    params = np.stack([Regime.from_vector(r).params(scenes[s].robot) for r, s in zip(ep["regime"], ep["scene_id"])])
    replay = simulate(WorldStack([s.grid for s in scenes]), ep["scene_id"].astype(np.int32), params, ep["actions"],
                      prev_command=np.zeros((len(params), 3, 2), np.float32),
                      state0=np.stack([initial_state(*p) for p in ep["pose"][:, 0]]))
    np.testing.assert_allclose(replay.states[:, :-1, :3], ep["pose"], atol=1e-5)

    ref = SimulatorReference(dataset)
    windows = as_windows(load_split(dataset, "extrap_actuation", history=8, horizon=8, stride=4))
    batch = windows.batch(np.arange(len(windows)), frames=False)
    truth = observable(motion_targets(batch, 8))
    err = nrmse(observable(ref.predict(batch, 8)), truth).mean().item()
    trained = torch.tensor([Regime(r[0], 0.0, 0.1, r[3], r[4]).vector() for r in batch.regime.tolist()])
    err_trained = nrmse(observable(ref.predict(replace(batch, regime=trained), 8)), truth).mean().item()
    assert err < 0.1 and err_trained > 2 * err, (err, err_trained)
