"""``pcntf demo``: the main job on the built-in default scene."""

from __future__ import annotations

from .args import device, positive_int, seed


def register(sub) -> None:
    p = sub.add_parser("demo", help="run the main job on the default scene (rollouts, PNG, USD, JSON)",
                       description="Build the default scene (terrain suite, seed 0), run a batch of rollouts with "
                       "different payloads and grounds, and write rollouts.png, rollouts.usda and summary.json.")
    p.add_argument("--out", default="out/demo", help="output folder (default out/demo)")
    p.add_argument("--scene", default=None, help="use this USD scene instead of generating the default one")
    p.add_argument("--seed", type=seed, default=0, help="seed of the default scene")
    p.add_argument("--steps", type=positive_int, default=120, help="control steps of 0.1 s (default 120)")
    p.add_argument("--device", type=device, default="cpu", help="Warp device: cpu or cuda:N")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..demo import DemoConfig, run_demo
    from . import emit

    summary = run_demo(args.out, DemoConfig(seed=args.seed, steps=args.steps), scene_path=args.scene,
                       device=args.device)

    def lines(s):
        out = [f"{s['rollouts']} rollouts of {s['steps']} steps on {s['scene']} in "
               f"{s['simulate_seconds'] * 1e3:.1f} ms"]
        for r in s["results"]:
            out.append(f"  {r['episode']:>8} payload {r['payload_mass']:4.0f} kg  mu x{r['friction_scale']:.1f}  "
                       f"travelled {r['distance_travelled']:5.2f} m  arrives "
                       f"{'never' if r['time_to_goal'] is None else format(r['time_to_goal'], '4.1f') + ' s':>7}  "
                       f"contacts {r['contact_steps']:3d}  "
                       f"slip loss {r['slip_dissipation']:6.1f} J  rolling loss {r['rolling_dissipation']:6.1f} J")
        out.append(f"max energy residual {s['max_energy_residual']:.2e} (relative), min clearance "
                   f"{s['min_clearance_m']:.3f} m")
        out.append("wrote " + ", ".join(s["outputs"].values()))
        return out

    emit(summary, args.json, lines)
    return 0
