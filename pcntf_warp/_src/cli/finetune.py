"""``pcntf train finetune``: end-to-end fine-tuning of ELWM, its physics decoders and the time fields through the
differentiable simulator (:mod:`pcntf_warp._src.finetune.train`)."""

from __future__ import annotations

from .args import add_force, positive_int, seed

MARKERS = ("finetune.json",)


def register_train(ts) -> None:
    from ..finetune.train import DEFAULT_FINETUNE, DEFAULT_SCENES

    p = ts.add_parser(
        "finetune", help="fine-tune ELWM, the physics decoders and the time fields end to end",
        description="Drive closed-loop PC-NTF episodes on training-suite scenes with a soft (softmin) candidate "
        "selection and a masked projection, executed by the Warp simulator through its adjoint kernels, and "
        "back-propagate the time-to-go at the reached state plus the elapsed time, a clearance penalty, the "
        "consistency of ELWM's predictions with the simulation (motion, energy flows, consequence heads) and the "
        "field's Eikonal loss into ELWM, its physics decoders and the scenes' time fields, one optimisation step "
        "per segment of --cycles cycles (truncated back-propagation through time). Writes elwm/checkpoint.pt, "
        "physics/elwm_physics.pt, fields/*.pt (each recording what it was fine-tuned from), finetune.json and "
        "losses.png to --out, built aside and swapped in at the end; `pcntf eval nav --methods pcntf-ft` reads "
        "them. Work is bounded by --steps, never by the clock.")
    p.add_argument("--elwm", default="runs/elwm", help="ELWM training folder or checkpoint (default runs/elwm)")
    p.add_argument("--physics", default="runs/physics",
                   help="folder with elwm_physics.pt (default runs/physics)")
    p.add_argument("--fields", default="runs/fields",
                   help="cache of per-scene time fields (default runs/fields, as `pcntf eval nav`; a scene without "
                   "one there uses the shipped checkpoints/fields or is trained and cached)")
    p.add_argument("--scenes", default=",".join(DEFAULT_SCENES),
                   help="comma-separated training-suite scenes (default: " + ",".join(DEFAULT_SCENES) + ")")
    p.add_argument("--out", default=DEFAULT_FINETUNE, help=f"output folder (default {DEFAULT_FINETUNE})")
    p.add_argument("--steps", type=positive_int, default=None, help="optimisation steps (default 120; 3 with "
                   "--quick)")
    p.add_argument("--robots", type=positive_int, default=None, help="episodes per batch (default 4)")
    p.add_argument("--seed", type=seed, default=0, help="episode seed, an integer in [0, 2**32)")
    p.add_argument("--quick", action="store_true", help="a few steps on two robots with small fields (tests)")
    p.add_argument("--threads", type=positive_int, default=2, help="torch threads (default 2)")
    add_force(p)
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=run)


def run(args) -> int:
    import sys
    from dataclasses import replace
    from pathlib import Path

    import torch

    from ..errors import ArgumentError
    from ..finetune.closed_loop import LOSS_KEYS
    from ..finetune.train import FinetuneConfig, finetune, save_finetuned, scene_fields
    from ..io import atomic_folder, claim_folder
    from ..planning.evaluate import load_world_models
    from ..scenes.loader import load_scene
    from ..wm.checkpoint import resolve_checkpoint
    from . import emit

    claim_folder(args.out, args.force, "fine-tuning folder", MARKERS)  # before any work
    paths = [s.strip() for s in args.scenes.split(",") if s.strip()]
    if not paths:
        raise ArgumentError("--scenes: give at least one scene file")
    config = FinetuneConfig.quick(seed=args.seed) if args.quick else FinetuneConfig(seed=args.seed)
    if args.steps is not None:
        config = replace(config, steps=args.steps)
    if args.robots is not None:
        config = replace(config, robots=args.robots)
    torch.set_num_threads(args.threads)
    scenes = [load_scene(p) for p in paths]
    models = load_world_models({"elwm"}, args.elwm, None, args.physics)  # the checks of `pcntf eval nav`
    model, decoders = models.elwm, models.decoders["elwm"]

    def log(msg):
        print(msg, file=sys.stderr)

    fields, field_sources = scene_fields(scenes, Path(args.fields), args.quick, log=log)
    sources = {"elwm": str(resolve_checkpoint(args.elwm)), "physics": str(Path(args.physics) / "elwm_physics.pt"),
               "fields": field_sources, "scenes": paths}
    from tqdm import tqdm

    with tqdm(total=config.steps, desc="finetune", unit="step", disable=args.json, file=sys.stderr) as bar:
        result = finetune(model, decoders, scenes, fields, config, progress=bar.update)
    with atomic_folder(args.out, args.force, "fine-tuning folder", MARKERS) as tmp:
        summary = save_finetuned(Path(tmp), result, scenes, sources, config)
    out = Path(args.out)
    first, last = result.history[0], result.history[-1]
    brief = {"out": str(out), "steps": summary["steps"], "seconds": summary["seconds"],
             "first": {k: first[k] for k in (*LOSS_KEYS, "total")},
             "last": {k: last[k] for k in (*LOSS_KEYS, "total")},
             "sources": sources, "figure": str(out / "losses.png")}
    emit(brief, args.json, lambda r: [f"fine-tuned {r['steps']} steps in {r['seconds']:.0f} s -> {r['out']}",
                                      f"first step losses: {r['first']}", f"last step losses: {r['last']}",
                                      f"figure: {r['figure']}"])
    return 0
