"""Bad inputs of ``pcntf train field`` and ``pcntf eval field``: each ends in one clear line, exit 2, and nothing
written (see ``tests/badinput.py``).
"""

from __future__ import annotations

import pytest
import torch

from badinput import SCENES, Case, run_case

ROOMS = str(SCENES / "rooms_0.usda")


def _checkpoint(folder, *, digest=None, edit=None, scene=ROOMS):
    from pcntf_warp._src.scenes.loader import load_scene
    from pcntf_warp.fields import FieldConfig, GeoSpeed, TimeField, save_field, scene_box, scene_hash

    grid = load_scene(scene).grid
    folder.mkdir(parents=True, exist_ok=True)
    path = save_field(folder / "field.pt", TimeField(FieldConfig.quick("fourier"), *scene_box(grid)),
                      speed=GeoSpeed(footprint_radius=0.25), scene_digest=digest or scene_hash(grid),
                      meta={"scene": scene, "train_s": 1.0})
    if edit is not None:
        p = torch.load(path, weights_only=True)
        edit(p)
        torch.save(p, path)


def _foreign_folder(f):
    (f / "notafield").mkdir()
    (f / "notafield" / "keep.txt").write_text("mine")


def _existing_field(f):
    _checkpoint(f / "tf")


def _nan(p):
    k = next(iter(k for k in p["state_dict"] if k.endswith("weight")))
    p["state_dict"][k] = p["state_dict"][k] * float("nan")


def _shape(p):
    k = next(iter(k for k in p["state_dict"] if k.endswith("weight")))
    p["state_dict"][k] = torch.zeros(2, 2)


CASES = [
    # train field
    Case("train-missing-scene", ("train", "field", "{tmp}/nope.usda", "--out", "{tmp}/tf"), ("nope.usda",),
         untouched=("{tmp}/tf",)),
    Case("train-steps-zero", ("train", "field", ROOMS, "--out", "{tmp}/tf", "--steps", "0"), ("--steps",),
         untouched=("{tmp}/tf",)),
    Case("train-steps-text", ("train", "field", ROOMS, "--out", "{tmp}/tf", "--steps", "many"), ("--steps",),
         untouched=("{tmp}/tf",)),
    Case("train-seed-negative", ("train", "field", ROOMS, "--out", "{tmp}/tf", "--seed", "-1"), ("--seed",),
         untouched=("{tmp}/tf",)),
    Case("train-bad-device", ("train", "field", ROOMS, "--out", "{tmp}/tf", "--device", "gpu"), ("--device",),
         untouched=("{tmp}/tf",)),
    Case("train-bad-speed", ("train", "field", ROOMS, "--out", "{tmp}/tf", "--speed", "unit"), ("--speed",),
         untouched=("{tmp}/tf",)),
    Case("train-bad-threads", ("train", "field", ROOMS, "--out", "{tmp}/tf", "--threads", "0"), ("--threads",),
         untouched=("{tmp}/tf",)),
    Case("train-no-out", ("train", "field", ROOMS), ("--out",)),
    Case("train-regime-without-eff", ("train", "field", ROOMS, "--out", "{tmp}/tf", "--payload", "20"),
         ("--payload", "--speed eff"), untouched=("{tmp}/tf",)),
    Case("train-negative-payload", ("train", "field", ROOMS, "--out", "{tmp}/tf", "--speed", "eff", "--payload",
                                    "-5"), ("--payload",), untouched=("{tmp}/tf",)),
    Case("train-zero-friction", ("train", "field", ROOMS, "--out", "{tmp}/tf", "--speed", "eff",
                                 "--friction-scale", "0"), ("--friction-scale",), untouched=("{tmp}/tf",)),
    Case("train-bad-map", ("train", "field", ROOMS, "--out", "{tmp}/tf", "--map", "partial"), ("--map",),
         untouched=("{tmp}/tf",)),
    Case("train-bad-encoding", ("train", "field", ROOMS, "--out", "{tmp}/tf", "--encoding", "wavelets"),
         ("--encoding",), untouched=("{tmp}/tf",)),
    Case("train-online-landmarks", ("train", "field", ROOMS, "--out", "{tmp}/tf", "--map", "online", "--encoding",
                                    "landmarks"), ("--encoding landmarks", "--map known"), untouched=("{tmp}/tf",)),
    Case("train-zero-landmarks", ("train", "field", ROOMS, "--out", "{tmp}/tf", "--landmarks", "0"), ("--landmarks",),
         untouched=("{tmp}/tf",)),
    Case("train-bad-landmark-interp", ("train", "field", ROOMS, "--out", "{tmp}/tf", "--landmark-interp", "cubic"),
         ("--landmark-interp", "cubic"), untouched=("{tmp}/tf",)),
    Case("train-fourier-landmark-interp", ("train", "field", ROOMS, "--out", "{tmp}/tf", "--encoding", "fourier",
                                           "--landmark-interp", "bicubic"), ("--landmark-interp", "landmarks encoding"),
         untouched=("{tmp}/tf",)),
    Case("train-bad-data-loss", ("train", "field", ROOMS, "--out", "{tmp}/tf", "--data-loss", "huber"),
         ("--data-loss", "huber"), untouched=("{tmp}/tf",)),
    Case("train-fourier-landmarks", ("train", "field", ROOMS, "--out", "{tmp}/tf", "--encoding", "fourier",
                                     "--landmarks", "16"), ("--landmarks", "landmarks encoding"),
         untouched=("{tmp}/tf",)),
    Case("train-zero-tour", ("train", "field", ROOMS, "--out", "{tmp}/tf", "--map", "online", "--tour-spots", "0"),
         ("--tour-spots",), untouched=("{tmp}/tf",)),
    Case("train-zero-cycle-steps", ("train", "field", ROOMS, "--out", "{tmp}/tf", "--cycle-steps", "-3"),
         ("--cycle-steps",), untouched=("{tmp}/tf",)),
    Case("train-existing-no-force", ("train", "field", ROOMS, "--out", "{fixtures}/tf"), ("{fixtures}/tf", "--force"),
         untouched=("{fixtures}/tf",), setup=_existing_field),
    Case("train-foreign-folder-force", ("train", "field", ROOMS, "--out", "{fixtures}/notafield", "--force"),
         ("notafield", "field.pt"), untouched=("{fixtures}/notafield",), setup=_foreign_folder),
    Case("train-out-is-file", ("train", "field", ROOMS, "--out", "{fixtures}/file.txt"), ("file.txt", "not a folder"),
         untouched=("{fixtures}/file.txt",), setup=lambda f: (f / "file.txt").write_text("x")),
    # eval field
    Case("eval-missing-folder", ("eval", "field", "{tmp}/nofolder"), ("nofolder", "does not exist")),
    Case("eval-no-checkpoint", ("eval", "field", "{fixtures}/empty"), ("empty", "field.pt"),
         untouched=("{fixtures}/empty",), setup=lambda f: (f / "empty").mkdir()),
    Case("eval-corrupted", ("eval", "field", "{fixtures}/bad"), ("bad/field.pt", "cannot be read"),
         untouched=("{fixtures}/bad",),
         setup=lambda f: ((f / "bad").mkdir(), (f / "bad" / "field.pt").write_bytes(b"\x00" * 512))),
    Case("eval-other-scene", ("eval", "field", "{fixtures}/other"), ("other/field.pt", "another scene"),
         untouched=("{fixtures}/other",), setup=lambda f: _checkpoint(f / "other", digest="0" * 64)),
    Case("eval-nan-weights", ("eval", "field", "{fixtures}/nan"), ("nan/field.pt", "non-finite"),
         untouched=("{fixtures}/nan",), setup=lambda f: _checkpoint(f / "nan", edit=_nan)),
    Case("eval-wrong-shape", ("eval", "field", "{fixtures}/shape"), ("shape/field.pt", "has shape"),
         untouched=("{fixtures}/shape",), setup=lambda f: _checkpoint(f / "shape", edit=_shape)),
    Case("eval-missing-scene", ("eval", "field", "{fixtures}/ok", "--scene", "{tmp}/gone.usda"), ("gone.usda",),
         untouched=("{fixtures}/ok",), setup=lambda f: _checkpoint(f / "ok")),
    Case("eval-bad-device", ("eval", "field", "{tmp}", "--device", "cuda:x"), ("--device",)),
]


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.id)
def test_bad_input(case, tmp_path, capsys):
    run_case(case, tmp_path, capsys)


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a CUDA device")
def test_absent_cuda_device(tmp_path, capsys):
    run_case(Case("train-absent-cuda", ("train", "field", ROOMS, "--out", "{tmp}/tf", "--device", "cuda:0"),
                  ("cuda:0", "not available"), untouched=("{tmp}/tf",)), tmp_path, capsys)
