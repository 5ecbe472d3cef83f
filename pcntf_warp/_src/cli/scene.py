"""``pcntf scene``: generate, import, inspect and draw USD scenes."""

from __future__ import annotations

from .args import add_force, nonnegative_int, output_file, positive_float, seed

USD_OUT = output_file(".usda", ".usd", ".usdc")


def register(sub) -> None:
    p = sub.add_parser("scene", help="generate, import, inspect and render USD scenes",
                       description="Author and inspect the USD test worlds (see README: USD scene convention).")
    ss = p.add_subparsers(dest="scene_command", metavar="ACTION", required=True)

    g = ss.add_parser("generate", help="write a procedural scene of a suite as USD",
                      description="Write scene SEED of a procedural suite as a USD file.")
    g.add_argument("--suite", required=True, choices=["rooms", "heldout", "terrain"])
    g.add_argument("--seed", type=seed, default=0)
    g.add_argument("--episodes", type=nonnegative_int, default=8, help="navigation queries to sample (default 8)")
    g.add_argument("--out", type=USD_OUT, required=True, help="output .usda/.usd path")
    g.add_argument("--json", action="store_true", help="print the scene summary as JSON")
    add_force(g)
    g.set_defaults(func=_generate)

    m = ss.add_parser("import-rosmap", help="convert a ROS map_server map (YAML + image) to USD",
                      description="Convert a ROS map_server occupancy map to a USD scene; unknown cells stay unknown.")
    m.add_argument("map", help="map YAML file")
    m.add_argument("--out", type=USD_OUT, required=True, help="output .usda/.usd path")
    m.add_argument("--ground", default="tile", help="ground material of the free space (default tile)")
    m.add_argument("--episodes", type=nonnegative_int, default=0, help="navigation queries to sample (default 0)")
    m.add_argument("--seed", type=seed, default=0, help="seed of the episode sampler")
    m.add_argument("--json", action="store_true", help="print the scene summary as JSON")
    add_force(m)
    m.set_defaults(func=_import_rosmap)

    i = ss.add_parser("info", help="summarise a scene", description="Summarise a USD scene as loaded by pcntf.")
    i.add_argument("scene", help="USD scene file")
    i.add_argument("--resolution", type=positive_float, default=None,
                   help="raster cell size [m] (default: the scene's)")
    i.add_argument("--json", action="store_true", help="machine-readable output")
    i.set_defaults(func=_info)

    r = ss.add_parser("render", help="draw a scene top-down as PNG", description="Draw a USD scene top-down as PNG.")
    r.add_argument("scene", help="USD scene file")
    r.add_argument("--out", type=output_file(".png"), required=True, help="output PNG path")
    r.add_argument("--resolution", type=positive_float, default=None,
                   help="raster cell size [m] (default: the scene's)")
    r.set_defaults(func=_render)


def _summarise(path: str, as_json: bool) -> None:
    from ..scenes.info import info_lines, scene_info
    from ..scenes.loader import load_scene
    from . import emit

    emit(scene_info(load_scene(path)), as_json, info_lines)


def _generate(args) -> int:
    from ..io import claim_output
    from ..scenes.authoring import write_scene
    from ..scenes.suites import generate

    claim_output(args.out, args.force, "scene")
    write_scene(generate(args.suite, args.seed, episodes=args.episodes), args.out)
    _summarise(args.out, args.json)
    return 0


def _import_rosmap(args) -> int:
    from ..io import claim_output
    from ..scenes.authoring import write_scene
    from ..scenes.rosmap import map_to_description, read_rosmap

    claim_output(args.out, args.force, "scene")
    desc = map_to_description(read_rosmap(args.map), ground=args.ground, episodes=args.episodes, seed=args.seed)
    write_scene(desc, args.out)
    _summarise(args.out, args.json)
    return 0


def _info(args) -> int:
    from ..scenes.info import info_lines, scene_info
    from ..scenes.loader import load_scene
    from . import emit

    emit(scene_info(load_scene(args.scene, resolution=args.resolution)), args.json, info_lines)
    return 0


def _render(args) -> int:
    from ..scenes.loader import load_scene
    from ..scenes.render import render_scene_png

    render_scene_png(load_scene(args.scene, resolution=args.resolution), args.out)
    print(f"wrote {args.out}")
    return 0
