"""``pcntf eval wm``: the world-model benchmark tables on the dataset's splits."""

from __future__ import annotations

from .args import add_force, device, seed


def register(sub) -> None:
    from ..wm.benchmark import BENCH_SPLITS

    p = sub.add_parser("eval", help="evaluate models", description="Evaluate the project's models.")
    es = p.add_subparsers(dest="eval_command", metavar="MODEL", required=True)
    w = es.add_parser("wm", help="world models against the floor and ceiling rows on every split",
                      description="Evaluate trained ELWM and generic checkpoints (several folders each: seeds), the "
                      "reference MLPs (--mlp: proprioception only, the floor; --oracle: given the true regime, the "
                      "ceiling), the Warp simulator under the true regime (the ceiling that extrapolates; "
                      "--no-simulator leaves it out) and a randomly initialised ELWM on the splits val, "
                      "extrap_actuation, extrap_payload, extrap_ground, extrap (the three together) and "
                      "heldout_scene: NRMSE at 0.8 s and 3.2 s (a "
                      "32-step open-loop rollout), pose and twist errors, intervention ratios, latent MSE, energy "
                      "residual, dissipation sign, physical energy errors, slow-latent drift and probes, params; "
                      "mean and sd over seeds. Checkpoints are verified (readable, content hash, kind, shapes, "
                      "finite weights) and shards checked against the manifest before anything is evaluated; each "
                      "model's results say whether its training was cut by --max-minutes (truncated_by_time_limit).")
    w.add_argument("--elwm", nargs="+", required=True, metavar="DIR", help="ELWM training folders or checkpoints")
    w.add_argument("--generic", nargs="+", required=True, metavar="DIR",
                   help="generic-WM training folders or checkpoints")
    w.add_argument("--mlp", nargs="+", default=(), metavar="DIR", help="proprioception-only reference MLP folders "
                   "(written by `pcntf bench wm`)")
    w.add_argument("--oracle", nargs="+", default=(), metavar="DIR", help="oracle reference MLP folders")
    w.add_argument("--no-simulator", action="store_true",
                   help="leave out the simulator row (the Warp simulator under the true regime; needs the dataset's "
                        "scenes/)")
    w.add_argument("--splits", default=",".join(BENCH_SPLITS),
                   help=f"comma-separated splits (default: {','.join(BENCH_SPLITS)})")
    w.add_argument("--data", default=None, help="dataset folder (default data/wm)")
    w.add_argument("--seed", type=seed, default=0,
                   help="seed of the random-init reference and of the permutations, an integer in [0, 2**32)")
    w.add_argument("--device", type=device, default="cpu", help="torch device, cpu or cuda:N")
    w.add_argument("--out", default=None, help="also write the JSON results to this file")
    add_force(w)
    w.add_argument("--json", action="store_true", help="print {split: {model: {metric: value}}} as JSON")
    w.set_defaults(func=run)

    from .field import register_eval as register_field
    from .nav import register_eval as register_nav

    register_field(es)
    register_nav(es)


def run(args) -> int:
    import json
    import sys

    from ..data.paths import DEFAULT_DATA
    from ..errors import ArgumentError
    from ..io import _json_default, claim_output, write_json
    from ..wm.benchmark import BENCH_SPLITS, benchmark_targets, discrimination, evaluate_from_dirs, format_tables

    splits = [s.strip() for s in args.splits.split(",") if s.strip()]
    bad = [s for s in splits if s not in BENCH_SPLITS]
    if bad or not splits:
        raise ArgumentError(f"--splits: unknown split(s) {bad or splits!r}; choose from {','.join(BENCH_SPLITS)}")
    if args.out:
        claim_output(args.out, args.force, "results file")
    folders = {"elwm": args.elwm, "generic": args.generic, "mlp": list(args.mlp), "oracle": list(args.oracle)}
    results = evaluate_from_dirs(folders, args.data or DEFAULT_DATA, splits=splits, device=args.device,
                                 seed=args.seed, simulator=not args.no_simulator)
    for name in ("elwm", "generic"):
        m = next(iter(results.values()), {}).get(name, {})
        if m.get("truncated_by_time_limit"):
            print(f"pcntf eval: note: a {name} model ({' '.join(folders[name])}) was cut by its training time limit "
                  f"after {m.get('trained_steps')} steps (truncated_by_time_limit); its metrics are not those of a "
                  "full run", file=sys.stderr)
    if args.out:
        write_json(args.out, {"results": results, "discrimination": discrimination(results),
                              "targets": benchmark_targets(results)})
    if args.json:
        print(json.dumps(results, indent=2, default=_json_default))
    else:
        print(format_tables(results))
        print("discrimination:", json.dumps(discrimination(results), indent=2))
        print("targets:", json.dumps(benchmark_targets(results), indent=2))
    return 0
