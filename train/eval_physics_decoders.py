"""Evaluate physics decoders on world-model latents, crossing decoders and ELWMs (e.g. before and after fine-tuning).

Run: ``.venv/bin/python train/eval_physics_decoders.py --pair before runs/elwm runs/physics/elwm_physics.pt
--pair after runs/finetune/elwm runs/finetune/physics/elwm_physics.pt [--cross] [--splits val] [--data data/wm]``

Success looks like: one JSON line per (decoders, latents) combination with the ``s_eff`` error against the
simulator's envelope ``s*`` and the consequence heads' errors on each split; with ``--cross`` every pair's decoders
also read every other pair's latents, which tells whether fine-tuning moved the heads or their inputs.
"""

from __future__ import annotations

import argparse
import json
import sys

import torch

from pcntf_warp.data import DEFAULT_DATA, load_manifest, load_split
from pcntf_warp.errors import PcntfError
from pcntf_warp.wm import SceneSpeeds, evaluate_physics_decoders, load_checkpoint, load_physics_decoders, window_latents

KEYS = ("s_eff_mae", "s_eff_bias", "dT_mae", "tracking_mae", "slip_mae", "contact_brier")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pair", nargs=3, action="append", required=True, metavar=("NAME", "ELWM", "DECODERS"),
                        help="a name, an ELWM folder or checkpoint and its elwm_physics.pt (repeatable)")
    parser.add_argument("--cross", action="store_true", help="also every pair's decoders on every other's latents")
    parser.add_argument("--splits", default="val", help="comma-separated splits (default val)")
    parser.add_argument("--data", default=DEFAULT_DATA, help="dataset folder (default data/wm)")
    args = parser.parse_args(argv)
    try:
        torch.set_num_threads(2)
        speeds = SceneSpeeds(args.data, load_manifest(args.data))
        windows = {s: load_split(args.data, s, history=8, horizon=8, stride=8) for s in args.splits.split(",")}
        models = {name: load_checkpoint(elwm, expect="elwm", label=f"--pair {name}") for name, elwm, _ in args.pair}
        latents = {name: {s: window_latents(m, w) for s, w in windows.items()} for name, m in models.items()}
        decoders = {name: load_physics_decoders(path) for name, _, path in args.pair}
        for dec_name, dec in decoders.items():
            for lat_name, lat in latents.items():
                if lat_name != dec_name and not args.cross:
                    continue
                out = {}
                for s in windows:
                    r = evaluate_physics_decoders(dec, lat[s], speeds)
                    out[s] = {k: round(r[k], 4) for k in KEYS}
                print(json.dumps({"decoders": dec_name, "latents": lat_name, **out}), flush=True)
    except PcntfError as exc:
        print(f"eval_physics_decoders: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
