"""Output folders (``pcntf_warp._src.io.output_folder``): a run that fails before writing anything leaves no empty
folder behind, neither its output folder nor the parents made for it; what holds a partial result stays."""

from __future__ import annotations

from pathlib import Path

import pytest

from pcntf_warp._src.io import atomic_folder, atomic_path, output_folder

SCENES = Path(__file__).resolve().parents[1] / "scenes"


class Boom(Exception):
    pass


def test_a_failed_block_removes_the_folders_it_made(tmp_path):
    dest = tmp_path / "a" / "b" / "c"
    with pytest.raises(Boom), output_folder(dest) as out:
        assert out == dest and dest.is_dir()
        raise Boom
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("error", [KeyboardInterrupt, SystemExit])
def test_interrupts_clean_up_too(tmp_path, error):
    with pytest.raises(error), output_folder(tmp_path / "x" / "y"):
        raise error()
    assert list(tmp_path.iterdir()) == []


def test_folders_that_existed_or_hold_something_stay(tmp_path):
    (tmp_path / "old").mkdir()
    with pytest.raises(Boom), output_folder(tmp_path / "old" / "new"):
        raise Boom
    assert [p.name for p in tmp_path.iterdir()] == ["old"] and list((tmp_path / "old").iterdir()) == []
    with pytest.raises(Boom), output_folder(tmp_path / "p" / "q") as out:
        (out / "partial.json").write_text("{}")
        raise Boom
    assert (tmp_path / "p" / "q" / "partial.json").is_file()  # kept, and so is its parent


def test_success_keeps_the_folder(tmp_path):
    with output_folder(tmp_path / "a" / "b"):
        pass
    assert (tmp_path / "a" / "b").is_dir()


def test_failed_writers_leave_no_parent_they_made(tmp_path):
    with pytest.raises(Boom), atomic_path(tmp_path / "new" / "deep" / "x.json") as tmp:
        tmp.write_text("half")
        raise Boom
    with pytest.raises(Boom), atomic_folder(tmp_path / "other" / "run", force=False, what="run folder") as tmp:
        (tmp / "model.pt").write_text("half")
        raise Boom
    assert list(tmp_path.iterdir()) == []
    with atomic_path(tmp_path / "new" / "x.json") as tmp:
        tmp.write_text("{}")
    assert (tmp_path / "new" / "x.json").read_text() == "{}"


def test_an_interrupted_eval_nav_leaves_no_empty_out(tmp_path, monkeypatch, capsys):
    from pcntf_warp._src.planning import evaluate
    from pcntf_warp.cli import main

    def interrupted(*args, **kwargs):
        assert (tmp_path / "runs" / "nav").is_dir()  # made just before the episodes start
        raise KeyboardInterrupt

    monkeypatch.setattr(evaluate, "evaluate_nav", interrupted)
    code = main(["eval", "nav", "--scene", str(SCENES / "rooms_0.usda"), "--quick", "--methods", "oracle",
                 "--out", str(tmp_path / "runs" / "nav"), "--fields", str(tmp_path / "fields")])
    assert code == 130
    assert "interrupted" in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()


def test_an_interrupted_bench_wm_leaves_no_empty_out_and_restores_the_threads(tmp_path, monkeypatch, capsys):
    import torch

    from pcntf_warp._src.data import store
    from pcntf_warp.cli import main

    def interrupted(*args, **kwargs):
        assert (tmp_path / "runs" / "bench").is_dir() and torch.get_num_threads() == 1
        raise KeyboardInterrupt

    monkeypatch.setattr(store, "ensure_dataset", interrupted)
    before = torch.get_num_threads()
    code = main(["bench", "wm", "--quick", "--threads", "1", "--out", str(tmp_path / "runs" / "bench"),
                 "--data", str(tmp_path / "data")])
    assert code == 130 and "interrupted" in capsys.readouterr().err
    assert not (tmp_path / "runs").exists() and torch.get_num_threads() == before
