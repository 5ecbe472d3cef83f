"""Neural time field (pcntf_warp.fields): structure, training, gradients, checkpoints, CLI help."""

from __future__ import annotations

import argparse
import copy

import numpy as np
import pytest
import torch

from pcntf_warp._src.fields.evaluate import eval_goals, follow_paths, residual_stats
from pcntf_warp._src.fields.train import reachable_mask
from pcntf_warp.errors import ArgumentError, CheckpointError
from pcntf_warp.fields import (
    FieldConfig,
    FieldTrainConfig,
    GeoSpeed,
    TimeField,
    load_field,
    save_field,
    scene_box,
    scene_hash,
    train_field,
)

TINY_TRAIN = dict(goals=8, points_per_goal=384, pool=4096, batch=512, sup_steps=300, pinn_steps=50, pinn_batch=256,
                  grad_weight=0.0,
                  lr=5e-3)


@pytest.fixture(scope="module")
def scene(flat_scene):
    return flat_scene


@pytest.fixture(scope="module")
def speed(scene):
    return GeoSpeed.for_robot(scene.robot)


@pytest.fixture(scope="module")
def trained(scene, speed):
    torch.set_num_threads(1)
    return train_field(scene, FieldConfig.quick("landmarks"), FieldTrainConfig(**TINY_TRAIN), speed=speed)


def _model(scene, seed=0, encoding="fourier"):
    """An untrained field (a landmark field gets its scene's landmark times, so it starts from the bound);
    ``encoding="landmarks-bicubic"``: a landmark field that reads them bicubically."""
    from dataclasses import replace

    from pcntf_warp._src.fields.train import landmark_times

    encoding, _, interp = encoding.partition("-")
    config = (FieldConfig.quick(encoding) if seed == 0 else
              FieldConfig(seed=seed, width=32, embed_dim=16, fourier_features=8, landmarks=8, encoding=encoding))
    config = replace(config, landmark_interp=interp or config.landmark_interp)
    m = TimeField(config, *scene_box(scene.grid), landmark_grid=scene.grid.shape)
    if m.uses_landmarks:
        speed = GeoSpeed.for_robot(scene.robot)
        times = landmark_times(scene.grid, speed, config.landmarks, reachable_mask(scene.grid, speed), seed)
        m.set_landmarks(times, scene.grid.origin, scene.grid.resolution)
    return m


def _points(scene, n, seed):
    rng = np.random.default_rng(seed)
    lo = np.asarray(scene.grid.origin)
    return torch.as_tensor(lo + rng.uniform(0.3, 1.0, (n, 2)) * np.asarray(scene.grid.size) * 0.9,
                           dtype=torch.float32)


@pytest.mark.parametrize("encoding", ["landmarks", "landmarks-bicubic", "fourier"])
def test_symmetric_and_zero_at_goal(scene, encoding):
    m = _model(scene, encoding=encoding)
    a, b = _points(scene, 256, 1), _points(scene, 256, 2)
    with torch.no_grad():
        assert torch.equal(m(a, b), m(b, a))  # exactly, by construction
        t0 = m(a, a)
    assert torch.equal(t0, torch.zeros_like(t0))
    # tau in (0, max_speed]: T never beats the straight line at full speed
    with torch.no_grad():
        assert bool((m(a, b) >= torch.linalg.vector_norm(a - b, dim=1) / m.max_speed - 1e-6).all())
    # one goal broadcasts (embedded once) to the same values as the goal repeated per row
    with torch.no_grad():
        one = m(a, b[:1])
        assert torch.allclose(one, m(a, b[:1].expand_as(a)), rtol=1e-6, atol=1e-7)
    _, g1, none = m.time_and_grad(a, b[:1], goal_grad=False)
    assert none is None and torch.allclose(g1, m.time_and_grad(a, b[:1].expand_as(a), goal_grad=False)[1], rtol=1e-5,
                                           atol=1e-6)
    # gradients too: grad_xs T(a, b) == grad_xg T(b, a)
    _, ga, _ = m.time_and_grad(a, b)
    _, _, gb = m.time_and_grad(b, a)
    assert torch.equal(ga, gb)


@pytest.mark.parametrize("encoding", ["landmarks", "landmarks-bicubic", "fourier"])
def test_gradient_matches_finite_differences(scene, encoding):
    m = _model(scene, seed=3, encoding=encoding).double()
    a, b = _points(scene, 16, 3).double(), _points(scene, 16, 4).double()
    _, ga, gb = m.time_and_grad(a, b)
    eps = 1e-6
    with torch.no_grad():
        for k in range(2):
            e = torch.zeros(2, dtype=torch.float64)
            e[k] = eps
            fd_a = (m(a + e, b) - m(a - e, b)) / (2 * eps)
            fd_b = (m(a, b + e) - m(a, b - e)) / (2 * eps)
            assert torch.allclose(ga[:, k], fd_a, rtol=1e-5, atol=1e-7)
            assert torch.allclose(gb[:, k], fd_b, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("encoding", ["landmarks", "landmarks-bicubic", "fourier"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_planner_query_matches_autograd(scene, encoding, dtype):
    """time_and_grad(goal_grad=False) writes the reverse pass out by hand: T bit for bit, grad_xs T to rounding, on
    a field whose head is not the zero-initialised one (its reverse pass would vanish), at points inside the grid,
    beyond its edges (the landmark lookup clamps) and at the goal itself."""
    m = _model(scene, seed=5, encoding=encoding).to(dtype)
    with torch.no_grad():
        for p in m.head.parameters():
            p.copy_(0.3 * torch.randn(p.shape, generator=torch.Generator().manual_seed(p.numel()), dtype=dtype))
        m.embed[0].bias[:4] += 25.0  # a few softplus units past their threshold (20), where the slope is exactly 1
    lo, size = np.asarray(scene.grid.origin), np.asarray(scene.grid.size)
    rng = np.random.default_rng(11)
    pts = lo + rng.uniform(-0.05, 1.05, (200, 2)) * size
    pts[8:12] = pts[7] + 1e-5 * rng.standard_normal((4, 2))  # 10 um from the goal xs[7]: rho's clamp binds
    xs = torch.as_tensor(pts, dtype=dtype)
    for xg in (xs[7:8].clone(), torch.as_tensor(pts[::-1].copy(), dtype=dtype)):  # one goal (xs[7] is it), one per row
        x = xs.clone().requires_grad_(True)
        t_ref = m(x, xg)
        (g_ref,) = torch.autograd.grad(t_ref.sum(), x)
        t, g, none = m.time_and_grad(xs, xg, goal_grad=False)
        assert none is None and not t.requires_grad and not g.requires_grad
        assert torch.equal(t, t_ref.detach())
        # per point, against the gradient's norm
        def err(a, b):
            return float((torch.linalg.vector_norm(a - b, dim=1) / (torch.linalg.vector_norm(b, dim=1) + 1e-3)).max())

        if dtype == torch.float64:
            assert err(g, g_ref) < 1e-11, err(g, g_ref)
        else:  # float32 rounds the components of terms that largely cancel (16 per landmark in a bicubic read);
            # away from the goal (where float32 cannot place a point 10 um off it) both paths are that close to the
            # float64 gradient of the same field
            assert err(g, g_ref) < 2e-4, err(g, g_ref)
            far = torch.ones(len(xs), dtype=torch.bool)
            far[8:12] = False
            x64 = xs[far].double().requires_grad_(True)
            xg64 = xg.double() if len(xg) == 1 else xg[far].double()
            (g64,) = torch.autograd.grad(copy.deepcopy(m).double()(x64, xg64).sum(), x64)
            assert err(g[far].double(), g64) < 2e-4 and err(g_ref[far].double(), g64) < 2e-4
    assert torch.equal(m.time_and_grad(xs, xs[7:8], goal_grad=False)[1][7], torch.zeros(2, dtype=dtype))
    # a goal of shape [2] and a single start give the rows of the batched query
    t1, g1, _ = m.time_and_grad(xs[3:4], xs[7], goal_grad=False)
    t, g, _ = m.time_and_grad(xs, xs[7:8], goal_grad=False)
    # (a batch of one and a batch of many take other BLAS kernels: float32 rounding differs, by 3e-6 on an AMD EPYC)
    rtol = 1e-5 if dtype == torch.float32 else 1e-12
    assert torch.allclose(t1, t[3:4], rtol=rtol, atol=0) and torch.allclose(g1, g[3:4], rtol=1e-5, atol=1e-6)
    # one start towards several goals broadcasts in forward; the query then stays autograd's ([1, 2] gradient)
    x = xs[:1].clone().requires_grad_(True)
    (g_many,) = torch.autograd.grad(m(x, xs[20:25]).sum(), x)
    assert torch.equal(m.time_and_grad(xs[:1], xs[20:25], goal_grad=False)[1], g_many)
    # with create_graph the query stays autograd's, differentiable in the weights
    _, g_graph, _ = m.time_and_grad(xs[:8], xs[7:8], create_graph=True, goal_grad=False)
    assert g_graph.requires_grad and torch.allclose(g_graph, g[:8], rtol=1e-4, atol=1e-5)


def test_bench_field_reports_both_paths_and_their_agreement(tmp_path, capsys, scene, trained, speed):
    import json

    from pcntf_warp.cli import main

    path = tmp_path / "field.pt"
    save_field(path, trained.model, speed=speed, grid=scene.grid)
    threads = torch.get_num_threads()
    try:
        assert main(["bench", "field", "--field", str(path), "--points", "64", "--repeats", "1", "--json"]) == 0
    finally:
        torch.set_num_threads(threads)
    report = json.loads(capsys.readouterr().out)
    assert report["field"] == str(path) and report["points"] == 64 and report["landmarks"] == 8
    assert report["time_bit_identical"] and report["max_grad_rel_diff"] < 1e-4
    assert min(report[k] for k in ("reference_query_ms", "planner_query_ms", "forward_ms", "speedup")) > 0


def test_logsumexp_drops_only_what_the_sum_cannot_hold():
    from pcntf_warp._src.fields.model import _logsumexp

    gen = torch.Generator().manual_seed(0)
    for dtype in (torch.float32, torch.float64):
        a = -1000.0 * torch.rand(64, 32, generator=gen, dtype=dtype)  # the landmark soft min's range
        lse, soft = _logsumexp(a, softmax=True)
        assert _logsumexp(a)[1] is None and torch.equal(_logsumexp(a)[0], lse)
        assert torch.allclose(lse, torch.logsumexp(a, -1), rtol=0, atol=4 * torch.finfo(dtype).eps * 1000)
        assert torch.allclose(soft, torch.softmax(a, -1), rtol=0, atol=torch.finfo(dtype).eps)
        assert torch.allclose(soft.sum(-1), torch.ones(64, dtype=dtype))
        # and its gradient (training runs through it) is torch's
        x = a.clone().requires_grad_(True)
        w = torch.rand(64, generator=gen, dtype=dtype)
        (g,) = torch.autograd.grad((_logsumexp(x)[0] * w).sum(), x)
        (g_ref,) = torch.autograd.grad((torch.logsumexp(x, -1) * w).sum(), x)
        # (both round x - lse at |x| up to 1000, where an ulp is ~1000 eps)
        assert torch.allclose(g, g_ref, rtol=0, atol=100 * torch.finfo(dtype).eps)


def _catmull_rom_1d(t):
    """Catmull-Rom weights of the nodes -1, 0, 1, 2 at fractions ``t [N]`` (the textbook matrix form): ``[N, 4]``."""
    basis = 0.5 * torch.tensor([[0.0, 2.0, 0.0, 0.0], [-1.0, 0.0, 1.0, 0.0], [2.0, -5.0, 4.0, -1.0],
                                [-1.0, 3.0, -3.0, 1.0]], dtype=t.dtype)
    return torch.stack([torch.ones_like(t), t, t * t, t * t * t], -1) @ basis


def _direct_lookup(model, x):
    """The landmark features from the ``[K, ny, nx]`` buffer itself, written independently of the model's row table:
    bilinear or Catmull-Rom between cell centres, indices clamped to the grid."""
    g = model.landmark_times
    ny, nx = g.shape[1:]
    u = (x - model.landmark_origin) / model.landmark_resolution - 0.5
    ix = u[:, 0].floor().clamp(0, nx - 2).long()
    iy = u[:, 1].floor().clamp(0, ny - 2).long()
    tx = (u[:, 0] - ix).clamp(0, 1)
    ty = (u[:, 1] - iy).clamp(0, 1)
    v = lambda j, i: g[:, j.clamp(0, ny - 1), i.clamp(0, nx - 1)].T  # noqa: E731
    if model.config.landmark_interp == "bilinear":
        wx, wy = tx[:, None], ty[:, None]
        return ((1 - wx) * (1 - wy) * v(iy, ix) + wx * (1 - wy) * v(iy, ix + 1) + (1 - wx) * wy * v(iy + 1, ix)
                + wx * wy * v(iy + 1, ix + 1))
    wx, wy = _catmull_rom_1d(tx), _catmull_rom_1d(ty)
    return sum(wy[:, a, None] * wx[:, b, None] * v(iy + a - 1, ix + b - 1) for a in range(4) for b in range(4))


@pytest.mark.parametrize("interp", ["bicubic", "bilinear"])
def test_landmark_lookup_follows_new_landmark_times(scene, interp):
    """The row table of the landmark lookup is a cache: new times (set_landmarks, load_state_dict, a copy re-solved
    as the planner's conditioning does, a new dtype) replace it. Bilinear reads are the arithmetic from before the
    bicubic option, bit for bit; both agree with a lookup written from the buffer itself, inside the grid, in its
    border cells and beyond its edges."""
    import copy

    m = _model(scene, encoding=f"landmarks-{interp}")
    lo, size = np.asarray(scene.grid.origin), np.asarray(scene.grid.size)
    edges = lo + np.array([[-0.1, 0.5], [0.5, 1.1], [1e-3, 1e-3], [0.999, 0.5]]) * size
    x = torch.cat([_points(scene, 50, 9), torch.as_tensor(edges, dtype=torch.float32)])

    def same(a, b):
        return torch.equal(a, b) if interp == "bilinear" else torch.allclose(a, b, rtol=1e-6, atol=1e-6)

    assert same(m.landmark_features(x), _direct_lookup(m, x))
    times = 2.0 * m.landmark_times.numpy() * float(m.landmark_scale) + 0.25
    m.set_landmarks(times, scene.grid.origin, scene.grid.resolution, scale=float(m.landmark_scale))
    assert same(m.landmark_features(x), _direct_lookup(m, x))
    state = {k: v.clone() for k, v in m.state_dict().items()}
    state["landmark_times"] = torch.flip(state["landmark_times"], (1,))
    m.load_state_dict(state)
    assert same(m.landmark_features(x), _direct_lookup(m, x))
    base = m.landmark_features(x)
    tuned = copy.deepcopy(m)
    tuned.set_landmarks(0.5 * times, scene.grid.origin, scene.grid.resolution, scale=float(m.landmark_scale))
    assert same(tuned.landmark_features(x), _direct_lookup(tuned, x))
    assert not torch.equal(tuned.landmark_features(x), base) and torch.equal(m.landmark_features(x), base)
    m.double()
    assert same(m.landmark_features(x.double()), _direct_lookup(m, x.double()))


def test_set_landmarks_stores_the_times_in_the_fields_dtype(scene):
    """A float64 field keeps float64 landmark times (they were rounded to float32 on the way in); a float32 field
    stores the float32 rounding of the same normalised times."""
    m = _model(scene, encoding="landmarks")
    rng = np.random.default_rng(3)
    times = rng.uniform(0.0, 20.0, tuple(m.landmark_times.shape)) + 1e-7 * rng.random(tuple(m.landmark_times.shape))
    m.set_landmarks(times, scene.grid.origin, scene.grid.resolution, scale=7.0)
    assert torch.equal(m.landmark_times, torch.as_tensor(times / 7.0, dtype=torch.float32))
    m.double()
    m.set_landmarks(times, scene.grid.origin, scene.grid.resolution, scale=7.0)
    assert m.landmark_times.dtype == torch.float64
    np.testing.assert_array_equal(m.landmark_times.numpy(), times / 7.0)
    assert m.landmark_origin.dtype == torch.float64
    np.testing.assert_array_equal(m.landmark_origin.numpy(), np.asarray(scene.grid.origin, np.float64))


def test_bicubic_landmark_times_reproduce_a_quadratic_and_its_gradient(scene):
    """Catmull-Rom reads a quadratic sampled at the cell centres back exactly inside the grid, its value and its
    gradient, by autograd and by the planner's hand-written reverse pass alike; bilinear weights miss the gradient
    (by up to half a cell's change of it)."""
    h, (ox, oy) = scene.grid.resolution, scene.grid.origin
    ny, nx = scene.grid.shape
    cx, cy = np.meshgrid(ox + (np.arange(nx) + 0.5) * h, oy + (np.arange(ny) + 0.5) * h)
    c = np.array([0.3, -0.2, 0.5, 1.0, -0.7])

    def quad(x, y, s):
        return s * (c[0] * x * x + c[1] * x * y + c[2] * y * y + c[3] * x + c[4] * y) + 40.0

    def quad_grad(x, y, s):
        return np.stack([s * (2 * c[0] * x + c[1] * y + c[3]), s * (c[1] * x + 2 * c[2] * y + c[4])], -1)

    lo, size = np.asarray(scene.grid.origin), np.asarray(scene.grid.size)
    pts = lo + 2 * h + np.random.default_rng(4).uniform(0, 1, (64, 2)) * (size - 4 * h)  # whole stencils inside
    x = torch.as_tensor(pts)
    for interp in ("bicubic", "bilinear"):
        m = _model(scene, encoding=f"landmarks-{interp}").double()
        scales = 1.0 + 0.1 * np.arange(m.config.landmarks)
        m.set_landmarks(np.stack([quad(cx, cy, s) for s in scales]), scene.grid.origin, h, scale=1.0)
        with torch.no_grad():  # the times in float64 (set_landmarks stores float32's)
            m.landmark_times.copy_(torch.as_tensor(np.stack([quad(cx, cy, s) for s in scales])))
        f, saved = m._landmark_lookup(x)
        for k in (0, m.config.landmarks - 1):
            g_f = torch.zeros(len(x), m.config.landmarks, dtype=torch.float64)
            g_f[:, k] = 1.0
            g = m._landmark_lookup_vjp(g_f, saved).numpy()
            xr = x.clone().requires_grad_(True)
            (g_auto,) = torch.autograd.grad(m.landmark_features(xr)[:, k].sum(), xr)
            assert np.allclose(g_auto.numpy(), g, rtol=0, atol=1e-10)
            err = np.abs(g - quad_grad(pts[:, 0], pts[:, 1], scales[k])).max()
            if interp == "bicubic":
                assert np.allclose(f[:, k].numpy(), quad(pts[:, 0], pts[:, 1], scales[k]), rtol=0, atol=1e-9)
                assert err < 1e-8, err
            else:
                assert err > 1e-3, err


def test_training_lowers_the_residual(scene, speed):
    """The PINN training itself, from a field that knows nothing (no landmarks)."""
    torch.set_num_threads(1)
    res = train_field(scene, FieldConfig.quick("fourier"), FieldTrainConfig(**TINY_TRAIN), speed=speed)
    mask = reachable_mask(scene.grid, speed)
    goals = eval_goals(scene.grid, mask, 3, seed=5)
    before = residual_stats(_model(scene, encoding="fourier"), scene.grid, speed, goals, points=1500, seed=5,
                            mask=mask)
    after = residual_stats(res.model, scene.grid, speed, goals, points=1500, seed=5, mask=mask)
    assert after["residual"] < 0.75 * before["residual"], (before["residual"], after["residual"])
    assert after["time_rel_error_median"] < before["time_rel_error_median"]
    assert after["time_rel_error_median"] < 0.25
    assert res.steps_run == TINY_TRAIN["sup_steps"] + TINY_TRAIN["pinn_steps"]
    # the grid solver's own residual under the continuous speed is small
    assert after["grid_residual"] < 0.2


def test_landmark_field_starts_at_the_bound_and_training_refines_it(scene, speed, trained):
    """Untrained, a landmark field is the triangle-inequality upper bound of the solver's landmark times: its
    gradient is a landmark field's, so its residual is near the solver's, but on open ground 8 landmarks bound T
    loosely (measured: residual 0.059, median relative error 0.21); training pulls T to the solver's times
    (measured 0.065; the residual rises to 0.24 with this tiny budget)."""
    mask = reachable_mask(scene.grid, speed)
    goals = eval_goals(scene.grid, mask, 3, seed=5)
    bound = residual_stats(_model(scene, encoding="landmarks"), scene.grid, speed, goals, points=1500, seed=5,
                           mask=mask)
    after = residual_stats(trained.model, scene.grid, speed, goals, points=1500, seed=5, mask=mask)
    assert trained.model.uses_landmarks
    assert bound["residual"] < 0.1
    assert after["time_rel_error_median"] < 0.5 * bound["time_rel_error_median"]


def test_training_is_seeded(scene, speed, trained):
    again = train_field(scene, FieldConfig.quick(), FieldTrainConfig(**{**TINY_TRAIN, "sup_steps": 5,
                                                                        "pinn_steps": 2}), speed=speed)
    twice = train_field(scene, FieldConfig.quick(), FieldTrainConfig(**{**TINY_TRAIN, "sup_steps": 5,
                                                                        "pinn_steps": 2}), speed=speed)
    for (k, v), w in zip(again.model.state_dict().items(), twice.model.state_dict().values()):
        assert torch.equal(v, w), k


def test_paths_follow_the_field(scene, speed, trained):
    mask = reachable_mask(scene.grid, speed)
    starts = np.array([[0.8, 0.8], [1.0, 2.0]])
    goals = np.array([[2.5, 1.0], [4.0, 0.8]])
    reached, collided, _ = follow_paths(trained.model, scene.grid, starts, goals, max_steps=400)
    assert reached.shape == (2,) and collided.shape == (2,)
    assert not (reached & collided).any()
    assert mask.any()


def test_checkpoint_round_trip(tmp_path, scene, speed, trained):
    path = save_field(tmp_path / "field.pt", trained.model, speed=speed, grid=scene.grid, meta={"x": 1})
    model, info = load_field(path, grid=scene.grid)
    assert info["scene_hash"] == scene_hash(scene.grid) and info["meta"] == {"x": 1}
    assert info["speed_model"] == speed
    a, b = _points(scene, 64, 7), _points(scene, 64, 8)
    with torch.no_grad():
        assert torch.equal(model(a, b), trained.model(a, b))
    assert not list(tmp_path.glob(".field.pt.*"))  # atomic write leaves no temporary


def test_bad_checkpoints_are_named(tmp_path, scene, speed, trained, flat_description):
    path = save_field(tmp_path / "field.pt", trained.model, speed=speed, grid=scene.grid)
    # another scene: same layout with one more obstacle
    other = scene.grid.__class__(**{**scene.grid.__dict__, "sdf": scene.grid.sdf + np.float32(0.01)})
    with pytest.raises(CheckpointError, match="another scene"):
        load_field(path, grid=other)
    # truncated
    bad = tmp_path / "trunc.pt"
    bad.write_bytes(path.read_bytes()[:200])
    with pytest.raises(CheckpointError, match="cannot be read"):
        load_field(bad)
    (tmp_path / "junk.pt").write_bytes(b"\0" * 1000)
    with pytest.raises(CheckpointError, match="junk.pt"):
        load_field(tmp_path / "junk.pt")
    with pytest.raises(CheckpointError, match="does not exist"):
        load_field(tmp_path / "missing.pt")
    payload = torch.load(path, weights_only=True)
    key = next(k for k in payload["state_dict"] if k.endswith("weight"))
    for name, edit, match in (
        ("shape", lambda p: p["state_dict"].__setitem__(key, torch.zeros(3, 3)), "has shape"),
        ("nan", lambda p: p["state_dict"].__setitem__(key, p["state_dict"][key] * float("nan")), "non-finite"),
        ("keys", lambda p: p["state_dict"].pop(key), "missing keys"),
        ("format", lambda p: p.__setitem__("format", "other"), "not a time-field checkpoint"),
        ("config", lambda p: p["config"].__setitem__("width", -1), "invalid configuration"),
    ):
        p = torch.load(path, weights_only=True)
        edit(p)
        torch.save(p, tmp_path / f"{name}.pt")
        with pytest.raises(CheckpointError, match=match):
            load_field(tmp_path / f"{name}.pt")


def test_devices(scene):
    from pcntf_warp.errors import ArgumentError

    m = _model(scene)
    with pytest.raises(ArgumentError):
        load_field("x.pt", device="gpu")
    if not torch.cuda.is_available():
        with pytest.raises(ArgumentError, match="not available"):
            from pcntf_warp._src.fields.checkpoint import torch_device

            torch_device("cuda:0")
    else:
        m = m.to("cuda:0")
        a = _points(scene, 8, 1).to("cuda:0")
        assert torch.isfinite(m(a, a.flip(0))).all()


def _parser():
    from pcntf_warp._src.cli.field import register_eval, register_train

    parser = argparse.ArgumentParser(prog="pcntf")
    sub = parser.add_subparsers(dest="command", required=True)
    register_train(sub.add_parser("train").add_subparsers(dest="train_command", required=True))
    register_eval(sub.add_parser("eval").add_subparsers(dest="eval_command", required=True))
    return parser


@pytest.mark.parametrize("argv", [["train", "field", "--help"], ["eval", "field", "--help"]])
def test_help(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        _parser().parse_args(argv)
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "field" in out and "usage" in out


def test_cli_train_and_eval(tmp_path, flat_scene_path, capsys, monkeypatch):
    import json

    from pcntf_warp._src.fields import evaluate as ev

    monkeypatch.setattr(ev, "EVAL_POINTS", 500)
    monkeypatch.setattr(ev, "EVAL_GOALS", 2)
    out = tmp_path / "tf"
    args = _parser().parse_args(["train", "field", str(flat_scene_path), "--out", str(out), "--quick", "--steps", "30",
                                 "--json"])
    assert args.func(args) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["steps_run"] == 30 and (out / "field.pt").exists() and (out / "train.json").exists()
    args = _parser().parse_args(["eval", "field", str(out), "--json"])
    # a smaller evaluation for the test: few goals and points, few pairs
    real = ev.evaluate_field
    monkeypatch.setattr("pcntf_warp._src.fields.evaluate_field",
                        lambda *a, **k: real(*a, **{**k, "goals": 2, "points": 500, "pairs": 4}))
    assert args.func(args) == 0
    res = json.loads(capsys.readouterr().out)
    for key in ("residual", "residual_median", "grid_residual", "grid_residual_median", "time_rel_error_median",
                "path_success", "train_s", "query_ms"):
        assert key in res and np.isfinite(res[key]), key
    assert (out / "residual_map.png").stat().st_size > 0 and (out / "time_field.png").stat().st_size > 0
    assert (out / "eval.json").exists()


def test_cli_train_online_map_reports_its_cycle_budget(tmp_path, capsys):
    """``--map online``: the field is built from an empty map over an observation tour, every cycle within its
    step budget, and the folder says so."""
    import json

    out = tmp_path / "online"
    args = _parser().parse_args(["train", "field", "scenes/rooms_0.usda", "--out", str(out), "--quick", "--map",
                                 "online", "--tour-spots", "3", "--cycle-steps", "4", "--json"])
    assert args.func(args) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["map"] == "online" and s["cycles"] == 15 and s["cycle_steps_max"] == 4 and s["steps_run"] <= 60
    assert 0.1 < s["known_fraction"] < 1.0 and s["cycle_seconds_max"] > 0
    summary = json.loads((out / "train.json").read_text())
    assert summary["map"] == "online" and summary["active_config"]["steps_per_cycle"] == 4
    assert (out / "field.pt").exists()


def test_cli_train_eff_speed_records_the_regime_and_round_trips(tmp_path, capsys):
    """``--speed eff``: the field trains on the simulator's envelope of one regime; the checkpoint records it and
    loads back with the same speed model, slower under a heavy payload on slippery ground."""
    import json

    from pcntf_warp._src.fields import load_field
    from pcntf_warp._src.fields.model import EffSpeed
    from pcntf_warp.scenes import load_scene

    out = tmp_path / "eff"
    args = _parser().parse_args(["train", "field", "scenes/rooms_0.usda", "--out", str(out), "--quick", "--steps",
                                 "5", "--speed", "eff", "--payload", "40", "--friction-scale", "0.3", "--json"])
    assert args.func(args) == 0
    capsys.readouterr()
    _, info = load_field(out / "field.pt")
    speed = info["speed_model"]
    assert isinstance(speed, EffSpeed) and speed.robot["payload_mass"] == 40.0 and speed.friction_scale == 0.3
    assert json.loads((out / "train.json").read_text())["speed"]["kind"] == "eff"
    scene = load_scene("scenes/rooms_0.usda")
    light = EffSpeed.for_robot(scene.robot, 0.0)
    g = scene.grid
    free = g.free
    assert (speed.grid(g)[free] <= light.grid(g)[free] + 1e-6).all() and speed.grid(g)[free].mean() < light.grid(g)[
        free].mean()
    pts = np.argwhere(free)[:50][:, ::-1] * g.resolution + np.asarray(g.origin) + 0.5 * g.resolution
    s = speed.at(g, pts)
    assert (s > 0).all() and (s <= speed.max_speed).all()


def test_fill_unreached_keeps_reached_cells_and_fills_the_rest_from_them():
    from pcntf_warp._src.fields.train import fill_unreached

    T = np.add.outer(np.arange(6.0), np.arange(8.0))  # T = row + column
    T[2:4, 3:6] = np.inf  # an obstacle
    T[0, 0] = np.nan
    filled = fill_unreached(T)
    known = np.isfinite(T)
    assert np.isfinite(filled).all() and np.array_equal(filled[known], T[known])
    # a cell next to known ones is the mean of its known 4-neighbours; the obstacle stays inside their range
    assert filled[0, 0] == 1.0 and filled[2, 3] == (T[1, 3] + T[2, 2]) / 2
    assert T[known].min() <= filled[2:4, 3:6].min() and filled[2:4, 3:6].max() <= T[known].max()
    with pytest.raises(ArgumentError, match="without any reached cell"):
        fill_unreached(np.full((3, 3), np.inf))


@pytest.mark.parametrize("make, message", [
    (lambda: TimeField(FieldConfig.quick("landmarks"), (0.0, 0.0), 1.0), "needs the scene grid"),
    (lambda: TimeField(FieldConfig.quick("landmarks"), (0.0, 0.0), 1.0, landmark_grid=(4, 4)).set_landmarks(
        np.full((8, 4, 4), np.inf), (0.0, 0.0), 0.1), "finite"),
    (lambda: TimeField(FieldConfig.quick("landmarks"), (0.0, 0.0), 1.0, landmark_grid=(4, 4)).set_landmarks(
        np.ones((8, 5, 4)), (0.0, 0.0), 0.1), "shape"),
    (lambda: TimeField(FieldConfig.quick("fourier"), (0.0, 0.0), 1.0).set_landmarks(np.ones((8, 4, 4)), (0, 0), 0.1),
     "has no landmark times"),
    (lambda: TimeField(FieldConfig.quick("landmarks"), (0.0, 0.0), 1.0, landmark_grid=(4, 4)).set_landmarks(
        np.ones((8, 4, 4)), (0.0, 0.0), 0.1, scale=0.0), "landmark time scale must be a finite number > 0"),
    (lambda: TimeField(FieldConfig.quick("landmarks"), (0.0, 0.0), 1.0, landmark_grid=(4, 4)).landmark_sources(
        np.ones((5, 4), bool)), r"passable mask of shape \(4, 4\)"),
    (lambda: TimeField(FieldConfig.quick("landmarks"), (0.0, 0.0), 1.0, landmark_grid=(4, 4)).landmark_sources(
        np.zeros((4, 4), bool)), "with a passable cell"),
    (lambda: TimeField(FieldConfig.quick("fourier"), (0.0, 0.0), 1.0).landmark_sources(np.ones((4, 4), bool)),
     "has no landmarks"),
    (lambda: FieldConfig(landmarks=0), "landmarks"),
    (lambda: FieldConfig(landmark_sharpness=float("nan")), "landmark_sharpness"),
    (lambda: FieldConfig(encoding="wavelets"), "encoding"),
])
def test_bad_landmark_arguments_are_named(make, message):
    with pytest.raises(ArgumentError, match=message):
        make()


def test_landmark_sources_are_the_cells_the_landmarks_were_solved_from(scene, speed):
    """A checkpoint stores landmark times, not points: the cell of each time field's minimum holds its source."""
    from pcntf_warp._src.fields.train import farthest_point_order, sample_free

    m = _model(scene, encoding="landmarks")
    mask = reachable_mask(scene.grid, speed)
    cand = sample_free(scene.grid, mask, max(4096, 8 * m.config.landmarks), np.random.default_rng(0))
    points = cand[farthest_point_order(cand, m.config.landmarks)]
    h = scene.grid.resolution
    centres = np.asarray(scene.grid.origin) + (scene.grid.cell_of(points) + 0.5) * h
    np.testing.assert_allclose(m.landmark_sources(scene.grid.free), centres, atol=1e-5)


def test_conditioning_re_solves_the_landmarks_under_the_new_speed(scene, speed):
    """Halving the speed everywhere doubles every arrival time (the Eikonal equation is linear in 1 / S): the
    conditioned copy's landmark times double exactly, and so does the landmark bound (an untrained landmark field:
    ``T`` is the bound), which keeps its residual against the new speed where it was against the old; the scene's
    network and the other robots' fields are untouched."""
    from pcntf_warp._src.eikonal.speed import footprint_blocked
    from pcntf_warp._src.fields.train import solve_landmarks
    from pcntf_warp._src.planning.timefield import NeuralTimeToGo

    g = scene.grid
    blocked = footprint_blocked(g, scene.robot.footprint_radius)
    s = speed.grid(g).astype(np.float32)
    base = _model(scene, encoding="landmarks")
    before = base.landmark_times.clone()
    field = NeuralTimeToGo(base, g, blocked, _free_points(g, speed, 2), s, resolve_landmarks=True)
    pts = np.stack([_free_points(g, speed, 400, seed=3)] * 2)
    t0, grad0 = field.query(pts)
    field.condition(0, s, steps=0)  # the training speed: the same landmarks, the same field
    np.testing.assert_allclose(field.models[0].landmark_times.numpy(), before.numpy(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(field.query(pts)[0][0], t0[0], rtol=1e-5)
    rec = field.condition(0, 0.5 * s, steps=0)
    assert rec == {"steps": 0, "landmarks": base.config.landmarks, "solved": True}
    assert field.models[0] is not base and field.models[1] is base
    assert torch.equal(base.landmark_times, before)
    tuned = field.models[0].landmark_times.numpy() * float(field.models[0].landmark_scale)
    np.testing.assert_allclose(tuned, 2.0 * solve_landmarks(g, s, field.sources), rtol=1e-5, atol=1e-5)
    # without a solve and without steps nothing moves: the field keeps its landmarks and says so
    assert field.condition(0, 0.25 * s, steps=0, solve=False) == {"steps": 0, "landmarks": 0, "solved": False}
    np.testing.assert_array_equal(field.speeds[0], 0.5 * s)
    np.testing.assert_allclose(field.models[0].landmark_times.numpy() * float(field.models[0].landmark_scale), tuned)
    t1, grad1 = field.query(pts)
    np.testing.assert_allclose(t1[1], t0[1], rtol=1e-6)  # robot 1 still plans on the scene's field (other batch)
    ok = np.isfinite(t0[0]) & (t0[0] > 0.5)
    np.testing.assert_allclose(t1[0][ok], 2.0 * t0[0][ok], rtol=0.02)

    def residual(gr, sp):
        v = g.sample(sp, pts[0])
        keep = ok & (v > 1e-3)
        return float(np.abs(v[keep] * np.linalg.norm(gr[keep], axis=1) - 1.0).mean())

    assert residual(grad0[0], 0.5 * s) > 0.4  # the unconditioned field against the new speed
    assert abs(residual(grad1[0], 0.5 * s) - residual(grad0[0], s)) < 0.02


def _free_points(grid, speed, n, seed=0):
    """``n`` seeded points over the reachable free cells."""
    from pcntf_warp._src.fields.train import sample_free

    return sample_free(grid, reachable_mask(grid, speed), n, np.random.default_rng(seed))


def test_conditioning_without_a_solve_fine_tunes_on_the_landmarks_it_has(scene, speed):
    """``solve=False`` (the planner's update when ``s_eff`` moved less than ``resolve_change``): the copy keeps the
    landmark times of its last solve, its network takes the gradient steps under the new speed, and the field says
    it describes that speed."""
    from pcntf_warp._src.eikonal.speed import footprint_blocked
    from pcntf_warp._src.planning.timefield import NeuralTimeToGo

    g = scene.grid
    s = speed.grid(g).astype(np.float32)
    base = _model(scene, encoding="landmarks")
    blocked = footprint_blocked(g, scene.robot.footprint_radius)
    pts = _free_points(g, speed, 50)
    c = g.cell_of(pts)
    goal = pts[~blocked[c[:, 1], c[:, 0]]][:1]  # the fine-tuning solves the grid for the goal: off the footprint
    field = NeuralTimeToGo(base, g, blocked, goal, s, resolve_landmarks=True)
    rec = field.condition(0, 0.5 * s, steps=1, batch=64, solve=False)
    assert rec["steps"] == 1 and rec["landmarks"] == 0 and rec["solved"] is False
    tuned = field.models[0]
    assert tuned is not base and torch.equal(tuned.landmark_times, base.landmark_times)
    assert any(not torch.equal(a, b) for a, b in zip(tuned.parameters(), base.parameters()))
    np.testing.assert_array_equal(field.speeds[0], 0.5 * s)


def test_fill_unreached_matches_whole_grid_averaging_bit_for_bit():
    """The fill visits only the unfilled cells; it gives what averaging over the whole grid round by round gives
    (the definition), to the last bit, on a grid with a thick obstacle, an unreachable pocket and the border."""
    from pcntf_warp._src.fields.train import fill_unreached

    def by_whole_grid(T):
        T = np.array(T, dtype=np.float64)
        bad = ~np.isfinite(T)
        while bad.any():
            val = np.pad(np.where(bad, 0.0, T), 1)
            known = np.pad(~bad, 1).astype(np.float64)
            acc = val[:-2, 1:-1] + val[2:, 1:-1] + val[1:-1, :-2] + val[1:-1, 2:]
            cnt = known[:-2, 1:-1] + known[2:, 1:-1] + known[1:-1, :-2] + known[1:-1, 2:]
            grow = bad & (cnt > 0)
            T[grow] = acc[grow] / cnt[grow]
            bad &= ~grow
        return T

    rng = np.random.default_rng(4)
    T = rng.uniform(0.0, 20.0, (37, 53))
    T[5:20, 10:30] = np.inf  # thick obstacle
    T[30:, 40:] = np.inf  # a corner region at the border
    T[rng.random(T.shape) < 0.1] = np.nan  # scattered unreached cells
    assert np.array_equal(fill_unreached(T), by_whole_grid(T))
    with pytest.raises(ArgumentError, match=r"\[ny, nx\]"):
        fill_unreached(np.zeros((2, 3, 3)))


def test_landmarks_are_filled_together_as_each_alone(monkeypatch):
    """solve_landmarks fills the landmarks that reach the same cells in one stack: bit for bit what filling each
    alone gives, also when landmarks lie in different components (different unreached cells)."""
    from types import SimpleNamespace

    import pcntf_warp._src.eikonal.solver as solver
    from pcntf_warp._src.fields.train import fill_unreached, solve_landmarks

    rng = np.random.default_rng(5)
    shape = (29, 41)
    walls = np.zeros(shape, bool)
    walls[4:20, 8:25] = True
    pocket = np.zeros(shape, bool)
    pocket[22:, 30:] = True
    grids = []
    for k in range(5):  # landmarks 0, 2, 4 outside the pocket; 1 and 3 inside it (they reach nothing else)
        T = rng.uniform(0.0, 30.0, shape)
        T[walls | (pocket if k % 2 == 0 else ~pocket)] = np.inf
        grids.append(T)
    calls = iter(grids)
    monkeypatch.setattr(solver, "solve_eikonal", lambda *a, **k: SimpleNamespace(T=next(calls)))
    out = solve_landmarks(SimpleNamespace(shape=shape), np.ones(shape, np.float32), np.zeros((5, 2)))
    for k, T in enumerate(grids):
        assert np.array_equal(out[k], fill_unreached(T)), k


@pytest.mark.parametrize("interp, ratio", [("bicubic", 0.85), ("bilinear", 0.75)])
def test_training_conditions_teach_the_head_re_solved_landmark_times(scene, speed, trained, interp, ratio):
    """A landmark field trained under a second speed (here the clearance speed at a quarter of the top speed: every
    arrival time quadruples) fits ``T`` under that speed once its landmarks are re-solved there better than the field
    trained under the clearance speed alone, which misreads the longer times (measured, median relative error:
    bicubic 0.128 against 0.165; bilinear 0.099 against 0.155, and under the clearance speed the shared budget costs
    it: 0.099 against 0.065); it is returned with the training speed's landmark times, and its steps alternate
    between the speeds."""
    from dataclasses import replace

    from pcntf_warp._src.fields.train import resolve_landmark_times

    torch.set_num_threads(1)
    config = replace(FieldConfig.quick("landmarks"), landmark_interp=interp)
    if config != trained.model.config:
        trained = train_field(scene, config, FieldTrainConfig(**TINY_TRAIN), speed=speed)
    slow = replace(speed, max_speed=0.25 * speed.max_speed)
    both = train_field(scene, config, FieldTrainConfig(**TINY_TRAIN), speed=speed, conditions=[slow])
    assert both.conditions == [slow.to_dict()]
    assert all(r["condition"] == r["step"] % 2 for r in both.history)
    torch.testing.assert_close(both.model.landmark_times, trained.model.landmark_times, rtol=0, atol=0)
    g = scene.grid
    mask = reachable_mask(g, speed)
    goals = eval_goals(g, mask, 3, seed=5)

    def under_slow(model):
        resolve_landmark_times(model, g, slow.grid(g), model.landmark_sources(g.free))
        return residual_stats(model, g, slow, goals, points=1500, seed=5, mask=mask)["time_rel_error_median"]

    one = under_slow(copy.deepcopy(trained.model))
    two = under_slow(copy.deepcopy(both.model))
    assert two < ratio * one, (one, two)


@pytest.mark.parametrize("make, message", [
    (lambda scene, speed: train_field(scene, FieldConfig.quick("fourier"), FieldTrainConfig.quick(), speed=speed,
                                      conditions=[speed]), "need the landmark encoding"),
    (lambda scene, speed: train_field(scene, FieldConfig.quick("landmarks"), FieldTrainConfig.quick(), speed=speed,
                                      conditions=[GeoSpeed(speed.footprint_radius, max_speed=2 * speed.max_speed)]),
     "training condition 0: max_speed"),
])
def test_bad_training_conditions_are_named(scene, speed, make, message):
    with pytest.raises(ArgumentError, match=message):
        make(scene, speed)


def test_more_training_conditions_than_goals_are_refused(scene, speed):
    with pytest.raises(ArgumentError, match="3 training conditions need at least 4 goals"):
        train_field(scene, FieldConfig.quick("landmarks"), FieldTrainConfig.quick(goals=3), speed=speed,
                    conditions=[speed] * 3)
    with pytest.raises(ArgumentError, match="training condition 0 must be a speed model"):
        train_field(scene, FieldConfig.quick("landmarks"), FieldTrainConfig.quick(), speed=speed, conditions=[1.0])


def test_l1_data_loss_fits_the_median_relative_error(scene, speed, trained):
    """``data_loss="l1"`` regresses ``|log T - log T_grid|``: it fits the typical pair rather than the landmark
    bound's loose tail, so the median relative error of ``T`` ends lower than under the squared loss (the default),
    same seeds and steps; a bad name is refused."""
    torch.set_num_threads(1)
    assert FieldTrainConfig().data_loss == "mse"
    mse = trained
    l1 = train_field(scene, FieldConfig.quick("landmarks"), FieldTrainConfig(**TINY_TRAIN, data_loss="l1"),
                     speed=speed)
    mask = reachable_mask(scene.grid, speed)
    goals = eval_goals(scene.grid, mask, 3, seed=5)

    def median(model):
        return residual_stats(model, scene.grid, speed, goals, points=1500, seed=5, mask=mask)["time_rel_error_median"]

    assert median(l1.model) < median(mse.model)
    with pytest.raises(ArgumentError, match="data_loss must be one of"):
        FieldTrainConfig(data_loss="huber")


def test_the_command_lines_offer_the_librarys_field_options():
    """``pcntf train field`` declares its choices without importing torch (its --help stays quick), so they are
    literals there: they must be the library's own lists, as ``pcntf eval nav --field-interp`` reads them."""
    import argparse

    from pcntf_warp._src.cli import build_parser
    from pcntf_warp._src.fields.model import LANDMARK_INTERPOLATIONS
    from pcntf_warp._src.fields.train import DATA_LOSSES

    def sub(parser, *names):
        for name in names:
            action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
            parser = action.choices[name]
        return {a.dest: a.choices for a in parser._actions}

    train, nav = sub(build_parser(), "train", "field"), sub(build_parser(), "eval", "nav")
    assert sorted(train["landmark_interp"]) == sorted(LANDMARK_INTERPOLATIONS) == sorted(nav["field_interp"])
    assert sorted(train["data_loss"]) == sorted(DATA_LOSSES)
