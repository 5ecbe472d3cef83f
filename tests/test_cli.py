"""The ``pcntf`` command line: scenes, demo, and --help on every command."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from pcntf_warp.cli import build_parser, main

REAL_MAP = Path(__file__).resolve().parents[2] / "shared" / "maps" / "lse_arena.yaml"


def run_json(capsys, *argv):
    assert main([*argv, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_help_everywhere(capsys):
    parser = build_parser()
    commands = [[]]
    actions = [a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction"]
    for name, sub in actions[0].choices.items():
        commands.append([name])
        for a in sub._actions:
            if a.__class__.__name__ == "_SubParsersAction":
                commands.extend([name, child] for child in a.choices)
    for argv in commands:
        with pytest.raises(SystemExit) as exit_info:
            main([*argv, "--help"])
        assert exit_info.value.code == 0
        assert "usage: pcntf" in capsys.readouterr().out


def test_scene_generate_info_render(tmp_path, capsys):
    out = tmp_path / "rooms.usda"
    info = run_json(capsys, "scene", "generate", "--suite", "rooms", "--seed", "2", "--episodes", "3", "--out",
                    str(out))
    assert out.exists() and len(info["episodes"]) == 3
    info2 = run_json(capsys, "scene", "info", str(out))
    assert info2["obstacle_count"] == info["obstacle_count"] > 4
    assert 0 < info2["free_fraction"] < 1 and info2["robot"]["mass"] == 20.0
    assert {"origin", "resolution", "shape", "axis_order"} <= set(info2["grid"])
    assert main(["scene", "info", str(out)]) == 0
    assert "free" in capsys.readouterr().out
    png = tmp_path / "rooms.png"
    assert main(["scene", "render", str(out), "--out", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.skipif(not REAL_MAP.exists(), reason="the shared real map is not present")
def test_scene_import_rosmap(tmp_path, capsys):
    out = tmp_path / "arena.usda"
    info = run_json(capsys, "scene", "import-rosmap", str(REAL_MAP), "--out", str(out), "--episodes", "2")
    assert info["size_m"] == pytest.approx([4.0, 3.0]) and info["resolution_m"] == pytest.approx(0.05)
    assert len(info["episodes"]) == 2


def test_bad_input_is_a_clear_error_not_a_traceback(tmp_path, capsys):
    assert main(["scene", "info", str(tmp_path / "missing.usda")]) == 2
    err = capsys.readouterr().err
    assert "pcntf scene: error:" in err and "missing.usda" in err and "does not exist" in err
    bad_yaml = tmp_path / "m.yaml"
    bad_yaml.write_text("resolution: 0.05\norigin: [0, 0, 0]\noccupied_thresh: 0.65\nfree_thresh: 0.2\n")
    assert main(["scene", "import-rosmap", str(bad_yaml), "--out", str(tmp_path / "x.usda")]) == 2
    assert "required key 'image'" in capsys.readouterr().err
    assert not (tmp_path / "x.usda").exists()


def test_demo_writes_png_usd_and_json(tmp_path, capsys):
    from pxr import Usd

    summary = run_json(capsys, "demo", "--mode", "tracking", "--out", str(tmp_path), "--steps", "12")
    assert summary["rollouts"] == 18
    assert all(r["planned_path_length"] > 2.0 for r in summary["results"])
    assert summary["max_energy_residual"] < 1e-5
    assert summary["min_clearance_m"] > 0.25 - 2e-3
    travelled = {(r["episode"], r["payload_mass"], r["friction_scale"]): r["distance_travelled"]
                 for r in summary["results"]}
    assert len(set(round(v, 3) for v in travelled.values())) > 6  # physics changes the outcome
    for key in ("png", "usd", "json"):
        assert Path(summary["outputs"][key]).exists()
    stage = Usd.Stage.Open(summary["outputs"]["usd"])
    assert stage.GetPrimAtPath("/World/Obstacles").IsValid()  # the scene comes in through the sublayer
    robots = [p for p in stage.GetPrimAtPath("/World/Rollouts").GetChildren() if p.GetName().startswith("ep_")
              and not p.GetName().endswith("_path")]
    assert len(robots) == 18
    assert robots[0].GetAttribute("xformOp:translate").GetNumTimeSamples() == 13


def test_demo_shows_that_physics_changes_how_a_geometric_plan_executes(tmp_path):
    """The default demo: on the grass short cut the loaded robots arrive later or not at all; on slippery ground the
    wet corner costs time; the nominal robot arrives everywhere."""
    from pcntf_warp._src.demo import DemoConfig, run_demo

    summary = run_demo(tmp_path, DemoConfig())
    t = {(r["episode"], r["payload_mass"], r["friction_scale"]): r["time_to_goal"] for r in summary["results"]}
    never = float("inf")
    t = {k: never if v is None else v for k, v in t.items()}
    assert all(t[(ep, 0.0, 1.0)] < never for ep in ("ep_000", "ep_001", "ep_002"))
    assert t[("ep_000", 0.0, 1.0)] < t[("ep_000", 15.0, 1.0)] < t[("ep_000", 35.0, 1.0)]
    assert t[("ep_001", 0.0, 0.4)] > t[("ep_001", 0.0, 1.0)]
    assert summary["min_clearance_m"] > 0.25 - 2e-3


def test_train_and_eval_world_models_quick(tmp_path, capsys):
    """`pcntf data generate`, `pcntf train wm` for both models and `pcntf eval wm` compose end to end."""
    data = tmp_path / "data"
    assert main(["data", "generate", "--out", str(data), "--quick", "--json"]) == 0
    manifest = json.loads(capsys.readouterr().out)
    assert manifest["episodes"]["train"] == 40
    for model in ("elwm", "generic"):
        summary = run_json(capsys, "train", "wm", "--model", model, "--quick", "--data", str(data), "--out",
                           str(tmp_path / model), "--steps", "20")
        assert summary["params"] > 1000
        assert (tmp_path / model / "checkpoint.pt").exists() and (tmp_path / model / "loss_curves.png").exists()
    results = run_json(capsys, "eval", "wm", "--elwm", str(tmp_path / "elwm"), "--generic", str(tmp_path / "generic"),
                       "--data", str(data))
    assert set(results) == {"val", "extrap_actuation", "extrap_payload", "extrap_ground", "extrap", "heldout_scene"}
    assert results["extrap"]["elwm"]["windows"] == sum(results[s]["elwm"]["windows"] for s in
                                                       ("extrap_actuation", "extrap_payload", "extrap_ground"))
    for split in results.values():
        assert set(split) == {"elwm", "generic", "simulator", "random_init"}
        assert split["simulator"]["nrmse_0p8s"] < 0.25 * split["elwm"]["nrmse_0p8s"]  # the ceiling
        for key in ("nrmse_0p8s", "nrmse_3p2s", "pose_error", "twist_error", "action_intervention", "params"):
            assert key in split["elwm"] and f"{key}_sd" in split["elwm"]
        assert split["elwm"]["energy_residual"] < 1e-6
        assert split["elwm"]["dissipation_nonneg_fraction"] == 1.0
        assert abs(split["elwm"]["params"] - split["generic"]["params"]) <= 0.1 * split["elwm"]["params"]
    bare = run_json(capsys, "eval", "wm", "--elwm", str(tmp_path / "elwm"), "--generic", str(tmp_path / "generic"),
                    "--data", str(data), "--splits", "val", "--no-simulator")
    assert set(bare) == {"val"} and set(bare["val"]) == {"elwm", "generic", "random_init"}


def test_nav_demo_runs_pcntf_on_the_shipped_checkpoints(tmp_path, capsys):
    """`pcntf demo` (navigation, the main job) on the shipped ELWM, decoders and field: every method drives the
    same three episodes; the outputs exist and the USD animation opens with the scene under it. Capped at 15 control
    steps to stay quick; the full run is `make demo`."""
    import torch
    from pxr import Usd

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        summary = run_json(capsys, "demo", "--out", str(tmp_path), "--max-steps", "15")
        assert torch.get_num_threads() == 2  # the demo runs on one thread, and gives the caller's count back
    finally:
        torch.set_num_threads(before)
    assert summary["episodes"] == 3
    assert set(summary["methods"]) == {"antf", "pcntf", "antf-grid", "pcntf-grid", "oracle"}
    assert summary["field_seconds"] < 30  # the shipped field was found, not retrained
    for m in summary["methods"].values():
        assert 0.0 <= m["success_rate"] <= 1.0 and len(m["per_episode"]) == 3
    for key in ("trajectories", "fields", "usd", "json"):
        assert Path(summary["outputs"][key]).exists()
    stage = Usd.Stage.Open(summary["outputs"]["usd"])
    assert stage.GetPrimAtPath("/World/Obstacles").IsValid()
