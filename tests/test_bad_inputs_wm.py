"""Bad inputs of the dataset, training and evaluation commands (``pcntf data``, ``pcntf train wm``,
``pcntf eval wm``): each ends in one clear line, exit 2, and nothing written (see ``tests/badinput.py``).

A tiny dataset and two 2-step checkpoints are built once for the module; every corrupted checkpoint and shard is
derived from them. ``{ws}`` in a row stands for that module workspace, ``{tmp}`` for the test's own folder.
Ctrl-C is simulated in-process by making a function called mid-run raise ``KeyboardInterrupt``.
"""

from __future__ import annotations

import json
import math
import pickle
import shutil
import struct
import zipfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from badinput import Case, _fingerprint, run_case
from pcntf_warp._src.data import DatasetConfig, generate_dataset
from pcntf_warp.cli import main

# --------------------------------------------------------------------------------------------- module workspace


def _flip_in_largest_member(path: Path, out: Path, member_prefix: str = "") -> None:
    """Copy ``path`` (a zip: .npz or torch checkpoint) to ``out`` with one bit flipped in the middle of the data of
    its largest member (so the flip lands in array / tensor bytes, not in padding)."""
    with zipfile.ZipFile(path) as z:
        info = max((i for i in z.infolist() if i.filename.startswith(member_prefix)), key=lambda i: i.file_size)
    raw = bytearray(path.read_bytes())
    name_len, extra_len = struct.unpack("<HH", raw[info.header_offset + 26: info.header_offset + 30])
    start = info.header_offset + 30 + name_len + extra_len
    raw[start + info.file_size // 2] ^= 0x10
    out.write_bytes(bytes(raw))


def _rewrite_shard(src: Path, dest: Path, **changes) -> None:
    with np.load(src) as d:
        arrays = {k: d[k] for k in d.files}
    for k, fn in changes.items():
        arrays[k] = fn(arrays[k])
    with open(dest, "wb") as f:
        np.savez(f, **arrays)


def _nan_first(a):
    a = a.copy()
    a.reshape(-1)[5] = np.nan
    return a


#: Dataset variants: name -> function(folder) corrupting the copy of the good dataset in place. Each corrupts
#: train.npz (read first by `data info` and by `train wm`) and extrap_payload.npz (read first by `eval wm`).
SHARD_VARIANTS = {
    "trunc": lambda f, s: (f / s).write_bytes((f / s).read_bytes()[: (f / s).stat().st_size // 2]),
    "flip": lambda f, s: _flip_in_largest_member(f / s, f / s),
    "wrongshape": lambda f, s: _rewrite_shard(f / s, f / s, pose=lambda a: a[..., :2]),
    "dtype": lambda f, s: _rewrite_shard(f / s, f / s, twist=lambda a: a.astype(np.float64)),
    "nan": lambda f, s: _rewrite_shard(f / s, f / s, pose=_nan_first),
    "ids": lambda f, s: _rewrite_shard(f / s, f / s, scene_id=lambda a: a + 99),
    "missing": lambda f, s: (f / s).unlink(),
}


#: Smaller than ``DatasetConfig.quick()`` (which test_cli.py runs through the CLI): 2 windows per episode, enough
#: for one quick-preset batch of 16.
TINY = DatasetConfig(steps=40, train_rooms=1, train_terrain=1, heldout_scenes=1, episodes_train=16, episodes_val=4,
                     episodes_extrap=6, episodes_heldout_scene=4)


@pytest.fixture(scope="module")
def ws(tmp_path_factory):
    root = tmp_path_factory.mktemp("wm_bad")
    generate_dataset(root / "q", TINY, progress=False)
    for kind, name in (("elwm", "elwm"), ("generic", "gen")):
        assert main(["train", "wm", "--model", kind, "--quick", "--steps", "1", "--data", str(root / "q"),
                     "--out", str(root / name), "--json"]) == 0

    # corrupted checkpoints, all derived from the good ELWM one
    ck = root / "ck"
    ck.mkdir()
    good = (root / "elwm" / "checkpoint.pt").read_bytes()
    (ck / "trunc.pt").write_bytes(good[: len(good) // 2])
    (ck / "zero.pt").write_bytes(bytes(len(good)))
    (ck / "rand.pt").write_bytes(np.random.default_rng(0).bytes(len(good)))
    _flip_in_largest_member(root / "elwm" / "checkpoint.pt", ck / "flip.pt", member_prefix="")
    with open(ck / "pickle.pt", "wb") as f:
        pickle.dump({"weights": [1, 2, 3]}, f)
    torch.save({"weights": torch.zeros(3)}, ck / "foreign.pt")
    payload = torch.load(root / "elwm" / "checkpoint.pt", weights_only=True)

    def variant(name, hashed=False, config=None, **state):
        d = dict(payload, state_dict=dict(payload["state_dict"]))
        if not hashed:
            d.pop("sha256")  # as a checkpoint written before the hash, or by someone else
        for k, fn in state.items():
            key = k.replace("__", ".")
            if fn is None:
                d["state_dict"].pop(key)
            else:
                d["state_dict"][key] = fn(d["state_dict"][key])
        if config:
            d["config"] = dict(d["config"], **config)
        torch.save(d, ck / f"{name}.pt")

    def nan(t):
        t = t.clone()
        t.view(-1)[0] = math.nan
        return t

    variant("shape", norm__pose_std=lambda t: torch.zeros(3, 5))
    variant("dtype", norm__pose_std=lambda t: t.double())
    variant("missing_key", norm__pose_std=None)
    variant("nan", norm__pose_std=nan)
    variant("nan_hashed", hashed=True, norm__pose_std=nan)
    variant("dt", config={"dt": 0.2})
    shutil.copy(root / "elwm" / "checkpoint.pt", ck / "elwm_copy.pt")
    (root / "nockpt").mkdir()
    # reference MLPs given to `eval wm --mlp / --oracle`
    from pcntf_warp._src.data import load_split
    from pcntf_warp._src.wm.reference import ReferenceConfig, save_reference, train_reference

    long = load_split(root / "q", "train", history=8, horizon=32, stride=4)
    save_reference(root / "oracle", *train_reference(long, ReferenceConfig(kind="oracle", steps=2)))
    shutil.copytree(root / "oracle", root / "ref_trunc")
    ref = root / "ref_trunc" / "reference.pt"
    ref.write_bytes(ref.read_bytes()[:100])

    # corrupted datasets
    dw = root / "dw"
    for name, corrupt in SHARD_VARIANTS.items():
        shutil.copytree(root / "q", dw / name)
        for shard in ("train.npz", "extrap_payload.npz"):
            corrupt(dw / name, shard)
    for name, text in (("manifest_json", "{not json"), ("manifest_keys", None)):
        shutil.copytree(root / "q", dw / name)
        m = dw / name / "manifest.json"
        if text is None:
            d = json.loads(m.read_text())
            del d["episodes"]
            text = json.dumps(d)
        m.write_text(text)
    # training folders given to `train wm --resume`
    rs = root / "rs"
    for name in ("trunc", "flip", "nostate"):
        shutil.copytree(root / "elwm", rs / name)
    last = (root / "elwm" / "last.pt").read_bytes()
    (rs / "trunc" / "last.pt").write_bytes(last[: len(last) // 2])
    _flip_in_largest_member(root / "elwm" / "last.pt", rs / "flip" / "last.pt", member_prefix="")
    shutil.copy(root / "elwm" / "checkpoint.pt", rs / "nostate" / "last.pt")  # a checkpoint without resume state
    # a benchmark folder whose ELWM was trained with other settings (1 step, not the quick preset's)
    shutil.copytree(root / "elwm", root / "stale" / "elwm_seed0")
    # a dataset whose scenes went missing (the simulator row needs them)
    shutil.copytree(root / "q", root / "noscenes")
    for usd in (root / "noscenes" / "scenes").glob("*.usda"):
        usd.unlink()
    (root / "foreign").mkdir()
    (root / "foreign" / "notes.txt").write_text("not a dataset\n")
    (root / "afile").write_text("a file\n")
    (root / "existing.json").write_text("{}\n")
    return root


# --------------------------------------------------------------------------------------------- the table

EVAL = ("eval", "wm", "--elwm", "{ws}/elwm", "--generic", "{ws}/gen", "--data", "{ws}/q", "--json")
EVAL_OUT = ("--out", "{tmp}/eval.json")
TRAIN = ("train", "wm", "--model", "elwm", "--quick", "--steps", "2", "--data", "{ws}/q", "--out", "{tmp}/run")


def _eval(elwm="{ws}/elwm", generic="{ws}/gen", data="{ws}/q", *extra):
    return ("eval", "wm", "--elwm", elwm, "--generic", generic, "--data", data, "--json", *EVAL_OUT, *extra)


def _train(data="{ws}/q", *extra, out="{tmp}/run"):
    return ("train", "wm", "--model", "elwm", "--quick", "--steps", "2", "--data", data, "--out", out, *extra)


NO_EVAL_OUT = ("{tmp}/eval.json",)
NO_RUN = ("{tmp}/run",)

CASES = [
    # checkpoints given to `eval wm`
    Case("ckpt_trunc", _eval("{ws}/ck/trunc.pt"), ("ck/trunc.pt", "not a readable torch checkpoint"),
         untouched=NO_EVAL_OUT),
    Case("ckpt_zero", _eval("{ws}/ck/zero.pt"), ("ck/zero.pt", "not a readable torch checkpoint"),
         untouched=NO_EVAL_OUT),
    Case("ckpt_rand", _eval("{ws}/ck/rand.pt"), ("ck/rand.pt", "not a readable torch checkpoint"),
         untouched=NO_EVAL_OUT),
    Case("ckpt_pickle", _eval("{ws}/ck/pickle.pt"), ("ck/pickle.pt", "not a readable torch checkpoint"),
         untouched=NO_EVAL_OUT),
    Case("ckpt_foreign", _eval("{ws}/ck/foreign.pt"), ("ck/foreign.pt", "not a pcntf world-model checkpoint"),
         untouched=NO_EVAL_OUT),
    Case("ckpt_flip", _eval("{ws}/ck/flip.pt"), ("ck/flip.pt", "SHA-256"), untouched=NO_EVAL_OUT),
    Case("ckpt_shape", _eval("{ws}/ck/shape.pt"), ("--elwm", "ck/shape.pt", "'norm.pose_std'", "[3, 5]", "[8, 3]"),
         untouched=NO_EVAL_OUT),
    Case("ckpt_dtype", _eval("{ws}/ck/dtype.pt"), ("ck/dtype.pt", "'norm.pose_std'", "float64"),
         untouched=NO_EVAL_OUT),
    Case("ckpt_missing_key", _eval("{ws}/ck/missing_key.pt"), ("ck/missing_key.pt", "lacks 'norm.pose_std'"),
         untouched=NO_EVAL_OUT),
    Case("ckpt_nan", _eval("{ws}/ck/nan.pt"), ("ck/nan.pt", "'norm.pose_std'", "non-finite"),
         untouched=NO_EVAL_OUT),
    Case("ckpt_nan_hashed", _eval("{ws}/ck/nan_hashed.pt"), ("ck/nan_hashed.pt", "SHA-256"), untouched=NO_EVAL_OUT),
    Case("ckpt_none_in_folder", _eval("{ws}/nockpt"), ("nockpt/checkpoint.pt", "no world-model checkpoint"),
         untouched=NO_EVAL_OUT),
    Case("ckpt_dt_mismatch", _eval("{ws}/ck/dt.pt"), ("--elwm", "ck/dt.pt", "dt 0.2"), untouched=NO_EVAL_OUT),
    Case("ckpt_swapped", _eval("{ws}/gen", "{ws}/elwm"), ("--elwm", "gen/checkpoint.pt", "generic", "swapped"),
         untouched=NO_EVAL_OUT),
    Case("ckpt_elwm_as_generic", _eval("{ws}/elwm", "{ws}/ck/elwm_copy.pt"), ("--generic", "elwm_copy.pt", "ELWM"),
         untouched=NO_EVAL_OUT),
    Case("ckpt_same_for_both", _eval("{ws}/elwm", "{ws}/elwm/checkpoint.pt"), ("--elwm", "--generic", "same"),
         untouched=NO_EVAL_OUT),
    # shards and manifests, through `data info`, `eval wm` and `train wm`
    *[Case(f"info_shard_{v}", ("data", "info", f"{{ws}}/dw/{v}"), (f"dw/{v}/train.npz", *names))
      for v, names in (("trunc", ("cannot be read",)), ("flip", ("'rgb'", "CRC")),
                       ("wrongshape", ("'pose'", "[16, 40, 2]", "[16, 40, 3]")), ("dtype", ("'twist'", "float64")),
                       ("nan", ("'pose'", "non-finite")), ("ids", ("'scene_id'",)), ("missing", ("missing",)))],
    *[Case(f"eval_shard_{v}", _eval(data=f"{{ws}}/dw/{v}"), (f"dw/{v}/extrap_payload.npz", *names),
           untouched=NO_EVAL_OUT)
      for v, names in (("trunc", ("cannot be read",)), ("flip", ("'rgb'", "CRC")), ("wrongshape", ("'pose'",)),
                       ("nan", ("'pose'", "non-finite")), ("missing", ("missing",)))],
    *[Case(f"train_shard_{v}", _train(f"{{ws}}/dw/{v}"), (f"dw/{v}/train.npz", *names), untouched=NO_RUN)
      for v, names in (("trunc", ("cannot be read",)), ("flip", ("'rgb'", "CRC")), ("nan", ("'pose'", "non-finite")))],
    Case("info_manifest_json", ("data", "info", "{ws}/dw/manifest_json"), ("manifest.json", "not valid JSON")),
    Case("info_manifest_keys", ("data", "info", "{ws}/dw/manifest_keys"), ("manifest.json", "'episodes'")),
    Case("eval_manifest_keys", _eval(data="{ws}/dw/manifest_keys"), ("manifest.json", "'episodes'"),
         untouched=NO_EVAL_OUT),
    Case("train_data_not_a_dataset", _train("{ws}/foreign"), ("foreign", "no manifest.json"),
         untouched=NO_RUN + ("{ws}/foreign",)),
    # seeds, counts and devices
    Case("gen_seed_neg", ("data", "generate", "--out", "{tmp}/d", "--quick", "--seed", "-1"), ("--seed", "-1"),
         untouched=("{tmp}/d",)),
    Case("gen_seed_huge", ("data", "generate", "--out", "{tmp}/d", "--quick", "--seed", "4294967296"), ("--seed",),
         untouched=("{tmp}/d",)),
    Case("train_seed_neg", _train("{ws}/q", "--seed", "-1"), ("--seed", "-1"), untouched=NO_RUN),
    Case("eval_seed_neg", _eval("{ws}/elwm", "{ws}/gen", "{ws}/q", "--seed", "-1"), ("--seed", "-1"),
         untouched=NO_EVAL_OUT),
    Case("train_steps0", _train("{ws}/q", "--steps", "0"), ("--steps",), untouched=NO_RUN),
    Case("train_threads0", _train("{ws}/q", "--threads", "0"), ("--threads",), untouched=NO_RUN),
    Case("train_max_minutes0", _train("{ws}/q", "--max-minutes", "0"), ("--max-minutes",), untouched=NO_RUN),
    Case("train_max_minutes_nan", _train("{ws}/q", "--max-minutes", "nan"), ("--max-minutes",), untouched=NO_RUN),
    Case("train_dev_cuda_-1", _train("{ws}/q", "--device", "cuda:-1"), ("cuda:-1",), untouched=NO_RUN),
    Case("train_dev_gpu", _train("{ws}/q", "--device", "gpu"), ("'gpu'",), untouched=NO_RUN),
    Case("eval_dev_cuda_-1", _eval("{ws}/elwm", "{ws}/gen", "{ws}/q", "--device", "cuda:-1"), ("cuda:-1",),
         untouched=NO_EVAL_OUT),
    # the overwrite policy: nothing existing is replaced without --force, nothing foreign even with it
    Case("gen_exists", ("data", "generate", "--out", "{ws}/q", "--quick"), ("{ws}/q", "--force"),
         untouched=("{ws}/q",)),
    Case("gen_out_is_file", ("data", "generate", "--out", "{ws}/afile", "--quick", "--force"),
         ("afile", "not a folder"), untouched=("{ws}/afile",)),
    Case("gen_parent_is_file", ("data", "generate", "--out", "{ws}/afile/ds", "--quick"), ("afile", "not a folder"),
         untouched=("{ws}/afile",)),
    Case("gen_force_foreign", ("data", "generate", "--out", "{ws}/foreign", "--quick", "--force"),
         ("foreign", "refusing"), untouched=("{ws}/foreign",)),
    Case("train_exists", _train("{ws}/q", out="{ws}/elwm"), ("{ws}/elwm", "--force"), untouched=("{ws}/elwm",)),
    Case("train_force_foreign", _train("{ws}/q", "--force", out="{ws}/foreign"), ("foreign", "refusing"),
         untouched=("{ws}/foreign",)),
    Case("resume_missing", ("train", "wm", "--resume", "{tmp}/nothing", "--data", "{ws}/q"),
         ("--resume", "nothing", "no training folder"), untouched=("{tmp}/nothing",)),
    Case("resume_foreign", ("train", "wm", "--resume", "{ws}/foreign", "--data", "{ws}/q"),
         ("--resume", "foreign", "last.pt"), untouched=("{ws}/foreign",)),
    Case("resume_truncated", ("train", "wm", "--resume", "{ws}/rs/trunc", "--data", "{ws}/q", "--steps", "3"),
         ("rs/trunc/last.pt", "truncated or corrupted"), untouched=("{ws}/rs/trunc",)),
    Case("resume_flipped", ("train", "wm", "--resume", "{ws}/rs/flip", "--data", "{ws}/q", "--steps", "3"),
         ("rs/flip/last.pt", "SHA-256"), untouched=("{ws}/rs/flip",)),
    Case("resume_no_state", ("train", "wm", "--resume", "{ws}/rs/nostate", "--data", "{ws}/q", "--steps", "3"),
         ("rs/nostate/last.pt", "no resume state"), untouched=("{ws}/rs/nostate",)),
    Case("resume_finished", ("train", "wm", "--resume", "{ws}/elwm", "--data", "{ws}/q"),
         ("already ran", "--steps"), untouched=("{ws}/elwm",)),
    Case("resume_wrong_model", ("train", "wm", "--resume", "{ws}/elwm", "--model", "generic", "--data", "{ws}/q",
                                "--steps", "3"), ("--model generic", "elwm"), untouched=("{ws}/elwm",)),
    Case("resume_with_seed", ("train", "wm", "--resume", "{ws}/elwm", "--seed", "3", "--data", "{ws}/q"),
         ("--seed", "--resume"), untouched=("{ws}/elwm",)),
    Case("resume_with_payload_affine", ("train", "wm", "--resume", "{ws}/elwm", "--payload-affine", "--data", "{ws}/q"),
         ("--payload-affine", "--resume"), untouched=("{ws}/elwm",)),
    Case("train_no_model", ("train", "wm", "--quick", "--out", "{tmp}/run", "--data", "{ws}/q"),
         ("--model", "--resume"), untouched=NO_RUN),
    Case("eval_out_exists", ("eval", "wm", "--elwm", "{ws}/elwm", "--generic", "{ws}/gen", "--data", "{ws}/q",
                             "--out", "{ws}/existing.json"), ("existing.json", "--force"),
         untouched=("{ws}/existing.json",)),
    Case("eval_bad_split", _eval("{ws}/elwm", "{ws}/gen", "{ws}/q", "--splits", "val,nope"), ("--splits", "nope"),
         untouched=NO_EVAL_OUT),
    Case("eval_same_elwm_twice", ("eval", "wm", "--elwm", "{ws}/elwm", "{ws}/elwm", "--generic", "{ws}/gen",
                                  "--data", "{ws}/q", "--json", *EVAL_OUT), ("--elwm", "same checkpoint"),
         untouched=NO_EVAL_OUT),
    Case("eval_mlp_no_reference", _eval("{ws}/elwm", "{ws}/gen", "{ws}/q", "--mlp", "{ws}/elwm"),
         ("--mlp", "elwm/reference.pt", "does not exist"), untouched=NO_EVAL_OUT),
    Case("eval_mlp_is_oracle", _eval("{ws}/elwm", "{ws}/gen", "{ws}/q", "--mlp", "{ws}/oracle"),
         ("--mlp", "oracle/reference.pt", "'oracle'", "'mlp'"), untouched=NO_EVAL_OUT),
    Case("eval_reference_truncated", _eval("{ws}/elwm", "{ws}/gen", "{ws}/q", "--oracle", "{ws}/ref_trunc"),
         ("--oracle", "ref_trunc/reference.pt", "cannot be read"), untouched=NO_EVAL_OUT),
    Case("eval_dataset_without_scenes", _eval("{ws}/elwm", "{ws}/gen", "{ws}/noscenes"),
         ("noscenes/scenes/rooms_0.usda", "2 more", "--no-simulator"), untouched=NO_EVAL_OUT),
    Case("bench_no_out", ("bench", "wm", "--quick", "--data", "{ws}/q"), ("--out",)),
    Case("bench_bad_ablation", ("bench", "wm", "--data", "{ws}/q", "--out", "{tmp}/bench", "--ablations", "nope"),
         ("--ablations", "nope"), untouched=("{tmp}/bench",)),
    Case("bench_zero_seeds", ("bench", "wm", "--out", "{tmp}/bench", "--seeds", "0"), ("--seeds",),
         untouched=("{tmp}/bench",)),
    Case("bench_zero_workers", ("bench", "wm", "--out", "{tmp}/bench", "--workers", "0"), ("--workers",),
         untouched=("{tmp}/bench",)),
    Case("bench_zero_threads", ("bench", "wm", "--out", "{tmp}/bench", "--threads", "0"), ("--threads",),
         untouched=("{tmp}/bench",)),
    Case("bench_stale_folder", ("bench", "wm", "--quick", "--data", "{ws}/q", "--out", "{ws}/stale", "--seeds", "1"),
         ("--out", "elwm_seed0", "other settings", "steps=1", "this run: 60", "--force"),
         untouched=("{ws}/stale",)),
]


def _in_ws(case: Case, ws: Path) -> Case:
    def sub(texts):
        return tuple(t.replace("{ws}", str(ws)) for t in texts)

    return replace(case, argv=sub(case.argv), names=sub(case.names), untouched=sub(case.untouched))


def test_case_ids_are_unique():
    ids = [c.id for c in CASES]
    assert len(ids) == len(set(ids))


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input(case, ws, tmp_path, capsys):
    run_case(_in_ws(case, ws), tmp_path, capsys)


# --------------------------------------------------------------------------------------------- good inputs still work


def test_good_checkpoints_and_data_pass_the_checks(ws):
    from pcntf_warp._src.data.store import load_episodes
    from pcntf_warp._src.wm.checkpoint import load_checkpoint, read_checkpoint

    raw = read_checkpoint(ws / "elwm")
    assert len(raw["sha256"]) == 64 and raw["truncated_by_time_limit"] is False and raw["steps_run"] == 1
    assert load_checkpoint(ws / "gen", expect="generic").kind == "generic"
    assert load_checkpoint(ws / "ck" / "dt.pt").kind == "elwm"  # no hash (older checkpoints) still loads
    for split in ("train", "val", "extrap_payload", "heldout_scene"):
        assert load_episodes(ws / "q", split)["pose"].dtype == np.float32


# --------------------------------------------------------------------------------------------- interrupts, temporaries


def _siblings(path: Path) -> list[Path]:
    return sorted(path.parent.glob(f".{path.name}.*"))


def test_interrupted_regeneration_keeps_the_old_dataset(ws, tmp_path, capsys, monkeypatch):
    from pcntf_warp._src.data import store

    data = tmp_path / "data"
    shutil.copytree(ws / "q", data)
    before = _fingerprint(data)
    seen = {}

    def interrupt(plans, *args, **kwargs):  # called once the scenes of the new dataset are written
        seen["temporaries"] = [p for p in _siblings(data) if (p / "scenes").is_dir()]
        raise KeyboardInterrupt

    monkeypatch.setattr(store, "simulate_episodes", interrupt)
    capsys.readouterr()
    assert main(["data", "generate", "--out", str(data), "--quick", "--force", "--json"]) == 130
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "interrupted" in err[0]
    assert seen["temporaries"], "the new dataset was not being built beside the old one"
    assert _fingerprint(data) == before
    assert _siblings(data) == []


def test_interrupted_training_keeps_the_old_folder(ws, tmp_path, capsys, monkeypatch):
    from pcntf_warp._src.wm import train

    run = tmp_path / "run"
    shutil.copytree(ws / "gen", run)
    before = _fingerprint(run)
    calls = {"n": 0}
    objective = train.wm_objective

    def interrupt(*args, **kwargs):  # the first validation has already written history.json
        calls["n"] += 1
        if calls["n"] == 3:
            assert any((p / "history.json").is_file() for p in _siblings(run))
            raise KeyboardInterrupt
        return objective(*args, **kwargs)

    from pcntf_warp._src.wm import losses

    monkeypatch.setattr(train, "wm_objective", interrupt)  # validation
    monkeypatch.setattr(losses, "wm_objective", interrupt)  # training steps, through WorldModel.forward
    capsys.readouterr()
    code = main(["train", "wm", "--model", "generic", "--quick", "--steps", "5", "--data", str(ws / "q"),
                 "--out", str(run), "--force", "--json"])
    assert code == 130 and calls["n"] == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "interrupted" in err[0]
    assert _fingerprint(run) == before
    assert _siblings(run) == []


def test_force_replaces_a_training_folder_whole_and_cleans_stale_temporaries(ws, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(ws / "elwm", run)
    (run / "stray_from_an_older_run.txt").write_text("x")
    # what SIGKILL leaves: a half-built folder holding atomic_path's own temporary, and an old folder set aside
    stale = tmp_path / ".run.k1ll3d.tmp"
    stale.mkdir()
    (stale / ".checkpoint.pt.abc123.pt").write_bytes(b"half")
    (tmp_path / ".run.0ld.old").mkdir()
    capsys.readouterr()
    summary = None
    assert main(["train", "wm", "--model", "generic", "--quick", "--steps", "1", "--data", str(ws / "q"),
                 "--out", str(run), "--force", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["model"] == "generic" and summary["steps_run"] == 1
    assert not (run / "stray_from_an_older_run.txt").exists()  # the folder was replaced, not mixed
    assert json.loads((run / "config.json").read_text())["model"] == "generic"
    assert _siblings(run) == []


def test_a_folder_set_aside_by_a_killed_swap_is_restored(tmp_path):
    from pcntf_warp._src.errors import ArgumentError
    from pcntf_warp._src.io import atomic_folder

    dest = tmp_path / "ds"
    aside = tmp_path / ".ds.x1.old"
    aside.mkdir()
    (aside / "manifest.json").write_text("{}")
    with pytest.raises(ArgumentError, match="--force"):
        with atomic_folder(dest, False, "dataset folder", ("manifest.json",)):
            pass
    assert (dest / "manifest.json").read_text() == "{}" and _siblings(dest) == []


# --------------------------------------------------------------------------------------------- time limit


def test_training_is_bounded_by_steps_and_a_time_limit_is_reported(tmp_path):
    from pcntf_warp._src.wm.checkpoint import read_checkpoint
    from pcntf_warp._src.wm.config import TrainConfig, default_config, quick_config
    from pcntf_warp._src.wm.synthetic import synthetic_windows
    from pcntf_warp._src.wm.train import train_world_model

    assert TrainConfig().max_minutes is None
    assert default_config()[1].max_minutes is None and quick_config()[1].max_minutes is None
    mcfg, tcfg = quick_config()
    tcfg = replace(tcfg, steps=3, eval_every=3, val_windows=16, max_minutes=1e-9)
    train, val = synthetic_windows(16, seed=0, split="train"), synthetic_windows(16, seed=0, split="val")
    r = train_world_model("generic", train, val, tmp_path / "cut", mcfg, tcfg)
    assert r.truncated_by_time_limit and r.steps_run == 1 and r.steps_planned == 3
    history = json.loads((tmp_path / "cut" / "history.json").read_text())
    assert history[-1]["truncated_by_time_limit"] is True and history[-1]["step"] == 1
    assert json.loads((tmp_path / "cut" / "config.json").read_text())["truncated_by_time_limit"] is True
    assert read_checkpoint(tmp_path / "cut")["truncated_by_time_limit"] is True
    full = train_world_model("generic", train, val, None, mcfg, replace(tcfg, max_minutes=None))
    assert not full.truncated_by_time_limit and full.steps_run == 3
    with pytest.raises(Exception, match="max_minutes"):
        TrainConfig(max_minutes=0.0).validate()


def test_a_time_limited_run_says_so_in_the_summary_and_in_eval(ws, tmp_path, capsys):
    capsys.readouterr()
    assert main(["train", "wm", "--model", "generic", "--quick", "--steps", "40", "--max-minutes", "1e-6",
                 "--data", str(ws / "q"), "--out", str(tmp_path / "cut"), "--json"]) == 0
    out, err = capsys.readouterr()
    summary = json.loads(out)
    assert summary["truncated_by_time_limit"] is True and summary["steps_run"] < summary["steps_planned"] == 40
    assert "--max-minutes" in err and "truncated_by_time_limit" in err
    assert main(["eval", "wm", "--elwm", str(ws / "elwm"), "--generic", str(tmp_path / "cut"), "--data",
                 str(ws / "q"), "--json"]) == 0
    out, err = capsys.readouterr()
    results = json.loads(out)
    for split in results.values():
        assert split["generic"]["truncated_by_time_limit"] is True
        assert split["elwm"]["truncated_by_time_limit"] is False and split["elwm"]["trained_steps"] == 1
    assert len(err.strip().splitlines()) == 1 and "generic" in err and "truncated_by_time_limit" in err


# --------------------------------------------------------------------------------------------- --resume


def test_stop_after_then_resume_through_the_cli(ws, tmp_path, capsys):
    run = tmp_path / "run"
    base = ["train", "wm", "--json", "--threads", "1"]
    assert main([*base, "--model", "generic", "--quick", "--steps", "2", "--stop-after", "1", "--data",
                 str(ws / "q"), "--out", str(run)]) == 0
    first = json.loads(capsys.readouterr().out)
    assert first["steps_run"] == 1 and first["steps_planned"] == 2 and not first["truncated_by_time_limit"]
    assert json.loads((run / "config.json").read_text())["resumable"] is True
    assert main([*base, "--resume", str(run)]) == 0  # the dataset folder comes from last.pt
    second = json.loads(capsys.readouterr().out)
    assert second["steps_run"] == 2 and second["data"] == str(ws / "q")
    # the stop is not an evaluation point (quick: eval_every 20), so the history is that of a 2-step run
    assert [h["step"] for h in json.loads((run / "history.json").read_text())] == [0, 2]
    assert _siblings(run) == []


@pytest.mark.parametrize("field", ["lambda_pred", "lambda_sig", "lambda_dec", "lambda_slow", "lambda_phys",
                                   "lambda_regime"])
def test_a_negative_loss_weight_is_refused_by_name(field):
    from pcntf_warp._src.wm.config import TrainConfig

    with pytest.raises(Exception, match=field):
        TrainConfig(**{field: -0.1}).validate()
