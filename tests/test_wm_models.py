"""ELWM and Generic WM: shapes, window indexing, capacity matching, invariances, checkpoints."""

from dataclasses import replace

import pytest
import torch

from pcntf_warp._src.errors import ArgumentError
from pcntf_warp._src.wm.checkpoint import load_checkpoint, read_checkpoint, save_checkpoint
from pcntf_warp._src.wm.config import ELWMConfig, default_config, quick_config
from pcntf_warp._src.wm.decoders import compose_increments, motion_targets
from pcntf_warp._src.wm.models import build_model
from pcntf_warp._src.wm.synthetic import synthetic_windows

KINDS = ("elwm", "generic")


@pytest.fixture(scope="module")
def data():
    return synthetic_windows(24, seed=0)


def make(kind, data, seed=0, cfg=None):
    torch.manual_seed(seed)
    m = build_model(kind, cfg or quick_config()[0])
    m.fit_normalizers(data)
    return m.eval()


@pytest.mark.parametrize("kind", KINDS)
def test_shapes_of_encoding_rollout_and_decoding(kind, data):
    m = make(kind, data)
    cfg = m.cfg
    N, K = len(data), cfg.horizon
    with torch.no_grad():
        enc = m.encode_windows(data)
        roll = m.rollout(enc.current, m.future_actions(data))
        motion = m.decode(enc.current, roll)
    assert enc.current.z.shape == (N, cfg.d_z) and enc.current.M.shape == (N, cfg.slow_dim)
    assert enc.target_z.shape == (N, K, cfg.d_z) and enc.target_M.shape == (N, K, cfg.slow_dim)
    assert roll.z.shape == (N, K, cfg.d_z) and roll.u.shape == (N, K, cfg.control_dim)
    assert motion.twist.shape == (N, K + 1, 2) and motion.pose.shape == (N, K, 3)
    assert motion.increments.shape == (N, K, 3) and motion.progress.shape == (N, K)
    assert bool((motion.progress >= 0).all())
    assert (roll.energy is not None) == (kind == "elwm")


@pytest.mark.parametrize("kind", KINDS)
def test_sliding_histories_reuse_step_features_exactly(kind, data):
    """Target k of encode_windows equals a direct encoding of the history at t + k (steps k .. k + L - 1)."""
    m = make(kind, data)
    L, K = m.cfg.history, m.cfg.horizon
    with torch.no_grad():
        enc = m.encode_windows(data)
        for k in (0, 3, K):
            st = m.encode(data.rgbd[:, k : k + L], data.proprio[:, k : k + L], data.meta)
            ref = enc.current.z if k == 0 else enc.target_z[:, k - 1]
            assert torch.allclose(st.z, ref, atol=1e-5)


def test_window_indexing_conventions(data):
    L, K = data.history, data.horizon
    # the proprio "previous command" at index j is the action issued at j - 1
    assert torch.equal(data.proprio[:, 1:, 5:7], data.actions[:, :-1])
    m = make("elwm", data)
    assert torch.equal(m.future_actions(data), data.actions[:, L - 1 : L - 1 + K])
    tgt = motion_targets(data)
    # poses relative to t are the SE(2) composition of the body-frame increments
    assert torch.allclose(compose_increments(tgt.increments), tgt.pose, atol=1e-5)
    assert torch.equal(tgt.twist[:, 0], data.twist[:, L - 1])
    # progress of each step is its path length: |increment| for these short steps
    assert torch.allclose(tgt.progress, tgt.increments[..., :2].norm(dim=-1), atol=5e-3)


@pytest.mark.parametrize("preset", [quick_config, default_config])
def test_generic_parameter_count_is_within_ten_percent_of_elwm(preset):
    cfg = preset()[0]
    e, g = build_model("elwm", cfg).num_parameters(), build_model("generic", cfg).num_parameters()
    assert abs(g - e) <= 0.1 * e
    assert abs(g - e) <= 0.02 * e  # the width is solved for, so the match is much tighter than required


@pytest.mark.parametrize("payload_affine", [False, True])
def test_elwm_latent_momentum_is_inertia_times_velocity(data, payload_affine):
    m = make("elwm", data, cfg=replace(quick_config()[0], payload_affine=payload_affine))
    with torch.no_grad():
        M, Q, V, meta_n, load = m._encode_steps(data.rgbd[:, : m.cfg.history], data.proprio[:, : m.cfg.history],
                                                data.meta)
        assert load.shape == (len(data), 1 if payload_affine else 0)
        z = m.to_latent(M[:, 0], Q[:, 0], V[:, 0], torch.cat([meta_n, load], -1))
        ctx = torch.cat([M[:, 0], meta_n, load], -1)
        G = m.ph.inertia(Q[:, 0], ctx)
    n = m.cfg.n
    assert torch.allclose(z[:, n:], (G @ V[:, 0].unsqueeze(-1)).squeeze(-1), atol=1e-5)
    # and dH/dP recovers V
    ev = m.ph.energy_and_grad(z[:, :n], z[:, n:], ctx)
    assert torch.allclose(ev.dp, V[:, 0], atol=1e-4)


def test_balance_residuals_vanish_along_the_models_own_rollout(data):
    m = make("elwm", data)
    with torch.no_grad():
        enc = m.encode_windows(data)
        roll = m.rollout(enc.current, m.future_actions(data))
        z_seq = torch.cat([enc.current.z.unsqueeze(1), roll.z], 1)
        e_res, m_res, H = m.balance_residuals(z_seq, roll.u, enc.current.ctx)
        e_tgt, _, _ = m.balance_residuals(torch.cat([enc.current.z.unsqueeze(1), enc.target_z], 1), roll.u,
                                          enc.current.ctx)
    assert e_res.abs().max() <= 1e-5 * H.abs().max()
    assert m_res.abs().max() <= 1e-5
    assert e_tgt.abs().max() > 10 * e_res.abs().max()  # the untrained encoder's targets do not follow it


def test_rollout_of_other_lengths_and_repeated_states(data):
    m = make("elwm", data)
    with torch.no_grad():
        st = m.encode(data.rgbd[:, : m.cfg.history], data.proprio[:, : m.cfg.history], data.meta).index(slice(0, 4))
        cand = torch.randn(4 * 5, 12, 2, generator=torch.Generator().manual_seed(0))
        motion = m.predict_motion(st.repeat_interleave(5), cand)
        roll_b = m.rollout(data)  # a WMBatch: encoded, rolled out under its own future commands
    assert motion.pose.shape == (20, 12, 3)
    assert roll_b.z.shape == (len(data), m.cfg.horizon, m.cfg.d_z)


def test_decoded_motion_is_invariant_to_a_global_latent_translation(data):
    m = make("elwm", data)
    with torch.no_grad():
        enc = m.encode_windows(data)
        roll = m.rollout(enc.current, m.future_actions(data))
        base = m.decode(enc.current, roll)
        shift = torch.zeros(m.cfg.d_z)
        shift[: m.cfg.n] = torch.tensor([0.5, -0.25]).repeat(m.cfg.q_points)
        st = replace(enc.current, z=enc.current.z + shift)
        moved = m.decode(st, replace(roll, z=roll.z + shift))
    assert torch.allclose(base.pose, moved.pose, atol=1e-4) and torch.allclose(base.twist, moved.twist, atol=1e-4)


def test_bad_batches_are_rejected(data):
    m = make("elwm", data)
    with pytest.raises(ArgumentError):
        m.encode_windows(replace(data, history=5))
    with pytest.raises(ArgumentError):
        m.encode_windows(replace(data, dt=0.2))
    with pytest.raises(ArgumentError):
        build_model("transformer", ELWMConfig())


@pytest.mark.parametrize("kind", KINDS)
def test_checkpoint_round_trip(kind, data, tmp_path):
    m = make(kind, data, seed=3)
    save_checkpoint(tmp_path / "run" / "checkpoint.pt", m, step=7, metrics={"loss": 1.5})
    raw = read_checkpoint(tmp_path / "run")
    assert raw["model"] == kind and raw["step"] == 7 and raw["metrics"] == {"loss": 1.5}
    back = load_checkpoint(tmp_path / "run")  # a folder resolves to its checkpoint.pt
    assert type(back) is type(m) and back.cfg == m.cfg
    with torch.no_grad():
        a = m.rollout(data).z
        b = back.rollout(data).z
    assert torch.equal(a, b)
    with pytest.raises(ArgumentError):
        load_checkpoint(tmp_path / "missing")


def _payload_cfg():
    return replace(quick_config()[0], payload_affine=True)


def _with_payload(data, kg):
    """The same windows with every robot's payload set to ``kg`` (the base mass kept)."""
    meta = data.meta.clone()
    meta[:, 0] = meta[:, 0] - meta[:, 1] + kg
    meta[:, 1] = kg
    return replace(data, meta=meta)


@pytest.mark.parametrize("kind", KINDS)
def test_with_payload_affine_no_network_reads_the_payload(kind, data):
    """``payload_affine``: the encoder, the control port's encoder and the decoders' context are the same for any
    payload (the payload ratio reaches the latent transition only), and the transition does depend on it."""
    m = make(kind, data, cfg=_payload_cfg())
    light, heavy = _with_payload(data, 0.0), _with_payload(data, 120.0)  # 120 kg: far past any training payload
    with torch.no_grad():
        a, b = m.encode_windows(light).current, m.encode_windows(heavy).current
        # equal to the base mass's round-off ((base + 120) - 120 in float32)
        same = lambda x, y: torch.allclose(x, y, rtol=1e-5, atol=1e-5)  # noqa: E731
        assert same(a.M, b.M) and same(a.meta_n, b.meta_n) and same(a.ctx, b.ctx)
        assert same(a.z[:, : m.cfg.n], b.z[:, : m.cfg.n])  # Q; P = G V does depend on the mass (ELWM)
        assert float(a.load.abs().max()) == 0.0 and float(b.load.min()) > 0.0
        acts = m.future_actions(data)
        assert same(m.control_input(a, acts), m.control_input(b, acts))
        ra, rb = m.rollout(a, acts).z, m.rollout(b, acts).z
    assert not torch.allclose(ra, rb, atol=1e-4)


def test_with_payload_affine_heavier_robots_accelerate_less_under_the_same_force():
    """With ``G = G_0 + lambda G_1`` (``G_1`` PSD), ``G^{-1}`` falls with the payload ratio for any weights: the
    same latent force ``F`` does less work from rest, ``F^T G^{-1} F`` (a heavier body accelerates less)."""
    from pcntf_warp._src.wm.structure import PortHamiltonian

    torch.manual_seed(0)
    cfg = _payload_cfg()
    ph = PortHamiltonian(cfg).double()
    g = torch.Generator().manual_seed(1)
    q = torch.randn(16, cfg.n, generator=g, dtype=torch.float64)
    ctx = torch.randn(16, cfg.slow_dim + cfg.meta_dim, generator=g, dtype=torch.float64)
    force = torch.randn(16, cfg.n, generator=g, dtype=torch.float64)
    speeds = []
    for lam in (0.0, 0.5, 1.0, 3.0):
        G = ph.inertia(q, torch.cat([ctx, torch.full((16, 1), lam, dtype=torch.float64)], -1))
        dv = torch.linalg.solve(G, force)
        speeds.append(float((force * dv).sum(-1).mean()))  # F^T G^{-1} F: the power of the force from rest
    assert all(a > b for a, b in zip(speeds, speeds[1:])), speeds


def test_payload_affine_rejects_a_payload_it_cannot_split(data):
    m = make("elwm", data, cfg=_payload_cfg())
    for meta_fix, word in ((lambda t: t[:, 1].fill_(-1.0), "payload_mass"),
                           (lambda t: t[:, 1].copy_(t[:, 0]), "mass_total")):
        meta = data.meta.clone()
        meta_fix(meta)
        with pytest.raises(ArgumentError, match=word):
            m.encode_windows(replace(data, meta=meta))


def test_payload_affine_keeps_the_capacity_match(data):
    cfg = _payload_cfg()
    e, g = build_model("elwm", cfg).num_parameters(), build_model("generic", cfg).num_parameters()
    assert abs(g - e) <= 0.02 * e
    assert build_model("elwm", cfg).num_parameters() > build_model("elwm", quick_config()[0]).num_parameters()
