"""Bad input on the scene, eikonal and demo commands, one row per case (see ``tests/badinput.py`` for the standard:
one line naming what was wrong, a non-zero exit, nothing half written). Grow the table with every new option."""

from __future__ import annotations

from pathlib import Path

import pytest

from badinput import Case, run_case

ROOMS = "{scenes}/rooms_0.usda"
GOAL = ("--goal", "1.12", "3.82")


def _a_file(fixtures: Path) -> None:
    (fixtures / "afile").write_text("not a folder\n")


def _existing_scene(fixtures: Path) -> None:
    (fixtures / "existing.usda").write_text("#usda 1.0\n")


def _broken_scene(fixtures: Path) -> None:
    (fixtures / "empty.usda").write_text("")


CASES = [
    # scene generate / import-rosmap
    Case("gen_seed_neg", ("scene", "generate", "--suite", "rooms", "--seed", "-1", "--out", "{tmp}/s.usda"),
         ("--seed", "[0, 2**32)"), untouched=("{tmp}/s.usda",)),
    Case("gen_seed_text", ("scene", "generate", "--suite", "rooms", "--seed", "x", "--out", "{tmp}/s.usda"),
         ("--seed", "integer")),
    Case("gen_eps_neg", ("scene", "generate", "--suite", "rooms", "--episodes", "-3", "--out", "{tmp}/s.usda"),
         ("--episodes", ">= 0"), untouched=("{tmp}/s.usda",)),
    Case("gen_eps_huge", ("scene", "generate", "--suite", "rooms", "--episodes", "100000", "--out", "{tmp}/s.usda"),
         ("episodes must lie in [0, 1000]",), untouched=("{tmp}/s.usda",)),
    Case("gen_ext_txt", ("scene", "generate", "--suite", "rooms", "--out", "{tmp}/scene.txt"),
         ("--out", "scene.txt", ".usda"), untouched=("{tmp}/scene.txt",)),
    Case("gen_overwrite", ("scene", "generate", "--suite", "heldout", "--out", "{fixtures}/existing.usda"),
         ("existing.usda", "exists", "--force"), untouched=("{fixtures}/existing.usda",), setup=_existing_scene),
    Case("gen_suite_unknown", ("scene", "generate", "--suite", "moon", "--out", "{tmp}/s.usda"), ("--suite",)),
    Case("ros_overwrite", ("scene", "import-rosmap", "{fixtures}/nomap.yaml", "--out", "{fixtures}/existing.usda"),
         ("existing.usda", "--force"), untouched=("{fixtures}/existing.usda",), setup=_existing_scene),
    Case("ros_out_txt", ("scene", "import-rosmap", "{fixtures}/nomap.yaml", "--out", "{tmp}/x.txt"),
         ("--out", "x.txt"), untouched=("{tmp}/x.txt",)),
    Case("ros_eps_neg", ("scene", "import-rosmap", "{fixtures}/nomap.yaml", "--episodes", "-1", "--out",
                         "{tmp}/x.usda"), ("--episodes",)),
    Case("ros_seed_neg", ("scene", "import-rosmap", "{fixtures}/nomap.yaml", "--seed", "-2", "--out",
                          "{tmp}/x.usda"), ("--seed",)),
    Case("ros_missing_yaml", ("scene", "import-rosmap", "{fixtures}/nomap.yaml", "--out", "{tmp}/x.usda"),
         ("nomap.yaml",), untouched=("{tmp}/x.usda",)),
    # scene info / render
    Case("info_missing", ("scene", "info", "{tmp}/missing.usda"), ("missing.usda", "does not exist")),
    Case("info_empty", ("scene", "info", "{fixtures}/empty.usda"), ("empty.usda",), setup=_broken_scene),
    Case("info_res0", ("scene", "info", ROOMS, "--resolution", "0"), ("--resolution", "> 0")),
    Case("info_res_nan", ("scene", "info", ROOMS, "--resolution", "nan"), ("--resolution", "finite")),
    Case("render_jpg", ("scene", "render", ROOMS, "--out", "{tmp}/r.jpg"), ("--out", "r.jpg", ".png"),
         untouched=("{tmp}/r.jpg",)),
    Case("render_noext", ("scene", "render", ROOMS, "--out", "{tmp}/rnoext"), ("--out", ".png"),
         untouched=("{tmp}/rnoext",)),
    Case("render_parent_is_file", ("scene", "render", ROOMS, "--out", "{fixtures}/afile/r.png"), ("afile",),
         setup=_a_file),
    # eikonal
    Case("eik_goal_in_obs", ("eikonal", ROOMS, "--goal", "3.459", "0.0", "--out", "{tmp}/T.npy"), ("goal",),
         untouched=("{tmp}/T.npy",)),
    Case("eik_goal_outside", ("eikonal", ROOMS, "--goal", "100", "100", "--out", "{tmp}/T.npy"), ("goal",),
         untouched=("{tmp}/T.npy",)),
    Case("eik_goal_nan", ("eikonal", ROOMS, "--goal", "nan", "1", "--out", "{tmp}/T.npy"), ("goal",),
         untouched=("{tmp}/T.npy",)),
    Case("eik_goal_text", ("eikonal", ROOMS, "--goal", "one", "3.82", "--out", "{tmp}/T.npy"), ("--goal",)),
    Case("eik_query_odd", ("eikonal", ROOMS, *GOAL, "--out", "{tmp}/T.npy", "--query", "1", "2", "3"),
         ("--query", "pairs"), untouched=("{tmp}/T.npy",)),
    Case("eik_query_text", ("eikonal", ROOMS, *GOAL, "--out", "{tmp}/T.npy", "--query", "1", "abc"), ("--query",)),
    Case("eik_out_txt", ("eikonal", ROOMS, *GOAL, "--out", "{tmp}/T.txt"), ("--out", ".npy"),
         untouched=("{tmp}/T.txt",)),
    Case("eik_out_isdir", ("eikonal", ROOMS, *GOAL, "--out", "{fixtures}/dir.npy"), ("dir.npy",),
         setup=lambda f: (f / "dir.npy").mkdir(exist_ok=True)),
    Case("eik_out_parent_is_file", ("eikonal", ROOMS, *GOAL, "--out", "{fixtures}/afile/T.npy"), ("afile",),
         setup=_a_file),
    Case("eik_png_unwritable_leaves_no_npy", ("eikonal", ROOMS, *GOAL, "--out", "{tmp}/T.npy", "--png",
                                              "{fixtures}/afile/T.png"), ("afile",),
         untouched=("{tmp}/T.npy",), setup=_a_file),
    Case("eik_png_jpg", ("eikonal", ROOMS, *GOAL, "--out", "{tmp}/T.npy", "--png", "{tmp}/T.jpg"), ("--png",)),
    Case("eik_res0", ("eikonal", ROOMS, *GOAL, "--out", "{tmp}/T.npy", "--resolution", "0"), ("--resolution",)),
    Case("eik_resneg", ("eikonal", ROOMS, *GOAL, "--out", "{tmp}/T.npy", "--resolution", "-0.1"),
         ("--resolution",)),
    Case("eik_threads0", ("eikonal", ROOMS, *GOAL, "--out", "{tmp}/T.npy", "--threads", "0"), ("--threads",)),
    Case("eik_dev_tpu", ("eikonal", ROOMS, *GOAL, "--out", "{tmp}/T.npy", "--device", "tpu"), ("--device", "tpu")),
    Case("eik_dev_neg", ("eikonal", ROOMS, *GOAL, "--out", "{tmp}/T.npy", "--device", "cuda:-1"),
         ("--device", "cuda:-1")),
    Case("eik_dev_cuda7", ("eikonal", ROOMS, *GOAL, "--out", "{tmp}/T.npy", "--device", "cuda:7"),
         ("cuda:7", "not available"), untouched=("{tmp}/T.npy",)),
    Case("eik_speed_unknown", ("eikonal", ROOMS, *GOAL, "--out", "{tmp}/T.npy", "--speed", "fast"), ("--speed",)),
    # demo
    Case("demo_dev_cuda7", ("demo", "--out", "{tmp}/demo", "--device", "cuda:7", "--steps", "5"),
         ("cuda:7", "not available"), untouched=("{tmp}/demo",)),
    Case("demo_dev_neg", ("demo", "--out", "{tmp}/demo", "--device", "cuda:-1"), ("--device",),
         untouched=("{tmp}/demo",)),
    Case("demo_steps0", ("demo", "--out", "{tmp}/demo", "--steps", "0"), ("--steps", ">= 1"),
         untouched=("{tmp}/demo",)),
    Case("demo_stepsneg", ("demo", "--out", "{tmp}/demo", "--steps", "-4"), ("--steps",), untouched=("{tmp}/demo",)),
    Case("demo_seed_neg", ("demo", "--out", "{tmp}/demo", "--seed", "-1"), ("--seed",), untouched=("{tmp}/demo",)),
    Case("demo_scene_broken", ("demo", "--scene", "{fixtures}/empty.usda", "--out", "{tmp}/demo", "--steps", "5"),
         ("empty.usda",), setup=_broken_scene),
    # bench planner
    Case("bplan_cands0", ("bench", "planner", "--candidates", "0", "--out", "{tmp}/b.json"), ("--candidates", ">= 1"),
         untouched=("{tmp}/b.json",)),
    Case("bplan_robots0", ("bench", "planner", "--robots", "0"), ("--robots", ">= 1")),
    Case("bplan_repeats0", ("bench", "planner", "--repeats", "0"), ("--repeats", ">= 1")),
    Case("bplan_threads0", ("bench", "planner", "--threads", "0"), ("--threads", ">= 1")),
    Case("bplan_elwm_missing", ("bench", "planner", "--elwm", "{tmp}/none.pt", "--out", "{tmp}/b.json"),
         ("--elwm", "none.pt"), untouched=("{tmp}/b.json",)),
    Case("bplan_elwm_broken", ("bench", "planner", "--elwm", "{fixtures}/empty.usda"), ("--elwm", "empty.usda"),
         setup=_broken_scene),
    # bench field
    Case("bfield_points0", ("bench", "field", "--points", "0", "--out", "{tmp}/b.json"), ("--points", ">= 1"),
         untouched=("{tmp}/b.json",)),
    Case("bfield_repeats0", ("bench", "field", "--repeats", "0"), ("--repeats", ">= 1")),
    Case("bfield_threads0", ("bench", "field", "--threads", "0"), ("--threads", ">= 1")),
    Case("bfield_missing", ("bench", "field", "--field", "{tmp}/none.pt", "--out", "{tmp}/b.json"), ("none.pt",),
         untouched=("{tmp}/b.json",)),
    Case("bfield_broken", ("bench", "field", "--field", "{fixtures}/empty.usda"), ("empty.usda", "cannot be read"),
         setup=_broken_scene),
]


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.id)
def test_bad_input_gives_one_clear_line(case, tmp_path, capsys):
    run_case(case, tmp_path, capsys)


def test_the_table_has_no_duplicate_ids():
    ids = [c.id for c in CASES]
    assert len(ids) == len(set(ids))


def test_force_replaces_an_existing_scene_atomically(tmp_path, capsys):
    from pcntf_warp.cli import main

    out = tmp_path / "s.usda"
    out.write_text("#usda 1.0\n")
    assert main(["scene", "generate", "--suite", "heldout", "--seed", "1", "--out", str(out), "--force"]) == 0
    assert "heldout" in out.read_text() and not list(tmp_path.glob(".s.usda.*"))


def test_an_unexpected_error_is_one_line_with_a_debug_hint(monkeypatch, capsys):
    from pcntf_warp._src.cli import scene as scene_cli
    from pcntf_warp.cli import main

    def boom(args):
        raise RuntimeError("something deep broke\nsecond line")

    monkeypatch.setattr(scene_cli, "_info", boom)
    assert main(["scene", "info", "x.usda"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["pcntf scene: internal error: RuntimeError: something deep broke (rerun with --debug for the "
                   "traceback)"]
    with pytest.raises(RuntimeError):
        main(["scene", "info", "x.usda", "--debug"])


def test_ctrl_c_is_one_line_and_exit_130(monkeypatch, capsys):
    from pcntf_warp._src.cli import scene as scene_cli
    from pcntf_warp.cli import main

    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(scene_cli, "_info", interrupted)
    assert main(["scene", "info", "x.usda"]) == 130
    assert capsys.readouterr().err.strip().splitlines() == ["pcntf scene: interrupted; partial outputs were removed"]
