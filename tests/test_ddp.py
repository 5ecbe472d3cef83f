"""Data-parallel world-model training (DDP, gloo on CPU) equals single-process training on the same global batch.

Two local processes are spawned with ``torch.multiprocessing`` (file rendezvous, gloo on the loopback interface).
Each reads its contiguous half of every global batch; SIGReg is computed on the all-gathered embeddings with
the same directions on both ranks. Checked against one process on the whole batch:

- one objective evaluation and backward (``model(batch, ...)`` through DDP): the mean of the ranks' losses, the
  SIGReg value and the DDP-averaged gradients of every parameter, up to reduction order (1e-5);
- a 3-step training run (``train_world_model`` under the process group): rank 0's loss history and final weights.
"""

from __future__ import annotations

import os
import pickle
from dataclasses import replace

import pytest
import torch

from pcntf_warp._src.wm.config import quick_config
from pcntf_warp._src.wm.models import build_model
from pcntf_warp._src.wm.synthetic import synthetic_windows
from pcntf_warp._src.wm.train import adapt_config, train_world_model

WORLD = 2
TOL = 1e-5


def _setup(kind="generic"):
    mcfg, tcfg = quick_config()
    tcfg = replace(tcfg, batch_size=8, sig_slices=32, steps=3, eval_every=3, val_windows=8, warmup_steps=1,
                   threads=1)
    train = synthetic_windows(16, seed=4, split="train")
    val = synthetic_windows(8, seed=4, split="val")
    mcfg = adapt_config(mcfg, train)
    return kind, mcfg, tcfg, train, val


def _one_step(model, batch, tcfg, gather, ddp=None):
    res = (ddp or model)(batch, tcfg, torch.Generator().manual_seed(11), gather=gather)
    res.loss.backward()
    grads = {n: p.grad.detach().clone() for n, p in model.named_parameters() if p.grad is not None}
    return res.loss.item(), res.logs["sigreg"], grads


def _worker(rank: int, rdzv: str, out: str, kind: str):
    import torch.distributed as dist
    from torch.nn.parallel import DistributedDataParallel

    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{rdzv}", rank=rank, world_size=WORLD)
    try:
        kind, mcfg, tcfg, train, val = _setup(kind)
        torch.manual_seed(0)
        model = build_model(kind, mcfg)
        model.fit_normalizers(train)
        ddp = DistributedDataParallel(model, forward_sync_buffers=False)
        half = tcfg.batch_size // WORLD
        shard = train.index(slice(rank * half, (rank + 1) * half))
        loss, sig, grads = _one_step(model, shard, tcfg, True, ddp)
        losses = [None] * WORLD
        dist.all_gather_object(losses, loss)
        result = train_world_model(kind, train, val, None, mcfg, tcfg)
        if rank == 0:
            with open(out, "wb") as f:
                pickle.dump({"losses": losses, "sigreg": sig, "grads": grads, "history": result.history,
                             "state": {k: v.clone() for k, v in result.model.state_dict().items()},
                             "steps_run": result.steps_run}, f)
        # both ranks done before either leaves (as `pcntf train wm` does): without it a rank that tore down first
        # once aborted the other ("terminate called without an active exception", CI)
        dist.barrier()
    except BaseException:
        dist.destroy_process_group()
        raise
    # Done, results written: leave without tearing gloo's threads and the interpreter down. With the barrier, the
    # teardown still aborted a rank once in three CI runs (2026-12-23, the same message) after the work was done;
    # what this test compares is the work.
    os._exit(0)


def _run_ddp(tmp_path, kind):
    import torch.multiprocessing as mp

    os.environ.setdefault("GLOO_SOCKET_IFNAME", "lo")
    out = tmp_path / "rank0.pkl"
    mp.spawn(_worker, args=(str(tmp_path / "rdzv"), str(out), kind), nprocs=WORLD, join=True)
    with open(out, "rb") as f:
        return pickle.load(f)


@pytest.mark.parametrize("kind", ["generic", pytest.param("elwm", marks=pytest.mark.slow)])
def test_ddp_matches_a_single_process(kind, tmp_path):
    got = _run_ddp(tmp_path, kind)
    kind, mcfg, tcfg, train, val = _setup(kind)
    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        torch.manual_seed(0)
        model = build_model(kind, mcfg)
        model.fit_normalizers(train)
        loss, sig, grads = _one_step(model, train.index(slice(0, tcfg.batch_size)), tcfg, False)
        ref = train_world_model(kind, train, val, None, mcfg, tcfg)
    finally:
        torch.set_num_threads(prev)

    # one step: loss (mean over ranks), the global SIGReg on every rank, averaged gradients
    assert abs(sum(got["losses"]) / WORLD - loss) <= TOL * max(1.0, abs(loss))
    assert abs(got["sigreg"] - sig) <= TOL * max(1.0, abs(sig))
    assert set(got["grads"]) == set(grads)
    worst = max(((got["grads"][n] - g).abs().max() / g.abs().max().clamp_min(1.0)).item() for n, g in grads.items())
    assert worst <= TOL, worst
    # a short training run: rank 0's history and final weights
    assert got["steps_run"] == ref.steps_run == tcfg.steps
    for a, b in zip(got["history"], ref.history):
        assert a["step"] == b["step"]
        for part in ("train", "val"):
            for key in ("loss", "pred", "sigreg", "decoder"):
                if key in b[part]:
                    assert abs(a[part][key] - b[part][key]) <= TOL * max(1.0, abs(b[part][key])), (part, key)
    ref_state = ref.model.state_dict()
    w = max(((got["state"][k] - t).abs().max()).item() for k, t in ref_state.items() if t.is_floating_point())
    assert w <= 1e-4, w  # three AdamW steps amplify reduction-order differences of the gradients a little


def test_gather_is_the_identity_without_a_process_group():
    from pcntf_warp._src.wm.losses import gather_windows

    x = torch.randn(3, 4, 5)
    assert gather_windows(x, 1) is x


@pytest.mark.slow
def test_torchrun_cli_matches_a_single_process(tmp_path):
    """``torchrun --nproc-per-node 2 -m pcntf_warp.cli train wm`` (gloo) writes one folder (rank 0) whose loss
    history matches the single-process CLI run (about 20 s: a tiny simulated dataset and two 4-step runs)."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    from pcntf_warp._src.data import DatasetConfig, generate_dataset
    from pcntf_warp.cli import main

    data = tmp_path / "q"
    generate_dataset(data, DatasetConfig(steps=24, train_rooms=1, train_terrain=1, heldout_scenes=1,
                                         episodes_train=16, episodes_val=4, episodes_extrap=6,
                                         episodes_heldout_scene=4), progress=False)
    args = ["train", "wm", "--model", "generic", "--quick", "--steps", "4", "--data", str(data), "--json",
            "--threads", "1"]
    assert main([*args, "--out", str(tmp_path / "one")]) == 0
    torchrun = Path(sys.executable).with_name("torchrun")
    env = dict(os.environ, GLOO_SOCKET_IFNAME="lo", OMP_NUM_THREADS="1")
    proc = subprocess.run([str(torchrun), "--nproc-per-node", "2", "--master-port", "29541", "-m", "pcntf_warp.cli",
                           *args, "--out", str(tmp_path / "two")], env=env, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert json.loads((tmp_path / "two" / "config.json").read_text())["world_size"] == 2
    one = json.loads((tmp_path / "one" / "history.json").read_text())
    two = json.loads((tmp_path / "two" / "history.json").read_text())
    assert [h["step"] for h in one] == [h["step"] for h in two]
    for a, b in zip(one, two):
        for part in ("train", "val"):
            if "loss" in a[part]:
                assert abs(a[part]["loss"] - b[part]["loss"]) <= TOL * max(1.0, abs(a[part]["loss"]))
