"""Bad inputs of ``pcntf eval nav``: each ends in one clear line, exit 2, and nothing written (see
``tests/badinput.py``)."""

from __future__ import annotations

import pytest

from badinput import SCENES, Case, elwm_and_wrong_decoders, run_case, untrained_elwm

ROOMS = str(SCENES / "rooms_0.usda")


def _not_a_checkpoint(f):
    untrained_elwm(f)
    (f / "junk").mkdir()
    (f / "junk" / "elwm_physics.pt").write_text("not torch")


def _decoders_of_other_meta(f):
    """An untrained ELWM and envelope decoders of its sizes built for another model's meta statistics."""
    from dataclasses import replace

    from pcntf_warp._src.scenes.robot import RobotSpec
    from pcntf_warp._src.wm.physics import N_MATERIAL_CLASSES
    from pcntf_warp.wm import (
        EnvelopeConstants,
        PhysicsDecoderConfig,
        PhysicsDecoders,
        build_model,
        save_checkpoint,
        save_physics_decoders,
    )

    model = build_model("elwm")
    save_checkpoint(f / "elwm" / "checkpoint.pt", model)
    c = EnvelopeConstants.for_model(model, RobotSpec())
    other = replace(c, meta_mean=(c.meta_mean[0] + 5.0, *c.meta_mean[1:]))
    dec = PhysicsDecoders(model.cfg.slow_dim + model.cfg.meta_dim, model.cfg.d_z, N_MATERIAL_CLASSES, 1.0,
                          PhysicsDecoderConfig(speed_head="envelope"), other)
    save_physics_decoders(f / "phys" / "elwm_physics.pt", dec, "elsewhere")


def _existing_results(f):
    (f / "out").mkdir()
    (f / "out" / "nav.json").write_text("{}")


BASE = ("eval", "nav", "--scene", ROOMS, "--out", "{tmp}/out")
CASES = [
    Case("no-scene", ("eval", "nav", "--out", "{tmp}/out"), ("--suite", "--scene")),
    Case("missing-scene", ("eval", "nav", "--scene", "{tmp}/gone.usda", "--methods", "oracle", "--out",
                           "{tmp}/out"), ("gone.usda",), untouched=("{tmp}/out/nav.json",)),
    Case("bad-suite", ("eval", "nav", "--suite", "mars"), ("--suite", "mars")),
    Case("zero-episodes", (*BASE, "--episodes", "0"), ("--episodes",)),
    Case("unknown-method", (*BASE, "--methods", "antf,teleport"), ("--methods", "teleport")),
    Case("repeated-method", (*BASE, "--methods", "antf,antf"), ("methods repeat",)),
    Case("negative-payload", (*BASE, "--payload", "-3"), ("--payload",)),
    Case("zero-friction", (*BASE, "--friction-scale", "0"), ("--friction-scale",)),
    Case("unknown-map", (*BASE, "--map", "sketch"), ("--map", "sketch")),
    Case("zero-field-landmarks", (*BASE, "--field-landmarks", "0"), ("--field-landmarks",)),
    Case("unknown-field-interp", (*BASE, "--field-interp", "cubic"), ("--field-interp", "cubic")),
    Case("negative-resolve-change", (*BASE, "--resolve-change", "-0.1"), ("--resolve-change",)),
    Case("negative-heading-weight", (*BASE, "--heading-weight", "-1"), ("--heading-weight",)),
    Case("nan-heading-weight", (*BASE, "--heading-weight", "nan"), ("--heading-weight",)),
    Case("negative-ground-margin", (*BASE, "--ground-margin", "-0.1"), ("--ground-margin",)),
    Case("nan-ground-margin", (*BASE, "--ground-margin", "nan"), ("--ground-margin",)),
    Case("nan-resolve-change", (*BASE, "--resolve-change", "nan"), ("--resolve-change",)),
    Case("negative-field-conditions", (*BASE, "--field-conditions", "-1"), ("--field-conditions",)),
    Case("field-conditions-online", (*BASE, "--field-conditions", "3", "--map", "online"),
         ("--field-conditions 3", "--map online")),
    Case("no-steps-without-re-solve", (*BASE, "--methods", "pcntf-noresolve", "--condition-steps", "0"),
         ("condition_steps=0", "pcntf-noresolve")),
    Case("fractional-condition-steps", (*BASE, "--condition-steps", "2.5"), ("--condition-steps",)),
    Case("field-steps-with-quick", (*BASE, "--quick", "--field-steps", "50"), ("--field-steps", "--quick"),
         untouched=("{tmp}/out",)),
    Case("missing-elwm", (*BASE, "--methods", "pcntf", "--elwm", "{tmp}/none"), ("--elwm", "none"),
         untouched=("{tmp}/out/nav.json",)),
    Case("missing-physics", (*BASE, "--methods", "pcntf", "--elwm", "{fixtures}/elwm", "--physics", "{tmp}/np"),
         ("--physics", "np/elwm_physics.pt"), untouched=("{tmp}/out/nav.json",), setup=untrained_elwm),
    Case("foreign-physics", (*BASE, "--methods", "pcntf", "--elwm", "{fixtures}/elwm", "--physics",
                             "{fixtures}/junk"), ("--physics", "junk/elwm_physics.pt"),
         untouched=("{tmp}/out/nav.json",), setup=_not_a_checkpoint),
    Case("mismatched-physics", (*BASE, "--methods", "pcntf-grid", "--elwm", "{fixtures}/elwm", "--physics",
                                "{fixtures}/phys"), ("--physics", "reads contexts of 5"),
         untouched=("{tmp}/out/nav.json",), setup=elwm_and_wrong_decoders),
    Case("physics-of-other-meta", (*BASE, "--methods", "pcntf", "--elwm", "{fixtures}/elwm", "--physics",
                                   "{fixtures}/phys"), ("--physics", "phys/elwm_physics.pt", "meta statistics"),
         untouched=("{tmp}/out/nav.json",), setup=_decoders_of_other_meta),
    Case("generic-as-elwm", (*BASE, "--methods", "mpc", "--generic", "{fixtures}/elwm"), ("--generic",),
         untouched=("{tmp}/out/nav.json",), setup=untrained_elwm),
    Case("existing-results", (*BASE, "--methods", "oracle", "--out", "{fixtures}/out"), ("nav.json", "--force"),
         untouched=("{fixtures}/out/nav.json",), setup=_existing_results),
]


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.id)
def test_bad_input(case, tmp_path, capsys):
    run_case(case, tmp_path, capsys)
