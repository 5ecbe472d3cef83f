"""Quick training runs on synthetic windows: validation loss goes down, outputs are written, evaluation is keyed
as the CLI promises."""

import json
from dataclasses import replace

import pytest
import torch

from pcntf_warp._src.wm.benchmark import (
    BENCH_MODELS,
    aggregate,
    benchmark_targets,
    discrimination,
    evaluate_benchmark,
    format_tables,
)
from pcntf_warp._src.wm.checkpoint import load_checkpoint, read_checkpoint
from pcntf_warp._src.wm.config import quick_config
from pcntf_warp._src.wm.reference import ReferenceConfig, train_reference
from pcntf_warp._src.wm.synthetic import synthetic_split, synthetic_windows
from pcntf_warp._src.wm.train import train_from_root, train_world_model


@pytest.fixture(scope="module")
def splits():
    return {
        "train": synthetic_windows(96, seed=0, split="train"),
        "val": synthetic_windows(32, seed=0, split="val"),
        "extrap_payload": synthetic_windows(32, seed=0, split="extrap_payload"),
        "heldout_scene": synthetic_windows(32, seed=0, split="heldout_scene"),
    }


@pytest.fixture(scope="module")
def trained(splits, tmp_path_factory):
    mcfg, tcfg = quick_config()
    tcfg = replace(tcfg, steps=40, eval_every=10, val_windows=32, lr=3e-3, warmup_steps=3)
    out = {}
    for kind in ("elwm", "generic"):
        d = tmp_path_factory.mktemp(kind)
        out[kind] = (train_world_model(kind, splits["train"], splits["val"], d, mcfg, tcfg), d)
    return out


@pytest.mark.parametrize("kind", ["elwm", "generic"])
def test_quick_training_lowers_validation_loss_and_writes_outputs(kind, trained):
    result, d = trained[kind]
    first, best = result.history[0]["val"], result.best_val
    assert best["loss"] < 0.9 * first["loss"]  # measured: about 0.82x after 40 steps for both models
    assert best["motion_nrmse"] < 0.95 * first["motion_nrmse"]  # what the checkpoint is selected on
    for name in ("checkpoint.pt", "last.pt", "history.json", "loss_curves.png", "config.json"):
        assert (d / name).is_file()
    cfg = json.loads((d / "config.json").read_text())
    assert cfg["model"] == kind and cfg["selected_step"] == result.best_step
    assert read_checkpoint(d)["step"] == result.best_step
    if kind == "elwm":
        assert best["energy_residual_max"] <= 1e-6 and best["dissipation_nonneg_fraction"] == 1.0


def test_training_is_deterministic(splits, trained, tmp_path):
    mcfg, tcfg = quick_config()
    tcfg = replace(tcfg, steps=10, eval_every=10, val_windows=32, lr=3e-3, warmup_steps=3)
    a = train_world_model("generic", splits["train"], splits["val"], None, mcfg, tcfg)
    b = train_world_model("generic", splits["train"], splits["val"], None, mcfg, tcfg)
    assert a.history[-1]["val"]["loss"] == b.history[-1]["val"]["loss"]


def test_evaluation_is_keyed_by_split_model_and_metric(splits, trained):
    """The benchmark's shape: {split: {model: {metric, metric_sd}}} with every model row, 0.8 s and 3.2 s."""
    elwm = load_checkpoint(trained["elwm"][1])
    generic = load_checkpoint(trained["generic"][1])
    long = {s: synthetic_windows(24, horizon=32, seed=1, split=s) for s in ("val", "extrap_payload", "heldout_scene")}
    refs = {k: [train_reference(synthetic_windows(64, horizon=32, seed=2), ReferenceConfig(kind=k, steps=20))[0]]
            for k in ("mlp", "oracle")}
    res = evaluate_benchmark({"elwm": [elwm], "generic": [generic], **refs}, long,
                             probe_train=synthetic_windows(64, seed=3))
    assert set(res) == set(long)
    required = ("nrmse_0p8s", "nrmse_3p2s", "pose_error", "twist_error", "params")
    wm_only = ("action_intervention", "slow_m_intervention", "latent_mse", "energy_residual",
               "dissipation_nonneg_fraction", "slow_m_drift", "kinetic_nrmse", "latent_nmse_3p2s",
               "shape_growth_3p2s", "kinetic_nrmse_fit")
    for split, models in res.items():
        assert set(models) == set(BENCH_MODELS) - {"simulator"}  # added by evaluate_from_dirs (a dataset's scenes)
        for name, m in models.items():
            assert all(k in m and f"{k}_sd" in m for k in required), name
            assert m["nrmse_3p2s"] > 0 and m["seeds"] == 1
            if name not in ("mlp", "oracle"):
                assert all(k in m for k in wm_only)
                assert m["latent_nmse_3p2s"] > 0 and m["shape_growth_3p2s"] > 0
        e, g = models["elwm"], models["generic"]
        assert e["energy_residual"] <= 1e-6 and e["dissipation_nonneg_fraction"] == 1.0
        assert models["random_init"]["dissipation_nonneg_fraction"] == 1.0
        assert g["energy_residual"] is None and g["kinetic_nrmse"] is None
        assert abs(e["params"] - g["params"]) <= 0.001 * e["params"]
    for name in ("elwm", "generic"):
        assert -10 < res["val"][name]["probe_r2_delay"] <= 1.0
    json.dumps(res)  # JSON-serialisable as is
    text = format_tables(res)
    assert "NRMSE@3.2s" in text and "oracle" in text and "probes" in text
    assert set(benchmark_targets(res)) >= {"val", "heldout_scene", "structure"}
    assert discrimination(res)["extrap"]["generic_over_val"] is None  # no extrap split here: not claimed


def test_aggregate_means_and_sample_deviations():
    agg = aggregate([{"a": 1.0, "b": None, "c": "x"}, {"a": 3.0, "b": 2.0, "c": "y"}])
    assert agg["a"] == 2.0 and agg["a_sd"] == pytest.approx(2**0.5) and agg["seeds"] == 2
    assert agg["b"] is None and agg["c"] == "x"
    assert aggregate([{"a": 5.0}])["a_sd"] == 0.0


def test_train_from_root_uses_the_loader(tmp_path):
    loader = lambda root, split: synthetic_split(root, split, n=32)  # noqa: E731
    r = train_from_root("generic", "unused", tmp_path, quick=True, loader=loader, steps=4, eval_every=2,
                        val_windows=16)
    assert (tmp_path / "checkpoint.pt").is_file() and len(r.history) == 3
    assert torch.isfinite(torch.tensor(r.best_val["loss"]))


def test_a_payload_affine_elwm_trains_keeps_its_energy_balance_and_loads_as_saved(tmp_path):
    loader = lambda root, split: synthetic_split(root, split, n=32)  # noqa: E731
    r = train_from_root("elwm", "unused", tmp_path, quick=True, loader=loader, steps=4, eval_every=2, val_windows=16,
                        model_overrides={"payload_affine": True})
    assert r.best_val["energy_residual_max"] <= 1e-6 and r.best_val["dissipation_nonneg_fraction"] == 1.0
    m = load_checkpoint(tmp_path)
    assert m.cfg.payload_affine and m.ph.blocks == 2
    assert json.loads((tmp_path / "config.json").read_text())["config"]["payload_affine"] is True
    # the planner refuses it (its physics decoders would not see the payload), naming the option and the folder
    from pcntf_warp._src.errors import CheckpointError
    from pcntf_warp._src.planning.evaluate import load_world_models

    with pytest.raises(CheckpointError, match=r"--elwm: .*payload_affine"):
        load_world_models({"elwm"}, tmp_path, None, tmp_path)


def _tiny_cfg(**kw):
    mcfg, tcfg = quick_config()
    base = dict(steps=20, eval_every=5, val_windows=8, batch_size=8, warmup_steps=3, sig_slices=16)
    return mcfg, replace(tcfg, **{**base, **kw})


def _losses(history):
    return [(h["step"], h["train"].get("loss"), h["val"]["loss"]) for h in history]


@pytest.mark.parametrize("kind", ["generic"])
def test_stop_resume_equals_an_uninterrupted_run(kind, tmp_path, monkeypatch):
    """10 steps + resume + 10 steps == 20 steps: loss history, final and selected weights, bit for bit on CPU."""
    from pcntf_warp._src.wm import train as train_mod
    from pcntf_warp._src.wm.train import read_resume_state, resume_training

    monkeypatch.setattr(train_mod, "plot_loss_curves", lambda *a, **k: None)  # PNGs are not under test (slow)
    small = dict(seed=3, image_hw=(8, 8))
    train, val = synthetic_windows(10, split="train", **small), synthetic_windows(4, split="val", **small)
    # 10 windows, batches of 4: epochs of 2 batches, so the resume is mid-epoch and the run crosses epochs
    mcfg, tcfg = _tiny_cfg(batch_size=4, val_windows=4, eval_every=5, threads=1)
    full = train_world_model(kind, train, val, tmp_path / "full", mcfg, tcfg)
    part = train_world_model(kind, train, val, tmp_path / "run", mcfg, tcfg, stop_after=10)
    assert part.steps_run == 10 and part.steps_planned == 20 and not part.truncated_by_time_limit
    state = read_resume_state(tmp_path / "run")
    assert state["step"] == 10 and {"optimizer", "rng", "sampler", "history"} <= set(state["resume"])
    assert set(state["resume"]["rng"]) >= {"torch", "numpy", "python", "sigreg", "loader"}
    torch.manual_seed(999)  # whatever the process did in between does not matter
    resumed = resume_training(tmp_path / "run", train, val)
    assert resumed.steps_run == 20
    assert _losses(resumed.history) == _losses(full.history)
    last_full, last_res = read_checkpoint(tmp_path / "full" / "last.pt"), read_checkpoint(tmp_path / "run" / "last.pt")
    for k, t in last_full["state_dict"].items():
        assert torch.equal(t, last_res["state_dict"][k]), k
    best_full, best_res = read_checkpoint(tmp_path / "full"), read_checkpoint(tmp_path / "run")
    assert best_full["step"] == best_res["step"]
    assert all(torch.equal(t, best_res["state_dict"][k]) for k, t in best_full["state_dict"].items())
    with pytest.raises(Exception, match="already ran"):
        resume_training(tmp_path / "run", train, val)


def test_training_leaves_torch_threads_as_they_were():
    train, val = synthetic_windows(16, seed=0, split="train"), synthetic_windows(8, seed=0, split="val")
    mcfg, tcfg = _tiny_cfg(threads=1)
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        train_world_model("generic", train, val, None, mcfg, replace(tcfg, steps=1, eval_every=1))
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_forward_is_the_objective():
    from pcntf_warp._src.wm.losses import wm_objective
    from pcntf_warp._src.wm.models import build_model
    from pcntf_warp._src.wm.train import adapt_config

    b = synthetic_windows(4, seed=1, image_hw=(8, 8))
    mcfg, tcfg = _tiny_cfg()
    torch.manual_seed(0)
    model = build_model("generic", adapt_config(mcfg, b))
    model.fit_normalizers(b)
    a = model(b, tcfg, torch.Generator().manual_seed(5))
    c = wm_objective(model, b, tcfg, torch.Generator().manual_seed(5))
    assert torch.equal(a.loss, c.loss) and a.logs == c.logs


def test_windows_protocol_and_sampler():
    from pcntf_warp._src.wm.windows import BatchWindows, GlobalBatchSampler, collate_windows

    b = synthetic_windows(10, seed=2)
    ds = BatchWindows(b)
    got = collate_windows([ds[i] for i in (3, 1, 7)])
    ref = b.index(torch.tensor([3, 1, 7]))
    for f in ("rgbd", "proprio", "actions", "meta", "pose", "twist", "progress", "scene_id"):
        assert torch.equal(getattr(got, f), getattr(ref, f))
    light = ds.batch([3, 1], frames=False)
    assert light.rgbd.shape == ref.rgbd[:2].shape and light.rgbd.stride() == (0,) * 5
    # the global batches do not depend on the number of ranks; shards are contiguous and disjoint
    one = GlobalBatchSampler(10, 4, seed=7)
    two = [GlobalBatchSampler(10, 4, seed=7, rank=r, world_size=2) for r in range(2)]
    it1, it2 = iter(one), [iter(s) for s in two]
    for k in range(7):
        g = next(it1)
        assert g == one.global_batch(k) == next(it2[0]) + next(it2[1])
    # a restored sampler continues where the state was taken
    st = one.state_dict(5)
    again = GlobalBatchSampler(10, 4, seed=7)
    again.load_state_dict(st)
    assert next(iter(again)) == one.global_batch(5)


def _fake_episodes(E=3, T=20, hw=(8, 8), seed=0):
    """Episode arrays in the on-disk dtypes and layout of a dataset split (pcntf_warp._src.data.store)."""
    import numpy as np

    rng = np.random.default_rng(seed)
    H, W = hw
    f = lambda *s: rng.standard_normal(s).astype(np.float32)  # noqa: E731
    return {"rgb": rng.integers(0, 256, (E, T, 3, H, W), dtype=np.uint8),
            "depth": rng.uniform(0, 5, (E, T, H, W)).astype(np.float16), "proprio": f(E, T, 7),
            "actions": f(E, T, 2), "meta": np.abs(f(E, 8)) + 1, "pose": np.cumsum(f(E, T, 3), 1) * 0.1,
            "twist": f(E, T, 2), "progress": np.abs(f(E, T)) * 0.1, "scene_id": np.arange(E, dtype=np.int64),
            "surface_id": np.zeros(E, np.int64), "config_id": np.ones(E, np.int64),
            "episode_id": np.arange(E, dtype=np.int64), "kinetic": np.abs(f(E, T)), "energy": np.abs(f(E, T, 4)),
            "contact": rng.integers(0, 2, (E, T), dtype=np.uint8), "regime": np.abs(f(E, 5))}


def test_lazy_windows_equal_the_materialised_ones_in_data_loss_and_metrics():
    import numpy as np

    from pcntf_warp._src.data.store import WindowDataset
    from pcntf_warp._src.wm.evaluate import evaluate_model
    from pcntf_warp._src.wm.models import build_model
    from pcntf_warp._src.wm.train import adapt_config
    from pcntf_warp._src.wm.windows import as_windows, collate_windows

    ds = as_windows(WindowDataset(_fake_episodes(), history=8, horizon=8, stride=2))
    full = ds.batch(np.arange(len(ds)))
    idx = [4, 0, len(ds) - 1]
    one_by_one, vectorised, ref = collate_windows([ds[i] for i in idx]), ds.batch(idx), full.index(torch.tensor(idx))
    for name in ("rgbd", "proprio", "actions", "meta", "pose", "twist", "progress", "scene_id", "config_id",
                 "episode_id", "kinetic", "energy", "contact", "regime"):
        assert torch.equal(getattr(one_by_one, name), getattr(ref, name)), name
        assert torch.equal(getattr(vectorised, name), getattr(ref, name)), name
    assert ds.batch(idx, frames=False).rgbd.shape == ref.rgbd.shape

    mcfg, tcfg = _tiny_cfg()
    torch.manual_seed(0)
    model = build_model("generic", adapt_config(mcfg, full))
    model.fit_normalizers(full)
    streamed = build_model("generic", adapt_config(mcfg, full))
    streamed.norm.fit_windows(ds, chunk=3)  # chunked float64 passes == one float32 pass, to rounding
    for (k, a), b in zip(model.norm.state_dict().items(), streamed.norm.state_dict().values()):
        assert torch.allclose(a.float(), b.float(), rtol=1e-5, atol=1e-6), k
    lazy, eager = evaluate_model(model, ds, batch_size=4), evaluate_model(model, full, batch_size=4)
    assert lazy == eager  # same windows in the same chunks: identical metrics
    np.testing.assert_equal(ds.labels("scene_id"), full.scene_id.numpy())


def test_the_probes_ceiling_reads_what_the_history_shows_and_nothing_from_shuffled_labels():
    """A "delay" label that the history determines (whether odometry speed rose over the 8 steps, a non-linear
    reading, noisy near its threshold) is read back by the network trained on the labels (R^2 > 0.6 on val); with
    the labels shuffled across training windows there is nothing to read (R^2 < 0.1). Seeded: the same call gives
    the same figures."""
    from dataclasses import replace as dc_replace

    from pcntf_warp._src.wm.benchmark import regime_identifiability
    from pcntf_warp._src.wm.synthetic import synthetic_windows

    def labelled(batch):
        regime = batch.regime.clone()
        regime[:, 1] = 0.1 * (batch.proprio[:, batch.history - 1, 3] > batch.proprio[:, 0, 3]).float()
        return dc_replace(batch, regime=regime)

    train, val = labelled(synthetic_windows(512, seed=0, split="train")), labelled(synthetic_windows(256, seed=0,
                                                                                                     split="val"))
    kw = dict(seed=0, steps=300, batch_size=128, hidden=64)
    r = regime_identifiability(train, val, **kw)
    assert r["probe_r2_delay"] > 0.6 and r["probe_r2_payload"] > 0.9  # payload: in the meta vector
    assert r == regime_identifiability(train, val, **kw)
    perm = torch.randperm(len(train), generator=torch.Generator().manual_seed(0))
    r0 = regime_identifiability(dc_replace(train, regime=train.regime[perm]), val, **kw)
    assert r0["probe_r2_delay"] < 0.1
