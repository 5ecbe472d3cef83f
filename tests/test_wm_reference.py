"""The benchmark's reference rows: the proprioception-only MLP (floor) and the oracle given the true regime."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from pcntf_warp._src.errors import ArgumentError, CheckpointError
from pcntf_warp._src.wm.benchmark import evaluate_reference
from pcntf_warp._src.wm.reference import ReferenceConfig, load_reference, save_reference, train_reference
from pcntf_warp._src.wm.synthetic import synthetic_windows


@pytest.fixture(scope="module")
def data():
    return synthetic_windows(128, horizon=32, seed=0), synthetic_windows(48, horizon=32, seed=1, split="val")


def test_training_beats_the_untrained_mlp_and_only_the_oracle_reads_the_regime(data):
    train, val = data
    untrained, _ = train_reference(train, ReferenceConfig(kind="mlp", steps=1))
    mlp, rec = train_reference(train, ReferenceConfig(kind="mlp", steps=200))
    oracle, _ = train_reference(train, ReferenceConfig(kind="oracle", steps=200))
    assert rec["steps"] == 200 and rec["params"] == mlp.num_parameters()
    base, fit = evaluate_reference(untrained, val), evaluate_reference(mlp, val)
    assert fit["nrmse_0p8s"] < 0.8 * base["nrmse_0p8s"] and fit["nrmse_3p2s"] is not None
    other = replace(val, regime=val.regime + 1.0)
    with torch.no_grad():
        assert torch.equal(mlp.predict(val).pose, mlp.predict(other).pose)
        assert not torch.equal(oracle.predict(val).pose, oracle.predict(other).pose)
    # a shorter horizon is the prefix of the long one (later commands cannot change earlier motion)
    with torch.no_grad():
        short = mlp.predict(replace(val, actions=val.actions.clone()), horizon=8).pose
        val2 = replace(val, actions=val.actions.clone())
        val2.actions[:, 8 + 7 + 1:] = 0.0  # commands after 0.8 s: held constant by the 8-step query
        assert torch.allclose(short, mlp.predict(val2, horizon=8).pose)


def test_checkpoint_round_trip_and_kind_check(data, tmp_path):
    train, val = data
    model, rec = train_reference(train, ReferenceConfig(kind="oracle", steps=5))
    save_reference(tmp_path / "o", model, rec)
    back = load_reference(tmp_path / "o", expect="oracle")
    with torch.no_grad():
        assert torch.equal(back.predict(val).pose, model.predict(val).pose)
    with pytest.raises(CheckpointError, match="expected 'mlp'"):
        load_reference(tmp_path / "o", expect="mlp", label="--mlp")
    with pytest.raises(ArgumentError, match="kind"):
        ReferenceConfig(kind="lstm").validate()
    with pytest.raises(ArgumentError, match="horizon"):
        train_reference(synthetic_windows(8, horizon=8), ReferenceConfig())
