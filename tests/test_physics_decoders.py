"""The physics decoders of a frozen world model: labels, bounds and that fitting them lowers the error."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from pcntf_warp._src.wm.physics import (
    EnvelopeConstants,
    PhysicsDecoderConfig,
    PhysicsDecoders,
    SceneSpeeds,
    consequence_targets,
    envelope_speed,
    evaluate_physics_decoders,
    train_physics_decoders,
    window_latents,
)
from pcntf_warp._src.wm.synthetic import synthetic_windows

SCENES = Path(__file__).resolve().parents[1] / "scenes"


def test_consequence_labels_on_a_hand_made_window():
    b = synthetic_windows(2, history=4, horizon=4, seed=0)
    L, K, dt = 4, 4, b.dt
    actions = torch.zeros_like(b.actions)
    actions[:, L - 1 : L - 1 + K, 0] = 1.0  # 1 m/s commanded: 0.4 m over the horizon
    progress = torch.zeros_like(b.progress)
    progress[:, L : L + K] = 0.05  # 0.2 m executed: half the commanded progress
    twist = torch.zeros_like(b.twist)
    twist[:, L : L + K, 0] = 0.5
    energy = torch.zeros_like(b.energy)
    energy[:, L - 1 : L - 1 + K, 0] = 2.0  # actuator work
    energy[:, L - 1 : L - 1 + K, 1] = 0.5  # slip
    contact = torch.zeros_like(b.contact)
    contact[1, L + 1] = 1.0
    b = replace(b, actions=actions, progress=progress, twist=twist, energy=energy, contact=contact)
    t = consequence_targets(b, K)
    np.testing.assert_allclose(t["dT"].numpy(), K * dt * 0.5, rtol=1e-5)  # the lost half of 0.4 s
    np.testing.assert_allclose(t["tracking"].numpy(), 0.5, rtol=1e-6)
    np.testing.assert_allclose(t["slip"].numpy(), 0.25, rtol=1e-6)
    assert t["contact"].tolist() == [0.0, 1.0]
    # no commanded motion: no delay
    b0 = replace(b, actions=torch.zeros_like(actions))
    assert (consequence_targets(b0, K)["dT"] == 0).all()


def test_speed_is_bounded_by_the_robot_speed():
    dec = PhysicsDecoders(ctx_dim=4, latent_dim=6, n_materials=3, max_speed=1.2,
                          cfg=PhysicsDecoderConfig(speed_head="mlp"))
    s = dec.speed(torch.randn(50, 4) * 100, torch.eye(3)[torch.randint(3, (50,))], torch.ones(50, 3),
                  torch.rand(50) * 5)
    assert (s > 0).all() and (s <= 1.2).all()


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from pcntf_warp._src.data import DatasetConfig, generate_dataset, load_manifest, load_split
    from pcntf_warp._src.wm.config import quick_config
    from pcntf_warp._src.wm.train import train_world_model

    root = tmp_path_factory.mktemp("phys") / "d"
    generate_dataset(root, DatasetConfig(steps=24, train_rooms=1, train_terrain=1, heldout_scenes=1,
                                         episodes_train=16, episodes_val=4, episodes_extrap=4,
                                         episodes_heldout_scene=4), progress=False)
    train = load_split(root, "train", history=8, horizon=8, stride=8)
    mcfg, tcfg = quick_config()
    model = train_world_model("elwm", train, train, None, mcfg, replace(tcfg, steps=2, eval_every=2)).model
    return root, load_manifest(root), model, train


@pytest.mark.parametrize("head", ["envelope", "mlp"])
def test_fitting_lowers_the_speed_error_and_reports_the_regime_breakdown(tiny, head):
    root, manifest, model, train = tiny
    speeds = SceneSpeeds(root, manifest)
    lat = window_latents(model, train)
    robot = speeds.robot()
    max_speed = float(robot.max_speed)
    env = EnvelopeConstants.for_model(model, robot) if head == "envelope" else None
    cfg = PhysicsDecoderConfig(steps=150, batch_windows=16, speed_head=head)
    torch.manual_seed(0)
    untrained = PhysicsDecoders(lat["ctx"].shape[1], lat["z0"].shape[1], speeds.n_materials, max_speed, cfg,
                                env).eval()
    before = evaluate_physics_decoders(untrained, lat, speeds)
    dec = train_physics_decoders(lat, speeds, max_speed, cfg, env)
    after = evaluate_physics_decoders(dec, lat, speeds)
    # the envelope head starts from typical ground and actuation values, already a fair guess of s*
    assert after["s_eff_mae"] < (0.8 if head == "envelope" else 0.5) * before["s_eff_mae"]
    assert after["dT_mae"] < before["dT_mae"]
    assert set(after["by_payload"]) and all(set(v) == {"decoded", "true"} for v in after["by_payload"].values())
    assert all(0 < v["true"] <= max_speed and 0 < v["decoded"] <= max_speed for v in after["by_payload"].values())


ENVELOPE_HEAD = PhysicsDecoderConfig(speed_head="envelope")
ENVELOPE = EnvelopeConstants((0.0,) * 8, (1.0,) * 8, max_wheel_torque=3.0, motor_no_load_speed=1.5, substep=0.025,
                             slip_velocity=0.05)


@pytest.mark.parametrize("regime", [(0.0, 0.05, 0.15, 1.0, 1.0), (64.0, 0.2, 0.45, 0.5, 1.3),
                                    (80.0, 0.0, 0.1, 0.12, 2.6), (24.0, 0.1, 0.18, 1.2, 0.8),
                                    (80.0, 0.0, 0.05, 1.0, 2.6), (48.0, 0.0, 0.02, 1.0, 2.0)])
def test_envelope_head_is_the_simulators_envelope(regime):
    """With the regime's true ground and actuation, :func:`envelope_speed` is ``effective_speed_grid`` cell for cell
    (delays on whole substeps, as the simulator applies them). The regimes make each limit bind somewhere: braking
    in all, the servo droop in the last, the motor's back-EMF limit under 80 kg on rolling x2.6 with a quick servo
    (checked: a faster no-load speed changes those cells and no others' limits)."""
    from pcntf_warp._src.scenes.loader import load_scene
    from pcntf_warp._src.sim.config import SimConfig
    from pcntf_warp._src.sim.speed import braking_friction, effective_speed_grid

    payload, delay, tau, fs, rs = regime
    grid = load_scene(str(SCENES / "terrain_0.usda")).grid
    robot = load_scene(str(SCENES / "terrain_0.usda")).robot.with_(payload_mass=payload, actuation_delay=delay,
                                                                    motor_time_constant=tau)
    sim = SimConfig()
    c = replace(ENVELOPE, max_wheel_torque=robot.max_wheel_torque, motor_no_load_speed=robot.motor_no_load_speed,
                substep=sim.h, slip_velocity=sim.slip_velocity)
    free = grid.free
    cells = lambda a: torch.as_tensor(np.asarray(a, np.float64)[free])  # noqa: E731
    const = lambda v: torch.full((int(free.sum()),), float(v), dtype=torch.float64)  # noqa: E731
    got = envelope_speed(const(robot.total_mass), const(payload), const(robot.wheel_radius), const(robot.max_speed),
                         const(robot.max_accel), cells(np.maximum(grid.rolling_resistance, 0.0) * rs),
                         cells(braking_friction(grid, robot, fs)), const(delay), const(tau),
                         cells(np.clip(grid.sdf - robot.footprint_radius, 0.0, None)), c)
    want = effective_speed_grid(grid, robot, friction_scale=fs, rolling_scale=rs)[free]
    np.testing.assert_allclose(got.numpy(), want, atol=2e-7)
    assert want.min() < want.max()  # the regime leaves some cells unconstrained and slows others
    if regime == (80.0, 0.0, 0.05, 1.0, 2.6):  # the motor limit binds at some cells
        faster = envelope_speed(const(robot.total_mass), const(payload), const(robot.wheel_radius),
                                const(robot.max_speed), const(robot.max_accel),
                                cells(np.maximum(grid.rolling_resistance, 0.0) * rs),
                                cells(braking_friction(grid, robot, fs)), const(delay), const(tau),
                                cells(np.clip(grid.sdf - robot.footprint_radius, 0.0, None)),
                                replace(c, motor_no_load_speed=1.1 * c.motor_no_load_speed))
        assert int((faster > got + 1e-6).sum()) > 100


def _envelope_inputs(n: int, m: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    ctx = torch.randn(n, 12, generator=g)
    ctx[:, 4:] = torch.tensor([20.0, 0.0, 0.4, 0.08, 0.25, 1.0, 2.0, 1.5])  # the meta part (identity statistics)
    return ctx, torch.eye(m)[torch.randint(m, (n,), generator=g)], torch.ones(n, m), torch.rand(n, generator=g) * 3


def test_envelope_speed_is_bounded_and_falls_with_the_payload():
    torch.manual_seed(0)
    dec = PhysicsDecoders(12, 6, 3, 1.0, ENVELOPE_HEAD, ENVELOPE)
    ctx, mat, near, clear = _envelope_inputs(200, 3)
    with torch.no_grad():
        for head in (dec.ground_net, dec.actuation_net, dec.rolling_net):  # estimates spread over their ranges
            head[-1].weight.mul_(40.0)
        speeds = []
        for payload in (0.0, 16.0, 48.0, 80.0):
            c = ctx.clone()
            c[:, 4], c[:, 5] = 20.0 + payload, payload
            speeds.append(dec.speed(c, mat, near, clear))
    s = torch.stack(speeds)
    assert (s >= 0.05 - 1e-7).all() and (s <= 1.0).all()
    assert (s[1:] <= s[:-1] + 1e-7).all()  # the estimates do not read the payload; the physics slows the robot
    assert (s[-1] < s[0] - 1e-3).float().mean() > 0.5


def test_envelope_decoders_round_trip_and_old_decoders_load_as_mlp(tmp_path):
    from pcntf_warp._src.wm.physics import load_physics_decoders, save_physics_decoders
    from pcntf_warp.errors import ArgumentError

    torch.manual_seed(0)
    dec = PhysicsDecoders(12, 6, 3, 1.0, ENVELOPE_HEAD, ENVELOPE).eval()
    save_physics_decoders(tmp_path / "d.pt", dec, "here")
    back = load_physics_decoders(tmp_path / "d.pt")
    x = _envelope_inputs(50, 3)
    assert back.cfg.speed_head == "envelope" and back.envelope == ENVELOPE
    assert torch.equal(back.speed(*x), dec.speed(*x))
    # a checkpoint written before the envelope head: no speed_head in its configuration, no envelope in its dims
    mlp_dec = PhysicsDecoders(12, 6, 3, 1.0, PhysicsDecoderConfig(speed_head="mlp")).eval()
    save_physics_decoders(tmp_path / "old.pt", mlp_dec, "here")
    ck = torch.load(tmp_path / "old.pt", weights_only=False)
    del ck["config"]["speed_head"], ck["dims"]["envelope"]
    torch.save(ck, tmp_path / "old.pt")
    old = load_physics_decoders(tmp_path / "old.pt")
    assert old.cfg.speed_head == "mlp" and torch.equal(old.speed(*x), mlp_dec.speed(*x))
    # an mlp head takes no constants, and reads any model's contexts
    with pytest.raises(ArgumentError, match="mlp speed head takes no EnvelopeConstants"):
        PhysicsDecoders(12, 6, 3, 1.0, PhysicsDecoderConfig(speed_head="mlp"), ENVELOPE)
    assert PhysicsDecoders(12, 6, 3, 1.0, PhysicsDecoderConfig(speed_head="mlp")).reads_meta_of(None)


def test_rolling_coefficient_reads_the_map_and_the_robot_unless_told_to_read_the_latent(tmp_path):
    """By default the rolling coefficient ignores the latent ``M`` (which would read a payload outside training as
    rolling resistance) and the mass columns, and reads the materials and the rest of the robot's meta vector; the
    friction and the actuation read ``M``. The form of before (``rolling_reads_latent``) reads the ground network's
    first output, and an envelope checkpoint written before the option loads as that form with the same speeds."""
    from pcntf_warp._src.wm.physics import ROLLING_RANGE, load_physics_decoders, save_physics_decoders

    ctx, mat, near, _ = _envelope_inputs(100, 3)
    g = torch.Generator().manual_seed(1)
    moved_m, moved_mass, moved_meta = ctx.clone(), ctx.clone(), ctx.clone()
    moved_m[:, :4] += torch.randn(100, 4, generator=g)  # only M changes
    moved_mass[:, 4:6] += torch.tensor([30.0, 30.0])  # the total mass and the payload
    moved_meta[:, 6:] *= 1.5  # the robot's configuration besides its mass
    for reads in (False, True):
        torch.manual_seed(0)
        dec = PhysicsDecoders(12, 6, 3, 1.0, replace(ENVELOPE_HEAD, rolling_reads_latent=reads), ENVELOPE).eval()
        with torch.no_grad():
            a = dec.physical_estimates(ctx, mat, near)
            b = dec.physical_estimates(moved_m, mat, near)
            c, d = dec.physical_estimates(moved_mass, mat, near), dec.physical_estimates(moved_meta, mat, near)
            assert torch.equal(a["rolling"], b["rolling"]) is not reads
            assert torch.equal(a["rolling"], c["rolling"])
            assert (a["rolling"] - d["rolling"]).abs().max() > 1e-4
            for name in ("friction", "delay", "time_constant"):
                assert (a[name] - b[name]).abs().max() > 1e-4
            assert (a["rolling"] != dec.physical_estimates(ctx, mat.roll(1, 1), near)["rolling"]).any()  # the map
            if reads:  # the form of before: rolling and friction are the ground network's two outputs, in order
                held = ctx.clone()
                held[:, 4:6] = 0.0  # the mass columns held at their means
                raw = dec.ground_net(torch.cat([held, mat, near], -1))
                assert torch.equal(a["rolling"], ROLLING_RANGE * torch.sigmoid(raw[:, 0]))
                assert not hasattr(dec, "rolling_net")
    save_physics_decoders(tmp_path / "old.pt", dec, "here")
    ck = torch.load(tmp_path / "old.pt", weights_only=False)
    del ck["config"]["rolling_reads_latent"]
    torch.save(ck, tmp_path / "old.pt")
    old = load_physics_decoders(tmp_path / "old.pt")
    assert old.cfg.rolling_reads_latent and torch.equal(old.speed(*_envelope_inputs(50, 3)),
                                                        dec.speed(*_envelope_inputs(50, 3)))


def _cells(f: int, m: int, seed: int = 0):
    """``f`` cells of a map with ``m`` material classes: one-hot materials, multi-hot nearby classes holding the
    cell's own, clearances [m]."""
    g = torch.Generator().manual_seed(seed)
    mat = torch.eye(m)[torch.randint(m, (f,), generator=g)]
    near = torch.maximum(mat, (torch.rand(f, m, generator=g) < 0.3).float())
    return mat, near, torch.rand(f, generator=g) * 3 - 0.2  # a few cells inside the footprint band: room 0


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("head", ["envelope", "mlp"])
def test_speed_at_cells_is_the_speed_of_every_context_and_cell(head, dtype):
    """The planner's speed grid runs the envelope head's networks once per distinct (material, nearby) pair and
    context: the same values as :meth:`speed` per (context, cell), to float rounding, and the same gradient."""
    torch.manual_seed(0)
    cfg = ENVELOPE_HEAD if head == "envelope" else PhysicsDecoderConfig(speed_head="mlp")
    dec = PhysicsDecoders(12, 6, 3, 1.0, cfg, ENVELOPE if head == "envelope" else None).to(dtype).eval()
    with torch.no_grad():  # values spread over their ranges (the mlp head's sigmoid saturates otherwise)
        for net in (dec.ground_net, dec.actuation_net, dec.rolling_net) if head == "envelope" else (dec.speed_net,):
            net[-1].weight.mul_(20.0 if head == "envelope" else 5.0)
    # the mlp head reads the meta part as it comes: a context of the scale of a normalised one
    if head == "envelope":
        ctx = _envelope_inputs(3, 3)[0]
    else:
        ctx = torch.randn(3, 12, generator=torch.Generator().manual_seed(1))
    ctx = ctx.to(dtype).requires_grad_(True)
    mat, near, clear = (a.to(dtype) for a in _cells(500, 3))
    grid = dec.speed_at_cells(ctx, mat, near, clear)
    assert grid.shape == (3, 500)
    per_cell = torch.stack([dec.speed(ctx[i : i + 1].expand(500, -1), mat, near, clear) for i in range(3)])
    assert per_cell.std() > 0.02  # the check sees a spread of speeds
    eps = torch.finfo(dtype).eps
    torch.testing.assert_close(grid, per_cell, rtol=8 * eps, atol=8 * eps)
    weights = torch.linspace(0.5, 1.5, 500, dtype=dtype)
    (g_grid,) = torch.autograd.grad((grid * weights).sum(), ctx)
    (g_cell,) = torch.autograd.grad((per_cell * weights).sum(), ctx)
    torch.testing.assert_close(g_grid, g_cell, rtol=1e3 * eps, atol=1e3 * eps)


def test_distinct_rows_rebuild_every_row():
    from pcntf_warp._src.wm.physics import distinct_rows

    mat, near, _ = _cells(1000, 4, seed=2)
    rows = torch.cat([mat, near], -1)
    distinct, inverse = distinct_rows(rows)
    assert torch.equal(distinct[inverse], rows)
    assert len(distinct) == len({tuple(r) for r in rows.tolist()}) < 1000
    # rows that are not 0/1 take the row-wise path, with the same contract
    other = torch.cat([rows, rows * 0.5], 0)
    distinct, inverse = distinct_rows(other)
    assert torch.equal(distinct[inverse], other) and len(distinct) == 2 * len({tuple(r) for r in rows.tolist()})
    empty, inverse = distinct_rows(rows[:0])
    assert empty.shape == (0, 8) and inverse.shape == (0,)


def test_consequence_heads_start_alike_whichever_speed_head():
    torch.manual_seed(3)
    a = PhysicsDecoders(12, 6, 3, 1.0, ENVELOPE_HEAD, ENVELOPE)
    torch.manual_seed(3)
    b = PhysicsDecoders(12, 6, 3, 1.0, PhysicsDecoderConfig(speed_head="mlp"))
    for pa, pb in zip(a.consequence_net.parameters(), b.consequence_net.parameters()):
        assert torch.equal(pa, pb)


@pytest.mark.parametrize("make, match", [
    (lambda: PhysicsDecoderConfig(speed_head="table"), "speed_head must be one of"),
    (lambda: PhysicsDecoderConfig(estimate_weight=-1.0), "estimate_weight must be a finite number >= 0"),
    (lambda: PhysicsDecoderConfig(estimate_weight=float("nan")), "estimate_weight must be a finite number >= 0"),
    (lambda: PhysicsDecoderConfig(rolling_reads_latent="yes"), "rolling_reads_latent must be a bool"),
    (lambda: PhysicsDecoderConfig(speed_head="mlp", rolling_reads_latent=True), "applies to the envelope head only"),
    (lambda: PhysicsDecoders(12, 6, 3, 1.0, ENVELOPE_HEAD), "needs EnvelopeConstants"),
    (lambda: PhysicsDecoders(4, 6, 3, 1.0, ENVELOPE_HEAD, ENVELOPE),
     "meta statistics of 8 / 8 columns for a context of 4"),
])
def test_bad_envelope_configurations_are_named(make, match):
    from pcntf_warp.errors import ArgumentError

    with pytest.raises(ArgumentError, match=match):
        make()


def test_envelope_constants_refuse_a_payload_affine_model_and_check_the_meta_statistics():
    from pcntf_warp._src.scenes.robot import RobotSpec
    from pcntf_warp._src.wm.config import quick_config
    from pcntf_warp._src.wm.models import build_model
    from pcntf_warp.errors import ArgumentError

    mcfg, _ = quick_config()
    model = build_model("elwm", mcfg)
    c = EnvelopeConstants.for_model(model, RobotSpec())
    dec = PhysicsDecoders(mcfg.slow_dim + mcfg.meta_dim, mcfg.d_z, 3, 1.0, ENVELOPE_HEAD, c)
    assert dec.reads_meta_of(model)
    with torch.no_grad():
        model.norm.meta_mean[0] += 5.0  # another model's statistics
    assert not dec.reads_meta_of(model)
    with pytest.raises(ArgumentError, match="payload_affine"):
        EnvelopeConstants.for_model(build_model("elwm", replace(mcfg, payload_affine=True)), RobotSpec())


def test_estimate_targets_give_the_speed_targets_through_the_envelope(tiny):
    """The labels of the envelope head's estimates are the simulator's: through :func:`envelope_speed` they give
    the ``s*`` targets, and :func:`estimate_loss` is zero at them."""
    from pcntf_warp._src.sim.config import SimConfig

    root, manifest, model, _ = tiny
    speeds = SceneSpeeds(root, manifest)
    robot = speeds.robot()
    c = EnvelopeConstants.for_model(model, robot, SimConfig())
    checked = 0
    for sid in range(len(speeds.scenes)):
        for cid, (payload, delay, _tau) in enumerate(manifest["config"]["configs"]):
            if abs(delay / c.substep - round(delay / c.substep)) > 1e-6:
                continue  # the simulator rounds delays up to whole substeps
            for gid in range(len(manifest["config"]["surfaces"])):
                est = torch.as_tensor(speeds.estimate_targets(sid, cid, gid), dtype=torch.float64)
                clear = torch.as_tensor(speeds.inputs(sid)[3], dtype=torch.float64)
                full = lambda v: torch.full_like(clear, float(v))  # noqa: E731
                got = envelope_speed(full(robot.mass + payload), full(payload), full(robot.wheel_radius),
                                     full(robot.max_speed), full(robot.max_accel), est[:, 0], est[:, 1], est[:, 2],
                                     est[:, 3], clear, c)
                np.testing.assert_allclose(got.numpy(), speeds.targets(sid, cid, gid), atol=2e-7)
                checked += 1
    assert checked > 0


def test_estimate_loss_is_relative_for_the_ground_and_absolute_for_the_actuation():
    from pcntf_warp._src.wm.physics import estimate_loss

    names = ("rolling", "friction", "delay", "time_constant")
    truth = torch.tensor([[0.05, 0.6, 0.1, 0.15], [0.0, 0.0, 0.0, 0.1]])  # the second: no rolling, no friction
    as_est = lambda t: {k: t[:, i] for i, k in enumerate(names)}  # noqa: E731
    assert estimate_loss(as_est(truth), truth).item() == 0.0
    # twice the rolling coefficient costs what half of it does (log); a 0.05 s delay error one unit (quadratic part)
    twice, half = truth.clone(), truth.clone()
    twice[0, 0], half[0, 0] = 0.1, 0.025
    assert estimate_loss(as_est(twice), truth).item() == pytest.approx(estimate_loss(as_est(half), truth).item())
    late = truth.clone()
    late[0, 2] += 0.05
    assert estimate_loss(as_est(late), truth).item() == pytest.approx(0.5 / 8)  # Huber 0.5 x^2, mean of 8
    # ground without rolling resistance or friction: floored, finite, with a finite gradient
    est = truth.clone().requires_grad_(True)
    loss = estimate_loss(as_est(est + 0.01), truth)
    loss.backward()
    assert torch.isfinite(loss) and torch.isfinite(est.grad).all()


def test_envelope_speed_gradient_matches_finite_differences():
    """The envelope head is differentiable where the fine-tuning loop takes its gradient: away from the kinks of
    its minimum over the limits (float64, random interior points)."""
    g = torch.Generator().manual_seed(0)

    def uniform(lo, hi, n=64):
        return (lo + (hi - lo) * torch.rand(n, generator=g, dtype=torch.float64)).requires_grad_(True)

    # payload [kg] of a 20 kg robot, rolling coefficient, braking friction, delay [s], room [m]
    args = (uniform(0.0, 80.0), uniform(0.0, 0.2), uniform(0.2, 1.0), uniform(0.0, 0.3), uniform(0.0, 2.0))

    def speed(payload, c_roll, friction, delay, room):
        full = lambda v: torch.full_like(payload, v)  # noqa: E731
        return envelope_speed(20.0 + payload, payload, full(0.08), full(1.0), full(1.5), c_roll, friction, delay,
                              full(0.15), room, ENVELOPE)

    assert torch.autograd.gradcheck(speed, args, eps=1e-7, atol=1e-5, rtol=1e-4)



def _train_script():
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "train" / "train_physics_decoders.py"
    spec = importlib.util.spec_from_file_location("train_physics_decoders", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("argv, names, existing", [
    (["--speed-head", "table"], ["--speed-head", "table"], False),
    (["--speed-head", "mlp", "--rolling-reads-latent"], ["--rolling-reads-latent", "envelope"], False),
    (["--data", "{tmp}/no_data"], ["no_data"], False),
    ([], ["physics.json", "--force"], True),
])
def test_bad_inputs_of_the_decoder_training_script(tmp_path, capsys, argv, names, existing):
    """``train/train_physics_decoders.py``: one error line naming the argument, exit 2, nothing written."""
    out = tmp_path / "out"
    if existing:
        out.mkdir()
        (out / "physics.json").write_text("{}")
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    full = ["--elwm", str(tmp_path / "e"), "--generic", str(tmp_path / "g"), "--out", str(out), *argv]
    try:
        code = _train_script().main(full)
    except SystemExit as exc:  # argparse
        code = exc.code
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip() and "error" in line]
    assert code == 2 and len(err) == 1, err
    for name in names:
        assert name.replace("{tmp}", str(tmp_path)) in err[0], err[0]
    if existing:
        assert sorted(p.name for p in out.iterdir()) == ["physics.json"]
        assert (out / "physics.json").read_text() == "{}"
    else:
        assert not out.exists()
