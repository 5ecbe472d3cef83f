"""``pcntf bench wm``: the models trained in worker processes give the report trained serially, the longest
trainings start first, and finished folders are reused."""

from __future__ import annotations

import json

import pytest

from pcntf_warp._src.bench.wm import TrainJob, schedule
from pcntf_warp._src.data import DatasetConfig, generate_dataset
from pcntf_warp.cli import main

#: As test_bad_inputs_wm.py's: 2 windows per episode, enough for one quick-preset batch.
TINY = DatasetConfig(steps=40, train_rooms=1, train_terrain=1, heldout_scenes=1, episodes_train=16, episodes_val=4,
                     episodes_extrap=6, episodes_heldout_scene=4)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("bench_wm") / "q"
    generate_dataset(root, TINY, progress=False)
    return root


def _bench(capsys, data, out, *extra) -> dict:
    capsys.readouterr()
    code = main(["bench", "wm", "--quick", "--seeds", "2", "--steps", "2", "--reference-steps", "2", "--threads",
                 "1", "--data", str(data), "--out", str(out), *extra])
    assert code == 0
    return json.loads(capsys.readouterr().out)


def _same(a: dict, b: dict) -> bool:
    """Equal, NaN included (JSON writes it as NaN)."""
    return json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


def test_schedule_starts_the_longest_trainings_first_and_keeps_their_order():
    jobs = [TrainJob(row, kind, seed, f"{row}_{seed}") for seed in (0, 1)
            for row, kind in (("mlp", "mlp"), ("generic", "generic"), ("elwm", "elwm"), ("oracle", "oracle"),
                              ("elwm:no_slow", "elwm"))]
    assert [(j.row, j.seed) for j in schedule(jobs)] == [
        ("elwm", 0), ("elwm:no_slow", 0), ("elwm", 1), ("elwm:no_slow", 1), ("generic", 0), ("generic", 1),
        ("mlp", 0), ("oracle", 0), ("mlp", 1), ("oracle", 1)]


def test_two_workers_give_the_serial_report_and_a_rerun_reuses_every_folder(tmp_path, capsys, data):
    serial = _bench(capsys, data, tmp_path / "serial", "--workers", "1")
    parallel = _bench(capsys, data, tmp_path / "parallel", "--workers", "2")
    assert (serial["train_workers"], parallel["train_workers"]) == (1, 2)
    assert _same(parallel["results"], serial["results"])
    trained = sorted(k for k in parallel["times"] if k.startswith("train_") and k != "train_s")
    assert trained == sorted(f"train_{kind}_seed{s}_s" for kind in ("elwm", "generic", "mlp", "oracle")
                             for s in (0, 1))
    again = _bench(capsys, data, tmp_path / "parallel", "--workers", "2")
    assert _same(again["results"], serial["results"])
    assert [k for k in again["times"] if k.startswith("train_")] == ["train_s"]  # nothing trained again


def test_a_parallel_run_stopped_mid_training_leaves_no_temporaries_nor_empty_out(tmp_path, capsys, data, monkeypatch):
    """Workers ended by terminate() skip their own clean-up: the parent removes their folders' temporaries."""
    from pcntf_warp._src import parallel

    out = tmp_path / "runs" / "bench"

    def stopped(fn, jobs, *args, **kwargs):
        (out / ".elwm_seed0.abc.tmp").mkdir(parents=True)  # a training folder being written
        (out / "mlp_seed0").mkdir()
        (out / "mlp_seed0" / ".reference.pt.abc.pt").write_bytes(b"half")  # a reference MLP being saved
        raise KeyboardInterrupt

    monkeypatch.setattr(parallel, "map_items", stopped)
    code = main(["bench", "wm", "--quick", "--seeds", "1", "--workers", "2", "--data", str(data), "--out", str(out)])
    assert code == 130 and "interrupted" in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()
