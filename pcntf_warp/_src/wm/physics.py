"""The planner-facing physics decoders of a frozen world model: the physics-conditioned speed ``s_eff(x)``, the
traversal delay ``dT_WM >= 0`` and the consequence summary ``rho`` (tracking error, slip fraction, contact).

**Speed** (the paper's physics latent decoder). ``s_eff(x; zeta_t, mu_r)`` from the world model's context
``[M, mu_r]`` at ``t`` and what the robot observes at ``x`` on its map: the material class of the ground there
(one-hot), the material classes present within ``NEARBY`` [m] (a stop may slide onto them) and the clearance to
the nearest obstacle. Never the ground-truth friction, rolling resistance, delay or lag. Supervised with a Huber
loss on the simulator's physics-speed envelope ``s*`` (:func:`~pcntf_warp._src.sim.speed.effective_speed_grid`
under the episode's regime: payload, delay, motor time constant, friction and rolling scales) at random free cells
of the episode's scene. ``s_eff`` is bounded to ``(0, max_speed]`` by a sigmoid.

**Consequences of a candidate** (from the latent rollout of its ``K`` commands): ``dT_WM`` [s], the extra time the
executed progress costs against the commanded progress, ``K dt max(0, 1 - P_exec / P_cmd)`` with ``P_cmd`` the
commanded path length ``sum |v_cmd| dt`` and ``P_exec`` the executed one; ``tracking`` [m/s], the RMS of the body
speed minus the commanded speed; ``slip`` in [0, 1], slip dissipation over actuator work; ``contact``, the
probability that the robot touches an obstacle within the horizon (logistic).

The world model stays frozen (its latents are computed once); only the decoders train. The same decoders on the
generic world model's latents are the comparison the benchmark issue asks for.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from ..errors import ArgumentError
from .encoder import mlp

#: Radius [m] within which the materials present are an input of the speed decoder.
NEARBY = 1.0


def material_classes(grid) -> np.ndarray:
    """``[ny, nx]`` the class of each cell's ground in the library's material table (``MATERIALS`` order, the same
    class in every scene), ``len(MATERIALS)`` for a material the library does not know, -1 for no ground."""
    from ..scenes.materials import MATERIALS

    names = list(MATERIALS)
    table = np.array([names.index(m.name) if m.name in names else len(names) for m in grid.materials] + [-1])
    return table[np.where(grid.material >= 0, grid.material, len(grid.materials))]


def _n_material_classes() -> int:
    from ..scenes.materials import MATERIALS

    return len(MATERIALS) + 1


#: Material classes the speed decoder distinguishes: the library's, plus one for any other material.
N_MATERIAL_CLASSES = _n_material_classes()


def speed_inputs(grid, footprint_radius: float, cells=None):
    """What the speed decoder observes at the free cells of ``grid`` (a scene's or the online map's): ``(cell
    indices [F, 2] (iy, ix), material one-hot [F, m], nearby multi-hot [F, m], clearance [F] [m])``; ``cells``
    (``[F, 2]``) picks the cells, default all free ones."""
    from ..sim.speed import min_filter

    classes = material_classes(grid)
    free = np.argwhere(grid.free) if cells is None else np.asarray(cells)
    m = N_MATERIAL_CLASSES
    mat = np.eye(m, dtype=np.float32)[np.clip(classes[free[:, 0], free[:, 1]], 0, None)]
    r = int(np.ceil(NEARBY / grid.resolution))
    near = np.stack([-min_filter(-(classes == k).astype(np.float32), r) for k in range(m)], -1)[free[:, 0], free[:, 1]]
    clearance = np.clip(grid.sdf[free[:, 0], free[:, 1]] - footprint_radius, 0.0, None)
    return free, mat, near.astype(np.float32), clearance.astype(np.float32)


@dataclass
class PhysicsDecoderConfig:
    hidden: int = 128
    steps: int = 2000
    batch_windows: int = 128
    cells_per_window: int = 16
    lr: float = 2e-3
    huber_delta: float = 0.05  # [m/s]
    seed: int = 0


def consequence_targets(batch, horizon: int) -> dict:
    """Ground truth of the consequence heads for the ``horizon`` steps after each window's history (tensors
    ``[N]``): ``dT`` [s], ``tracking`` [m/s], ``slip`` [-], ``contact`` in {0, 1}."""
    L, dt = batch.history, batch.dt
    cmd_v = batch.actions[:, L - 1 : L - 1 + horizon, 0]
    p_cmd = cmd_v.abs().sum(1) * dt
    p_exec = batch.progress[:, L : L + horizon].sum(1)
    d_t = horizon * dt * torch.clamp(1.0 - p_exec / p_cmd.clamp_min(1e-3), min=0.0)
    d_t = torch.where(p_cmd > 1e-3, d_t, torch.zeros_like(d_t))
    v = batch.twist[:, L : L + horizon, 0]
    tracking = (v - cmd_v).square().mean(1).sqrt()
    e = batch.energy[:, L - 1 : L - 1 + horizon]
    slip = e[..., 1].sum(1) / e[..., 0].sum(1).clamp_min(1e-3)
    contact = (batch.contact[:, L - 1 : L - 1 + horizon].amax(1) > 0).float()
    return {"dT": d_t, "tracking": tracking, "slip": slip.clamp(0.0, 1.0), "contact": contact}


class PhysicsDecoders(nn.Module):
    """``s_eff`` and the consequence heads on a frozen world model's latents (see the module docstring)."""

    def __init__(self, ctx_dim: int, latent_dim: int, n_materials: int, max_speed: float,
                 cfg: PhysicsDecoderConfig = PhysicsDecoderConfig()):
        super().__init__()
        self.cfg, self.n_materials = cfg, n_materials
        self.ctx_dim, self.latent_dim = int(ctx_dim), int(latent_dim)
        self.register_buffer("max_speed", torch.tensor(float(max_speed)))
        self.speed_net = mlp([ctx_dim + 2 * n_materials + 1, cfg.hidden, cfg.hidden, 1])
        # the consequence heads read the context, the latent at t and at t+K, and the mean commanded speed
        self.consequence_net = mlp([ctx_dim + 2 * latent_dim + 2, cfg.hidden, cfg.hidden, 4])

    def speed(self, ctx: torch.Tensor, material: torch.Tensor, nearby: torch.Tensor,
              clearance: torch.Tensor) -> torch.Tensor:
        """``s_eff [N]`` [m/s] for contexts ``ctx [N, c]``, material one-hots ``[N, m]``, nearby multi-hots
        ``[N, m]`` and clearances ``[N]`` [m] (clipped at 2 m)."""
        x = torch.cat([ctx, material, nearby, clearance.clamp(0.0, 2.0).unsqueeze(-1)], -1)
        return self.max_speed * torch.sigmoid(self.speed_net(x).squeeze(-1))

    def consequences(self, ctx, z0, z1, cmd) -> dict:
        """Heads for rollouts from ``z0 [N, d]`` to ``z1 [N, d]`` under commands ``cmd [N, K, 2]``."""
        x = torch.cat([ctx, z0, z1, cmd[..., 0].abs().mean(1, keepdim=True), cmd[..., 1].abs().mean(1, keepdim=True)],
                      -1)
        out = self.consequence_net(x)
        return {"dT": F.softplus(out[:, 0]), "tracking": F.softplus(out[:, 1]), "slip": torch.sigmoid(out[:, 2]),
                "contact_logit": out[:, 3]}


class SceneSpeeds:
    """The per-cell inputs and the ``s*`` targets of the speed decoder for the scenes of a dataset, cached per
    (scene, config, surface)."""

    def __init__(self, root, manifest: dict):
        from ..data.store import load_dataset_scenes

        self.cfg = manifest["config"]
        self.scenes = load_dataset_scenes(root, manifest)
        self.n_materials = N_MATERIAL_CLASSES
        self._targets: dict = {}
        self._inputs: dict = {}

    def inputs(self, scene_id: int):
        """``(free cell indices [F, 2] (iy, ix), material one-hot [F, m], nearby multi-hot [F, m], clearance [F])``."""
        if scene_id not in self._inputs:
            scene = self.scenes[scene_id]
            self._inputs[scene_id] = speed_inputs(scene.grid, scene.robot.footprint_radius)
        return self._inputs[scene_id]

    def targets(self, scene_id: int, config_id: int, surface_id: int) -> np.ndarray:
        """``s*`` at the free cells of :meth:`inputs` under the regime."""
        key = (scene_id, config_id, surface_id)
        if key not in self._targets:
            from ..sim.speed import effective_speed_grid

            scene = self.scenes[scene_id]
            payload, delay, tau = self.cfg["configs"][config_id]
            mu, crr = self.cfg["surfaces"][surface_id]
            robot = scene.robot.with_(payload_mass=payload, actuation_delay=delay, motor_time_constant=tau)
            s = effective_speed_grid(scene.grid, robot, friction_scale=mu, rolling_scale=crr)
            free = self.inputs(scene_id)[0]
            self._targets[key] = s[free[:, 0], free[:, 1]]
        return self._targets[key]


@torch.no_grad()
def window_latents(model, windows, batch_size: int = 128) -> dict:
    """The frozen model's ``ctx = [M, mu_r]``, ``z_t``, ``z_{t+K}`` (a rollout of the window's commands) and the
    commands, plus the labels, for every window of a source."""
    from .windows import as_windows

    windows = as_windows(windows)
    model.eval()
    out = {k: [] for k in ("ctx", "z0", "z1", "cmd", "scene_id", "config_id", "surface_id", "regime")}
    targets = []
    K = model.cfg.horizon
    for s in range(0, len(windows), batch_size):
        b = windows.batch(np.arange(s, min(len(windows), s + batch_size)))
        L = b.history
        state = model.encode(b.rgbd[:, :L], b.proprio[:, :L], b.meta)
        cmd = b.actions[:, L - 1 : L - 1 + K]
        roll = model.rollout(state, cmd)
        out["ctx"].append(state.ctx)
        out["z0"].append(state.z)
        out["z1"].append(roll.z[:, -1])
        out["cmd"].append(cmd)
        for k in ("scene_id", "config_id", "surface_id", "regime"):
            out[k].append(getattr(b, k))
        targets.append(consequence_targets(b, K))
    res = {k: torch.cat(v) for k, v in out.items()}
    res.update({k: torch.cat([t[k] for t in targets]) for k in targets[0]})
    return res


def _speed_batch(lat: dict, speeds: SceneSpeeds, idx: np.ndarray, cells: int, rng: np.random.Generator):
    ctx, mat, near, clear, tgt = [], [], [], [], []
    for i in idx:
        sid, cid, gid = (int(lat[k][i]) for k in ("scene_id", "config_id", "surface_id"))
        free, m, n, c = speeds.inputs(sid)
        s = speeds.targets(sid, cid, gid)
        j = rng.integers(0, len(free), size=cells)
        ctx.append(lat["ctx"][i].expand(cells, -1))
        mat.append(torch.from_numpy(m[j]))
        near.append(torch.from_numpy(n[j]))
        clear.append(torch.from_numpy(c[j]))
        tgt.append(torch.from_numpy(s[j]))
    return (torch.cat(ctx), torch.cat(mat), torch.cat(near), torch.cat(clear)), torch.cat(tgt)


def train_physics_decoders(lat: dict, speeds: SceneSpeeds, max_speed: float,
                           cfg: PhysicsDecoderConfig = PhysicsDecoderConfig()) -> PhysicsDecoders:
    """Fit :class:`PhysicsDecoders` on the latents of :func:`window_latents` (training windows)."""
    if len(lat["ctx"]) < 2:
        raise ArgumentError("physics decoders need at least two training windows")
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        dec = PhysicsDecoders(lat["ctx"].shape[1], lat["z0"].shape[1], speeds.n_materials, max_speed, cfg)
    opt = torch.optim.AdamW(dec.parameters(), lr=cfg.lr, weight_decay=1e-4)
    rng = np.random.default_rng(cfg.seed)
    scale = {k: lat[k].std().clamp_min(1e-3) for k in ("dT", "tracking")}
    n = len(lat["ctx"])
    for step in range(cfg.steps):
        for g in opt.param_groups:
            g["lr"] = cfg.lr * (0.05 + 0.95 * 0.5 * (1 + np.cos(np.pi * step / cfg.steps)))
        idx = rng.integers(0, n, size=min(cfg.batch_windows, n))
        x, target = _speed_batch(lat, speeds, idx, cfg.cells_per_window, rng)
        loss = F.huber_loss(dec.speed(*x), target, delta=cfg.huber_delta) / cfg.huber_delta
        it = torch.as_tensor(idx)
        c = dec.consequences(lat["ctx"][it], lat["z0"][it], lat["z1"][it], lat["cmd"][it])
        loss = loss + F.huber_loss(c["dT"] / scale["dT"], lat["dT"][it] / scale["dT"])
        loss = loss + F.huber_loss(c["tracking"] / scale["tracking"], lat["tracking"][it] / scale["tracking"])
        loss = loss + F.mse_loss(c["slip"], lat["slip"][it]) * 100.0
        loss = loss + F.binary_cross_entropy_with_logits(c["contact_logit"], lat["contact"][it])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    return dec.eval()


@torch.no_grad()
def evaluate_physics_decoders(dec: PhysicsDecoders, lat: dict, speeds: SceneSpeeds, cells: int = 64,
                              seed: int = 1) -> dict:
    """``s_eff`` against ``s*`` (MAE [m/s], median relative error, over ``cells`` random free cells per window)
    and the consequence heads' errors, plus the decoded and true mean speed per payload and per friction scale
    (how the decoded speed moves with the regime)."""
    rng = np.random.default_rng(seed)
    idx = np.arange(len(lat["ctx"]))
    pred, true, payload, friction = [], [], [], []
    for s in range(0, len(idx), 64):
        chunk = idx[s : s + 64]
        x, t = _speed_batch(lat, speeds, chunk, cells, rng)
        pred.append(dec.speed(*x))
        true.append(t)
        payload.append(lat["regime"][chunk, 0].repeat_interleave(cells))
        friction.append(lat["regime"][chunk, 3].repeat_interleave(cells))
    p, t = torch.cat(pred).double(), torch.cat(true).double()
    pay, fr = torch.cat(payload), torch.cat(friction)
    c = dec.consequences(lat["ctx"], lat["z0"], lat["z1"], lat["cmd"])
    out = {
        "s_eff_mae": (p - t).abs().mean().item(),
        "s_eff_rel_error_median": ((p - t).abs() / t.clamp_min(1e-3)).median().item(),
        "s_eff_bias": (p - t).mean().item(),
        "dT_mae": (c["dT"] - lat["dT"]).abs().mean().item(),
        "dT_mean": lat["dT"].mean().item(),
        "tracking_mae": (c["tracking"] - lat["tracking"]).abs().mean().item(),
        "slip_mae": (c["slip"] - lat["slip"]).abs().mean().item(),
        "contact_brier": (torch.sigmoid(c["contact_logit"]) - lat["contact"]).square().mean().item(),
        "contact_rate": lat["contact"].mean().item(),
        "by_payload": {f"{v:g}": {"decoded": p[pay == v].mean().item(), "true": t[pay == v].mean().item()}
                       for v in sorted(set(pay.tolist()))},
        "by_friction_scale": {f"{v:g}": {"decoded": p[fr == v].mean().item(), "true": t[fr == v].mean().item()}
                              for v in sorted(set(fr.tolist()))},
        "windows": len(idx),
    }
    return out


def save_physics_decoders(path, dec: PhysicsDecoders, world_model: str, meta: dict | None = None) -> None:
    """Write the decoders (state_dict, configuration, dimensions, the world model they read, and ``meta``: e.g. what
    they were fine-tuned from) atomically."""
    from ..io import atomic_path

    dims = dict(ctx_dim=dec.ctx_dim, latent_dim=dec.latent_dim, n_materials=dec.n_materials,
                max_speed=float(dec.max_speed))
    with atomic_path(path) as tmp:
        torch.save({"kind": "physics_decoders", "config": asdict(dec.cfg), "dims": dims,
                    "state_dict": dec.state_dict(), "world_model": str(world_model), "meta": dict(meta or {})}, tmp)


def load_physics_decoders(path, label: str = "--physics") -> PhysicsDecoders:
    """Read decoders written by :func:`save_physics_decoders` (``label`` names the option in errors)."""
    from pathlib import Path

    from ..errors import CheckpointError

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{label}: no physics-decoder checkpoint at {path}")
    try:
        ck = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:
        raise CheckpointError(f"{label}: {path} is not a readable torch checkpoint ({exc})") from None
    if not isinstance(ck, dict) or ck.get("kind") != "physics_decoders" or "dims" not in ck:
        raise CheckpointError(f"{label}: {path} is not a physics-decoder checkpoint (written by "
                              "train/train_physics_decoders.py)")
    d = ck["dims"]
    dec = PhysicsDecoders(d["ctx_dim"], d["latent_dim"], d["n_materials"], d["max_speed"],
                          PhysicsDecoderConfig(**ck["config"]))
    try:
        dec.load_state_dict(ck["state_dict"])
    except RuntimeError as exc:
        raise CheckpointError(f"{label}: {path} does not match the decoder architecture ({exc})") from None
    return dec.eval()


def decoder_config_dict(cfg: PhysicsDecoderConfig) -> dict:
    return asdict(cfg)
