"""Golden outputs: refactors must not change what the kernels compute.

The goldens are rollouts (states, energy flows, contacts and adjoint gradients) and Eikonal solutions on a
hand-built grid (NumPy only, so that they do not depend on the rasteriser), stored in ``tests/golden/kernels.npz``,
and a tiny world-model dataset simulated end to end from the procedural suites (scenes, rasteriser, closed-loop
exploration, sensors, camera), stored in ``tests/golden/dataset.npz`` (motion arrays in full, frames as per-episode
statistics to keep the file small).
They are compared to float32 round-off (a different CPU may contract a multiply-add differently); on the build
machine they match bit for bit, which ``python tests/test_golden.py --check-bitwise`` reports. Regenerate them only
for an intended change of the physics or the solver, with ``python tests/test_golden.py --regenerate``, and say
why in the commit.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

GOLDEN = Path(__file__).resolve().parent / "golden" / "kernels.npz"


def golden_grid():
    """A 6 x 4 m room at 0.05 m: walls, a pillar, a gravel band and a wet-tile disc (analytic signed distance)."""
    from pcntf_warp._src.scenes.grid import SceneGrid

    res, nx, ny = 0.05, 120, 80
    x = (np.arange(nx) + 0.5) * res
    y = (np.arange(ny) + 0.5) * res
    X, Y = np.meshgrid(x, y)
    walls = np.minimum.reduce([X - 0.1, 6.0 - 0.1 - X, Y - 0.1, 4.0 - 0.1 - Y])
    pillar = np.hypot(X - 3.0, Y - 2.2) - 0.3
    sdf = np.minimum(walls, pillar).astype(np.float32)
    occupancy = (sdf < 0.5 * res).astype(np.int8)
    friction = np.full((ny, nx), 0.65, np.float32)
    rolling = np.full((ny, nx), 0.012, np.float32)
    gravel = (X > 1.2) & (X < 1.9)
    rolling[gravel], friction[gravel] = 0.15, 0.55
    wet = np.hypot(X - 4.6, Y - 1.0) < 0.6
    friction[wet], rolling[wet] = 0.12, 0.01
    material = (gravel * 1 + wet * 2).astype(np.int16)
    return SceneGrid((0.0, 0.0), res, occupancy, sdf, friction, rolling, material)


def compute() -> dict[str, np.ndarray]:
    import torch

    from pcntf_warp.eikonal import EikonalConfig, geometric_speed, solve_eikonal, unit_speed
    from pcntf_warp.scenes import RobotSpec
    from pcntf_warp.sim import WorldStack, initial_state, robot_params, rollout_torch, simulate

    grid = golden_grid()
    worlds = WorldStack(grid)
    rng = np.random.default_rng(2026)
    b, steps = 12, 12
    robot = RobotSpec()
    params = np.stack([robot_params(robot.with_(payload_mass=float(p), actuation_delay=float(d)), friction_scale=fs,
                                    rolling_scale=rs)
                       for p, d, fs, rs in zip(rng.uniform(0, 40, b), rng.choice([0.0, 0.05, 0.15], b),
                                               rng.uniform(0.3, 1.5, b), rng.uniform(0.5, 2.0, b))])
    commands = rng.uniform([-0.3, -2.0], [1.2, 2.0], (b, steps, 2)).astype(np.float32)
    state0 = np.stack([initial_state(x, y, psi, v, 0.0, robot) for x, y, psi, v in
                       zip(rng.uniform(0.6, 5.4, b), rng.uniform(0.6, 3.4, b), rng.uniform(-3, 3, b),
                           rng.uniform(0, 1, b))])
    state0[:, 4] += rng.uniform(-0.3, 0.3, b).astype(np.float32)
    history = rng.uniform([0.0, -1.0], [1.0, 1.0], (b, 2, 2)).astype(np.float32)
    r = simulate(worlds, 0, params, commands, prev_command=history, state0=state0)

    p, c, s0 = (torch.tensor(a, requires_grad=True) for a in (params, commands, state0))
    rt = rollout_torch(worlds, 0, p, c, torch.tensor(history), s0)
    loss = (rt.substates[:, -1, :2] ** 2).sum() + rt.substates[:, :, 2].sum() + 0.1 * rt.energy[..., 1].sum()
    loss.backward()

    out = dict(substates=r.substates, energy=r.energy, contact=r.contact, grad_params=p.grad.numpy(),
               grad_commands=c.grad.numpy(), grad_state0=s0.grad.numpy())
    for order in (1, 2):
        out[f"T_unit_order{order}"] = solve_eikonal(grid, (0.7, 0.7), unit_speed(grid),
                                                    config=EikonalConfig(order=order)).T
    out["T_geo"] = solve_eikonal(grid, (5.2, 3.3), geometric_speed(grid, robot.footprint_radius),
                                 config=EikonalConfig(order=2)).T
    return out


TINY_DATASET = dict(steps=10, train_rooms=1, train_terrain=1, heldout_scenes=1, episodes_train=3, episodes_val=2,
                    episodes_extrap=2, episodes_heldout_scene=2)


def compute_dataset(root) -> dict[str, np.ndarray]:
    from pcntf_warp.data import SPLITS, DatasetConfig, generate_dataset, load_episodes

    generate_dataset(root, DatasetConfig(**TINY_DATASET), progress=False)
    out = {}
    for split in SPLITS:
        a = load_episodes(root, split)
        for name in ("proprio", "actions", "meta", "pose", "twist", "progress", "energy", "contact", "config_id",
                     "surface_id", "scene_id", "episode_seed", "kinetic", "regime", "episode_id"):
            out[f"{split}/{name}"] = np.asarray(a[name])
        out[f"{split}/rgb_mean"] = a["rgb"].astype(np.float64).mean(axis=(1, 3, 4))
        out[f"{split}/depth_mean"] = a["depth"].astype(np.float64).mean(axis=(1, 2, 3))
    return out


def _compare(got: dict, want) -> None:
    assert set(got) == set(want.files)
    for name, value in got.items():
        ref = want[name]
        assert value.shape == ref.shape, name
        finite = np.isfinite(ref)
        assert np.array_equal(finite, np.isfinite(value)), name
        scale = np.abs(ref[finite]).max() if finite.any() else 1.0
        np.testing.assert_allclose(value[finite], ref[finite], rtol=2e-5, atol=2e-6 * scale, err_msg=name)


def test_tiny_dataset_reproduces_its_golden(tmp_path):
    _compare(compute_dataset(tmp_path / "d"), np.load(GOLDEN.parent / "dataset.npz"))


def test_kernels_reproduce_their_goldens():
    want = np.load(GOLDEN)
    assert want["contact"].max(axis=1).sum() >= 2  # the goldens cover wall contacts too
    _compare(compute(), want)


if __name__ == "__main__":
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        computed = {GOLDEN: compute(), GOLDEN.parent / "dataset.npz": compute_dataset(Path(tmp) / "d")}
    if "--regenerate" in sys.argv:
        GOLDEN.parent.mkdir(exist_ok=True)
        for path, arrays in computed.items():
            np.savez_compressed(path, **arrays)
            print(f"wrote {path}")
    elif "--check-bitwise" in sys.argv:
        differ = 0
        for path, got in computed.items():
            want = np.load(path)
            diffs = {k: int(np.sum(got[k].tobytes() != want[k].tobytes())) for k in got}
            print(path.name, diffs)
            differ += sum(diffs.values())
        sys.exit(1 if differ else 0)
    else:
        print(__doc__)
