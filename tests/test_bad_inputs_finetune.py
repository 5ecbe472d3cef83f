"""Bad inputs of ``pcntf train finetune`` and of ``pcntf eval nav --methods pcntf-ft``: each ends in one clear line,
exit 2, and nothing written (see ``tests/badinput.py``)."""

from __future__ import annotations

import pytest

from badinput import SCENES, Case, elwm_and_wrong_decoders, run_case, untrained_elwm

TERRAIN = str(SCENES / "terrain_0.usda")


def _generic(f):
    from pcntf_warp.wm import build_model, save_checkpoint

    save_checkpoint(f / "generic" / "checkpoint.pt", build_model("generic"))


def _existing_output(f):
    (f / "ft").mkdir()
    (f / "ft" / "finetune.json").write_text("{}")


def _foreign_folder(f):
    (f / "notes").mkdir()
    (f / "notes" / "todo.txt").write_text("keep me\n")


BASE = ("train", "finetune", "--scenes", TERRAIN, "--out", "{tmp}/ft")
CASES = [
    Case("missing-elwm", (*BASE, "--elwm", "{tmp}/none"), ("--elwm", "none"), untouched=("{tmp}/ft",)),
    Case("generic-as-elwm", (*BASE, "--elwm", "{fixtures}/generic"), ("--elwm",), untouched=("{tmp}/ft",),
         setup=_generic),
    Case("missing-physics", (*BASE, "--elwm", "{fixtures}/elwm", "--physics", "{tmp}/np"),
         ("--physics", "np/elwm_physics.pt"), untouched=("{tmp}/ft",), setup=untrained_elwm),
    Case("mismatched-physics", (*BASE, "--elwm", "{fixtures}/elwm", "--physics", "{fixtures}/phys"),
         ("--physics", "reads contexts of 5"), untouched=("{tmp}/ft",), setup=elwm_and_wrong_decoders),
    Case("missing-scene", ("train", "finetune", "--scenes", "{tmp}/gone.usda", "--elwm", "{fixtures}/elwm",
                           "--out", "{tmp}/ft"), ("gone.usda",), untouched=("{tmp}/ft",), setup=untrained_elwm),
    Case("no-scenes", ("train", "finetune", "--scenes", ",", "--out", "{tmp}/ft"), ("--scenes",),
         untouched=("{tmp}/ft",)),
    Case("zero-steps", (*BASE, "--steps", "0"), ("--steps",)),
    Case("zero-robots", (*BASE, "--robots", "0"), ("--robots",)),
    Case("negative-seed", (*BASE, "--seed", "-1"), ("--seed",)),
    Case("zero-threads", (*BASE, "--threads", "0"), ("--threads",)),
    Case("existing-output", (*BASE[:-1], "{fixtures}/ft"), ("ft", "--force"), untouched=("{fixtures}/ft",),
         setup=_existing_output),
    Case("foreign-folder-forced", (*BASE[:-1], "{fixtures}/notes", "--force"), ("notes", "finetune.json"),
         untouched=("{fixtures}/notes",), setup=_foreign_folder),
    Case("nav-missing-finetuned", ("eval", "nav", "--scene", TERRAIN, "--methods", "pcntf-ft", "--finetuned",
                                   "{tmp}/noft", "--out", "{tmp}/out"), ("--finetuned", "noft"),
         untouched=("{tmp}/out/nav.json",)),
]


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.id)
def test_bad_input(case, tmp_path, capsys):
    run_case(case, tmp_path, capsys)


def test_finetune_config_refuses_what_it_cannot_run():
    from pcntf_warp.errors import ArgumentError
    from pcntf_warp.finetune import FinetuneConfig, SoftPlanConfig

    for kw, names in ((dict(steps=0), "steps"), (dict(cycles=0), "cycles"), (dict(temperature=(0.5, 0.0)),
                                                                               "temperature"),
                      (dict(temperature=(float("nan"), 0.1)), "temperature"), (dict(lr_field=-1.0), "lr_field"),
                      (dict(max_grad_norm=float("inf")), "max_grad_norm")):
        with pytest.raises(ArgumentError, match=names):
            FinetuneConfig(**kw)
    for kw, names in ((dict(collision_margin=0.0), "collision_margin"), (dict(w_collision=-1.0), "w_collision"),
                      (dict(eikonal_points=0), "eikonal_points"), (dict(w_heads=-1.0), "w_heads"),
                      (dict(w_heads=float("nan")), "w_heads")):
        with pytest.raises(ArgumentError, match=names):
            SoftPlanConfig(**kw)
