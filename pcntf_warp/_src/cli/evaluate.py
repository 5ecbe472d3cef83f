"""``pcntf eval wm``: the paper's world-model tables on the held-out splits."""

from __future__ import annotations

from .args import add_force, seed


def register(sub) -> None:
    p = sub.add_parser("eval", help="evaluate models", description="Evaluate the project's models.")
    es = p.add_subparsers(dest="eval_command", metavar="MODEL", required=True)
    w = es.add_parser("wm", help="ELWM vs the generic world model on the held-out splits",
                      description="Evaluate trained ELWM and generic checkpoints (and a randomly initialised ELWM) on "
                      "the heldout_regime and heldout_scene splits: NRMSE@0.8s, pose and twist errors, action and "
                      "slow-M intervention ratios, latent MSE, energy-balance residual, dissipation sign, params. "
                      "Checkpoints are verified (readable, content hash, kind, shapes, finite weights) and shards "
                      "checked against the manifest before anything is evaluated; each model's results say whether "
                      "its training was cut by --max-minutes (truncated_by_time_limit).")
    w.add_argument("--elwm", required=True, help="ELWM training folder or checkpoint")
    w.add_argument("--generic", required=True, help="generic-WM training folder or checkpoint")
    w.add_argument("--data", default=None, help="dataset folder (default data/wm)")
    w.add_argument("--seed", type=seed, default=0,
                   help="seed of the random-init reference and of the permutations, an integer in [0, 2**32)")
    w.add_argument("--device", default="cpu", help="torch device, cpu or cuda:N")
    w.add_argument("--out", default=None, help="also write the JSON results to this file")
    add_force(w)
    w.add_argument("--json", action="store_true", help="print {split: {model: {metric: value}}} as JSON")
    w.set_defaults(func=run)

    from .field import register_eval as register_field

    register_field(es)


def run(args) -> int:
    import json
    import sys

    from ..data.paths import DEFAULT_DATA
    from ..io import _json_default, claim_output, write_json
    from ..wm.evaluate import check_targets, evaluate_from_dirs, format_tables

    if args.out:
        claim_output(args.out, args.force, "results file")
    results = evaluate_from_dirs(args.elwm, args.generic, args.data or DEFAULT_DATA, device=args.device,
                                 seed=args.seed, labels=("--elwm", "--generic"))
    for name, label in (("elwm", args.elwm), ("generic", args.generic)):
        m = next(iter(results.values()), {}).get(name, {})
        if m.get("truncated_by_time_limit"):
            print(f"pcntf eval: note: the {name} model ({label}) was cut by its training time limit after "
                  f"{m.get('trained_steps')} steps (truncated_by_time_limit); its metrics are not those of a full run",
                  file=sys.stderr)
    if args.out:
        write_json(args.out, {"results": results, "targets": check_targets(results)})
    if args.json:
        print(json.dumps(results, indent=2, default=_json_default))
    else:
        print(format_tables(results))
        print("targets:", json.dumps(check_targets(results), indent=2))
    return 0
