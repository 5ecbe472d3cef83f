"""Bad scene files and maps that used to crash, hang or silently mis-read (see ``tests/badinput.py`` for the
standard: one line naming what was wrong, exit 2, nothing half written), plus the 16-bit maps that are now read
at 16 bits instead of having their unknown cells turn free."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from badinput import SCENES, Case, run_case

ROOMS = "{scenes}/rooms_0.usda"
GOAL = ("--goal", "1.12", "3.82")
YAML = ("resolution: 0.05\norigin: [0.0, 0.0, 0.0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n")


def _edit_rooms(name: str, old: str, new: str, after: str = 'def Scope "Obstacles"'):
    """A setup writing ``rooms_0.usda`` with the first ``old`` after ``after`` replaced by ``new``."""
    def setup(fixtures: Path) -> None:
        text = (SCENES / "rooms_0.usda").read_text()
        i = text.index(old, text.index(after))
        (fixtures / name).write_text(text[:i] + new + text[i + len(old):])
    return setup


def _map(name: str, pixels: np.ndarray | None = None, raw: bytes | None = None, image: str | None = None):
    """A setup writing ``<name>.yaml`` and its image (from ``pixels`` through Pillow, or the ``raw`` bytes)."""
    def setup(fixtures: Path) -> None:
        img = image or f"{name}.pgm"
        if raw is not None:
            (fixtures / img).write_bytes(raw)
        else:
            from PIL import Image

            Image.fromarray(pixels).save(fixtures / img)
        (fixtures / f"{name}.yaml").write_text(f"image: {img}\n" + YAML)
    return setup


def _noise(fixtures: Path) -> None:
    rng = np.random.default_rng(0)
    pixels = np.where(rng.random((5000, 5000)) < 0.5, 0, 254).astype(np.uint8)
    (fixtures / "noise.pgm").write_bytes(b"P5\n5000 5000\n255\n" + pixels.tobytes())
    (fixtures / "noise.yaml").write_text("image: noise.pgm\n" + YAML)


CASES = [
    # non-finite transforms and extents: rejected with pxr before Newton sees them
    Case("usd_rot_nan", ("scene", "info", "{fixtures}/rot_nan.usda"),
         ("rot_nan.usda", "/World/Obstacles/outer0_0", "xformOp:rotateXYZ", "non-finite"),
         setup=_edit_rooms("rot_nan.usda", "float3 xformOp:rotateXYZ = (0, 0, 0)",
                           "float3 xformOp:rotateXYZ = (0, 0, nan)")),
    Case("usd_scale_inf", ("scene", "info", "{fixtures}/scale_inf.usda"),
         ("scale_inf.usda", "/World/Obstacles/", "xformOp:scale", "non-finite"),
         setup=_edit_rooms("scale_inf.usda", "xformOp:scale = (7.0180535,", "xformOp:scale = (inf,")),
    Case("usd_translate_nan", ("scene", "info", "{fixtures}/tr_nan.usda"),
         ("tr_nan.usda", "/World/Terrain/ground", "xformOp:translate"),
         setup=_edit_rooms("tr_nan.usda", "xformOp:translate = (3.4590267228416582,", "xformOp:translate = (nan,",
                           after='def Scope "Terrain"')),
    Case("usd_size_nan", ("scene", "info", "{fixtures}/size_nan.usda"),
         ("size_nan.usda", "/World/Obstacles/outer0_0", "'size'", "finite"),
         setup=_edit_rooms("size_nan.usda", "double size = 1", "double size = nan")),
    Case("render_rot_nan", ("scene", "render", "{fixtures}/rot_nan.usda", "--out", "{tmp}/r.png"),
         ("rot_nan.usda", "xformOp:rotateXYZ"), untouched=("{tmp}/r.png",),
         setup=_edit_rooms("rot_nan.usda", "float3 xformOp:rotateXYZ = (0, 0, 0)",
                           "float3 xformOp:rotateXYZ = (0, 0, nan)")),
    # grids too large to build: refused by the cell-count guard, naming extent, resolution and cells
    Case("usd_wall_1e6m", ("scene", "info", "{fixtures}/huge_wall.usda"),
         ("huge_wall.usda", "1e+06", "cells", "MAX_GRID_CELLS"),
         setup=_edit_rooms("huge_wall.usda", "xformOp:scale = (7.0180535,", "xformOp:scale = (1000000,")),
    Case("info_res_tiny", ("scene", "info", ROOMS, "--resolution", "0.0005"),
         ("rooms_0.usda", "0.0005", "cells", "MAX_GRID_CELLS")),
    Case("render_res_tiny", ("scene", "render", ROOMS, "--resolution", "0.0005", "--out", "{tmp}/r.png"),
         ("rooms_0.usda", "0.0005", "MAX_GRID_CELLS"), untouched=("{tmp}/r.png",)),
    Case("eik_res_tiny", ("eikonal", ROOMS, *GOAL, "--out", "{tmp}/T.npy", "--resolution", "0.0005"),
         ("rooms_0.usda", "0.0005", "MAX_GRID_CELLS"), untouched=("{tmp}/T.npy",)),
    # maps
    Case("ros_image_too_big", ("scene", "import-rosmap", "{fixtures}/big.yaml", "--out", "{tmp}/big.usda"),
         ("big.pgm", "9000 x 9000", "MAX_GRID_CELLS"), untouched=("{tmp}/big.usda",),
         setup=_map("big", raw=b"P5\n9000 9000\n255\n" + bytes(1000))),  # the header alone is read
    Case("ros_noise_5000", ("scene", "import-rosmap", "{fixtures}/noise.yaml", "--out", "{tmp}/noise.usda"),
         ("noise.yaml", "MAX_MAP_SHAPES", "5000 x 5000"), untouched=("{tmp}/noise.usda",), setup=_noise),
    Case("ros_float_tiff", ("scene", "import-rosmap", "{fixtures}/float.yaml", "--out", "{tmp}/float.usda"),
         ("float.tif", "'F'", "not supported"), untouched=("{tmp}/float.usda",),
         setup=_map("float", np.full((8, 8), 254.0, np.float32), image="float.tif")),
]


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.id)
def test_bad_scene_input(case, tmp_path, capsys):
    run_case(case, tmp_path, capsys)


# --- 16-bit maps: read at 16 bits, thresholded against their full scale (map_server's p / maxval) -------------


def _pgm16(path: Path, values: np.ndarray, maxval: int) -> None:
    h, w = values.shape
    path.write_bytes(f"P5\n{w} {h}\n{maxval}\n".encode() + values.astype(">u2").tobytes())


def _expected(fraction_free: np.ndarray) -> np.ndarray:
    """map_server trinary on a free fraction ``p / maxval`` (occupancy ``1 - p / maxval``), rows flipped."""
    from pcntf_warp.scenes import FREE, OBSTACLE, UNKNOWN

    occ = 1.0 - fraction_free
    cells = np.full(occ.shape, UNKNOWN, np.int8)
    cells[occ > 0.65] = OBSTACLE
    cells[occ < 0.196] = FREE
    return cells[::-1]


@pytest.mark.parametrize("maxval", [65535, 1000])
def test_16_bit_pgm_keeps_unknown_cells_unknown(tmp_path, maxval):
    from pcntf_warp._src.scenes.rosmap import read_rosmap
    from pcntf_warp.scenes import UNKNOWN

    values = np.full((6, 8), round(254 / 255 * maxval))
    values[0, :] = 0
    values[2:4, 2:5] = maxval // 2  # unknown (occupancy 0.5); clipped to 8 bits it used to read as free
    values[5, 7] = maxval
    _pgm16(tmp_path / "m.pgm", values, maxval)
    (tmp_path / "m.yaml").write_text("image: m.pgm\n" + YAML)
    occ = read_rosmap(tmp_path / "m.yaml")
    np.testing.assert_array_equal(occ.cells, _expected(values / maxval))
    assert (occ.cells == UNKNOWN).sum() == 6


def test_16_bit_png_imports_cell_for_cell(tmp_path, capsys):
    from PIL import Image

    from pcntf_warp.cli import main
    from pcntf_warp.scenes import UNKNOWN, load_scene

    values = np.full((30, 40), 254 * 257, np.uint16)
    values[0, :] = values[:, 0] = values[-1, :] = values[:, -1] = 0
    values[5:9, 20:30] = 205 * 257
    Image.fromarray(values).save(tmp_path / "m.png")
    (tmp_path / "m.yaml").write_text("image: m.png\n" + YAML)
    assert main(["scene", "import-rosmap", str(tmp_path / "m.yaml"), "--out", str(tmp_path / "m.usda")]) == 0
    grid = load_scene(tmp_path / "m.usda").grid
    np.testing.assert_array_equal(grid.occupancy, _expected(values / 65535.0))
    assert (grid.occupancy == UNKNOWN).sum() == 40
