"""``pcntf data``: simulate and inspect world-model interaction datasets."""

from __future__ import annotations

from .args import add_force, add_workers, seed


def register(sub) -> None:
    p = sub.add_parser("data", help="simulate and inspect world-model datasets",
                       description="Interaction datasets: RGB-D + inertial histories with the future to predict, "
                       "split by scene, surface and robot configuration (see pcntf_warp/_src/data/store.py).")
    ds = p.add_subparsers(dest="data_command", metavar="ACTION", required=True)
    g = ds.add_parser("generate", help="simulate a dataset",
                      description="Simulate a dataset into a folder. The dataset is built in a temporary sibling "
                      "folder and swapped in only when complete; an existing dataset is replaced only with --force.")
    g.add_argument("--out", required=True, help="dataset folder (created)")
    g.add_argument("--quick", action="store_true", help="tiny dataset for smoke tests")
    g.add_argument("--seed", type=seed, default=0, help="dataset seed, an integer in [0, 2**32) (default 0)")
    add_force(g)
    add_workers(g, "simulate the episodes", "N Ray tasks per split, default the cluster's CPUs",
                "the dataset is identical for any N")
    g.add_argument("--json", action="store_true", help="print the manifest as JSON")
    g.set_defaults(func=_generate)
    i = ds.add_parser("info", help="summarise a dataset",
                      description="Summarise a dataset folder; every shard is checked against the manifest "
                      "(readable, dtypes, shapes, finite values).")
    i.add_argument("root", help="dataset folder")
    i.add_argument("--json", action="store_true", help="machine-readable output")
    i.set_defaults(func=_info)


def _generate(args) -> int:
    from dataclasses import replace

    from ..data import DatasetConfig, generate_dataset
    from . import emit

    config = DatasetConfig.quick() if args.quick else DatasetConfig()
    manifest = generate_dataset(args.out, replace(config, seed=args.seed), progress=not args.json, force=args.force,
                                workers=args.workers, ray_address=args.ray_address)
    emit(manifest, args.json, lambda m: [f"wrote {args.out}: " + ", ".join(f"{k} {v} episodes"
                                                                           for k, v in m["episodes"].items())])
    return 0


def _info(args) -> int:
    from ..data import load_manifest
    from ..data.store import load_episodes
    from . import emit

    m = load_manifest(args.root)
    stats = {}
    for split in m["episodes"]:
        a = load_episodes(args.root, split)
        stats[split] = {"episodes": int(len(a["config_id"])), "steps": int(a["actions"].shape[1]),
                        "scenes": sorted(int(s) for s in set(a["scene_id"])),
                        "configs": len(set(a["config_id"])), "surfaces": sorted(int(s) for s in set(a["surface_id"])),
                        "mean_speed_m_s": float(abs(a["twist"][..., 0]).mean()),
                        "contact_fraction": float(a["contact"].mean())}
    out = {"root": str(args.root), "scenes": m["config"]["scenes"], "splits": stats}
    emit(out, args.json, lambda o: [f"{k:15s} {v['episodes']:5d} episodes x {v['steps']} steps, scenes "
                                    f"{v['scenes']}, {v['configs']} configs, grounds {v['surfaces']}, "
                                    f"mean speed {v['mean_speed_m_s']:.2f} m/s" for k, v in o["splits"].items()])
    return 0
