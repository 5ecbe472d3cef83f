"""Quick training runs on synthetic windows: validation loss goes down, outputs are written, evaluation is keyed
as the CLI promises."""

import json
from dataclasses import replace

import pytest
import torch

from pcntf_warp._src.wm.checkpoint import load_checkpoint, read_checkpoint
from pcntf_warp._src.wm.config import quick_config
from pcntf_warp._src.wm.evaluate import MODEL_NAMES, SPLITS, check_targets, evaluate_world_models, format_tables
from pcntf_warp._src.wm.synthetic import synthetic_split, synthetic_windows
from pcntf_warp._src.wm.train import train_from_root, train_world_model


@pytest.fixture(scope="module")
def splits():
    return {
        "train": synthetic_windows(96, seed=0, split="train"),
        "val": synthetic_windows(32, seed=0, split="val"),
        "heldout_regime": synthetic_windows(32, seed=0, split="heldout_regime"),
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
    assert best["decoder"] < 0.95 * first["decoder"]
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
    elwm = load_checkpoint(trained["elwm"][1])
    generic = load_checkpoint(trained["generic"][1])
    res = evaluate_world_models(elwm, generic, {s: splits[s] for s in SPLITS}, batch_size=16)
    assert set(res) == set(SPLITS)
    required = ("nrmse_0p8s", "pose_error", "twist_error", "action_intervention", "slow_m_intervention",
                "latent_mse", "energy_residual", "dissipation_nonneg_fraction", "params")
    for split in SPLITS:
        assert set(res[split]) == set(MODEL_NAMES)
        for name in MODEL_NAMES:
            assert all(k in res[split][name] for k in required)
        e, g = res[split]["elwm"], res[split]["generic"]
        assert e["energy_residual"] <= 1e-6 and e["dissipation_nonneg_fraction"] == 1.0
        assert res[split]["random_init"]["dissipation_nonneg_fraction"] == 1.0
        assert g["energy_residual"] is None
        assert abs(e["params"] - g["params"]) <= 0.1 * e["params"]
        assert e["nrmse_0p8s"] > 0 and e["action_intervention"] > 0
    json.dumps(res)  # JSON-serialisable as is
    text = format_tables(res)
    assert "Table 1" in text and "Table 2" in text
    assert set(check_targets(res)) == set(SPLITS)


def test_train_from_root_uses_the_loader(tmp_path):
    loader = lambda root, split: synthetic_split(root, split, n=32)  # noqa: E731
    r = train_from_root("generic", "unused", tmp_path, quick=True, loader=loader, steps=4, eval_every=2,
                        val_windows=16)
    assert (tmp_path / "checkpoint.pt").is_file() and len(r.history) == 3
    assert torch.isfinite(torch.tensor(r.best_val["loss"]))
