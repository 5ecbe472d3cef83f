"""Fit the physics decoders (``s_eff``, ``dT_WM``, ``rho``) on frozen ELWM and generic latents and compare them.

Run: ``.venv/bin/python train/train_physics_decoders.py --elwm runs/bench_wm/elwm_seed0
--generic runs/bench_wm/generic_seed0 [--data data/wm] [--out runs/physics] [--steps N] [--speed-head mlp|envelope]
[--rolling-reads-latent] [--force]``

Success looks like: ``OUT/physics.json`` holds, for each world model and each evaluated split (``val``, the three
extrapolation splits, ``heldout_scene``), the ``s_eff`` error against the simulator's envelope ``s*`` (MAE,
median relative error), the consequence heads' errors, and the decoded against the true mean speed per payload
and per friction scale; ``OUT/<model>_physics.pt`` the decoders (state_dict + configuration).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from pcntf_warp.data import DEFAULT_DATA, load_manifest, load_split
from pcntf_warp.errors import PcntfError
from pcntf_warp.wm import (
    SPEED_HEADS,
    EnvelopeConstants,
    PhysicsDecoderConfig,
    SceneSpeeds,
    claim_output,
    evaluate_physics_decoders,
    load_checkpoint,
    save_physics_decoders,
    train_physics_decoders,
    window_latents,
    write_json,
)

SPLITS = ("val", "extrap_actuation", "extrap_payload", "extrap_ground", "heldout_scene")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--elwm", required=True, help="ELWM training folder or checkpoint")
    parser.add_argument("--generic", required=True, help="generic-WM training folder or checkpoint")
    parser.add_argument("--data", default=DEFAULT_DATA, help="dataset folder (default data/wm)")
    parser.add_argument("--out", default="runs/physics", help="output folder (default runs/physics)")
    parser.add_argument("--steps", type=int, default=2000, help="decoder training steps (default 2000)")
    parser.add_argument("--speed-head", choices=SPEED_HEADS, default="envelope",
                        help="s_eff head: the simulator's envelope on estimated ground and actuation (envelope, "
                             "default) or one network (mlp, the default before 2026-12-24)")
    parser.add_argument("--rolling-reads-latent", action="store_true",
                        help="envelope head: the rolling coefficient reads the latent context M too (as before "
                             "2026-12-24; README, 'The rolling coefficient from the map')")
    parser.add_argument("--force", action="store_true", help="replace existing outputs")
    args = parser.parse_args(argv)
    out = Path(args.out)
    if args.rolling_reads_latent and args.speed_head != "envelope":
        parser.error("--rolling-reads-latent applies to --speed-head envelope only")
    try:
        claim_output(out / "physics.json", args.force, "results file")
        torch.set_num_threads(2)
        manifest = load_manifest(args.data)
        speeds = SceneSpeeds(args.data, manifest)
        windows = {s: load_split(args.data, s, history=8, horizon=8, stride=8) for s in ("train", *SPLITS)}
        results = {}
        cfg = PhysicsDecoderConfig(steps=args.steps, speed_head=args.speed_head,
                                   rolling_reads_latent=args.rolling_reads_latent)
        robot = speeds.robot() if args.speed_head == "envelope" else speeds.scenes[0].robot
        for name, folder in (("elwm", args.elwm), ("generic", args.generic)):
            model = load_checkpoint(folder, expect=name, label=f"--{name}")
            lat = {s: window_latents(model, w) for s, w in windows.items()}
            envelope = EnvelopeConstants.for_model(model, robot) if args.speed_head == "envelope" else None
            dec = train_physics_decoders(lat["train"], speeds, float(robot.max_speed), cfg, envelope)
            out.mkdir(parents=True, exist_ok=True)
            save_physics_decoders(out / f"{name}_physics.pt", dec, str(folder))
            results[name] = {s: evaluate_physics_decoders(dec, lat[s], speeds) for s in SPLITS}
            print(name, json.dumps({s: {k: round(v, 4) for k, v in r.items() if isinstance(v, float)}
                                    for s, r in results[name].items()}), flush=True)
    except PcntfError as exc:
        print(f"train_physics_decoders: error: {exc}", file=sys.stderr)
        return 2
    write_json(out / "physics.json", results)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
