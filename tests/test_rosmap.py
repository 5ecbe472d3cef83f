"""Importing ROS map_server occupancy maps (image + YAML) as USD scenes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pcntf_warp._src.errors import MapError
from pcntf_warp._src.scenes.rosmap import map_to_description, merge_rectangles, read_rosmap
from pcntf_warp.scenes import FREE, OBSTACLE, UNKNOWN, load_scene, write_scene

REAL_MAP = Path(__file__).resolve().parents[2] / "shared" / "maps" / "lse_arena.yaml"


def write_map(folder: Path, pixels: np.ndarray, **keys) -> Path:
    from PIL import Image

    Image.fromarray(pixels.astype(np.uint8)).save(folder / "m.pgm")
    meta = dict(image="m.pgm", resolution=0.1, origin=[-1.0, 2.0, 0.0], negate=0, occupied_thresh=0.65,
                free_thresh=0.196)
    meta.update(keys)
    text = "\n".join(f"{k}: {v}" for k, v in meta.items() if v is not None)
    (folder / "m.yaml").write_text(text + "\n")
    return folder / "m.yaml"


@pytest.mark.skipif(not REAL_MAP.exists(), reason="the shared real map is not present")
def test_real_map_round_trips_cell_for_cell(tmp_path):
    occ = read_rosmap(REAL_MAP)
    assert occ.cells.shape == (60, 80) and occ.resolution == pytest.approx(0.05)
    assert (occ.cells == OBSTACLE).sum() == 345
    desc = map_to_description(occ, episodes=3, seed=1)
    write_scene(desc, tmp_path / "arena.usda")
    scene = load_scene(tmp_path / "arena.usda")
    assert scene.grid.shape == occ.cells.shape
    assert scene.grid.origin == pytest.approx((0.0, 0.0))
    np.testing.assert_array_equal(scene.grid.occupancy, occ.cells)
    assert len(scene.episodes) == 3
    assert len(scene.obstacles) < 20  # occupied cells merged into rectangles


def test_unknown_cells_stay_unknown_and_rows_are_flipped(tmp_path):
    px = np.full((6, 8), 254)
    px[0, :] = 0  # top row (largest y) occupied
    px[2:4, 5:7] = 205  # unknown block
    yaml = write_map(tmp_path, px)
    occ = read_rosmap(yaml)
    assert np.all(occ.cells[-1] == OBSTACLE)  # y up: the image's top row is the last row
    assert np.all(occ.cells[2:4, 5:7] == UNKNOWN)
    desc = map_to_description(occ)
    write_scene(desc, tmp_path / "m.usda")
    grid = load_scene(tmp_path / "m.usda").grid
    np.testing.assert_array_equal(grid.occupancy, occ.cells)
    assert grid.origin == pytest.approx((-1.0, 2.0))


def test_negate_inverts_the_pixel_meaning(tmp_path):
    px = np.full((4, 4), 0)
    px[0, 0] = 255
    occ = read_rosmap(write_map(tmp_path, px, negate=1))
    assert occ.cells[-1, 0] == OBSTACLE and (occ.cells == FREE).sum() == 15


def test_merge_rectangles_covers_exactly(rng):
    mask = rng.random((30, 40)) < 0.3
    covered = np.zeros_like(mask, dtype=int)
    for x0, y0, x1, y1 in merge_rectangles(mask):
        covered[y0:y1, x0:x1] += 1
    np.testing.assert_array_equal(covered, mask.astype(int))


@pytest.mark.parametrize("keys, match", [
    (dict(resolution=None), "required key 'resolution'"),
    (dict(resolution=-0.1), "'resolution' must be > 0"),
    (dict(origin="[0, 0]"), "'origin' must be"),
    (dict(origin="[0, 0, 0.5]"), "only unrotated"),
    (dict(free_thresh=0.9), "free_thresh < occupied_thresh"),
    (dict(image="missing.pgm"), "map image does not exist"),
    (dict(mode="scale"), "only 'trinary'"),
])
def test_bad_maps_name_the_file_and_key(tmp_path, keys, match):
    yaml = write_map(tmp_path, np.full((4, 4), 254), **keys)
    with pytest.raises(MapError, match=match):
        read_rosmap(yaml)


def test_unreadable_image_and_yaml(tmp_path):
    yaml = write_map(tmp_path, np.full((4, 4), 254))
    (tmp_path / "m.pgm").write_bytes(b"garbage")
    with pytest.raises(MapError, match="unreadable map image"):
        read_rosmap(yaml)
    (tmp_path / "bad.yaml").write_text("image: [unclosed\n")
    with pytest.raises(MapError, match="not valid YAML"):
        read_rosmap(tmp_path / "bad.yaml")
    with pytest.raises(MapError, match="does not exist"):
        read_rosmap(tmp_path / "none.yaml")


def test_transparent_pixels_are_unknown_even_when_negated(tmp_path):
    from PIL import Image

    la = np.zeros((4, 4, 2), np.uint8)
    la[..., 0] = 0  # black: free when negated
    la[..., 1] = 255
    la[0, :2, 1] = 0  # two fully transparent pixels on the top row
    Image.fromarray(la, mode="LA").save(tmp_path / "m.png")
    (tmp_path / "m.yaml").write_text("image: m.png\nresolution: 0.1\norigin: [0, 0, 0]\nnegate: 1\n"
                                     "occupied_thresh: 0.65\nfree_thresh: 0.196\n")
    occ = read_rosmap(tmp_path / "m.yaml")
    assert np.all(occ.cells[-1, :2] == UNKNOWN) and (occ.cells == FREE).sum() == 14
