"""Reference rows of the world-model benchmark: a proprioception-only MLP (the floor) and the same MLP given the
episode's true regime (the ceiling, an oracle with privileged information).

Neither has a latent state, images or a transition: from the history's proprioceptive vectors (``L x 7``), the
robot's meta-information and the ``H`` future commands it predicts the whole horizon at once (twist at
``t .. t+H``, body-frame step increments and step progress, composed into poses exactly as the world models'
decoders do, :func:`~.decoders.compose_increments`). The oracle also reads the regime vector
(``data.fields.REGIME_FIELDS``: payload, actuation delay, motor time constant, friction and rolling scales), which
no world model sees. A world model that cannot beat the floor has learned nothing from its structure or its
images; the gap between the floor and the ceiling is what knowing the physics is worth on a split.

Trained with the world models' standardised decoder loss (:func:`~.losses.decoder_loss`) on windows of
``history + horizon`` steps, bounded by steps; a checkpoint is a folder with ``reference.pt`` (state_dict,
:class:`ReferenceConfig`, training record).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from ..errors import ArgumentError, CheckpointError, DatasetError
from .decoders import Motion, compose_increments, motion_targets
from .encoder import Normalizer, mlp

REFERENCE_KINDS = ("mlp", "oracle")
REFERENCE_NAME = "reference.pt"


@dataclass
class ReferenceConfig:
    """A reference MLP and its training (sizes in steps of ``dt``)."""

    kind: str = "mlp"  # "mlp" (proprioception only) or "oracle" (+ the true regime)
    history: int = 8
    horizon: int = 32
    hidden: int = 256
    proprio_dim: int = 7
    meta_dim: int = 8
    action_dim: int = 2
    regime_dim: int = 5
    steps: int = 3000
    batch_size: int = 256
    lr: float = 1e-3
    weight_decay: float = 1e-4
    seed: int = 0

    def validate(self) -> "ReferenceConfig":
        if self.kind not in REFERENCE_KINDS:
            raise ArgumentError(f"reference kind must be one of {REFERENCE_KINDS}, got {self.kind!r}")
        if min(self.history, self.horizon, self.hidden, self.steps, self.batch_size) < 1:
            raise ArgumentError("history, horizon, hidden, steps and batch_size must be >= 1")
        return self


class ReferenceMLP(nn.Module):
    """Direct multi-step motion predictor (see the module docstring)."""

    def __init__(self, cfg: ReferenceConfig):
        super().__init__()
        self.cfg = cfg.validate()
        self.kind = cfg.kind
        self.norm = Normalizer(replace(_NormSizes(), horizon=cfg.horizon, proprio_dim=cfg.proprio_dim,
                                       meta_dim=cfg.meta_dim, action_dim=cfg.action_dim))
        self.register_buffer("regime_mean", torch.zeros(cfg.regime_dim))
        self.register_buffer("regime_std", torch.ones(cfg.regime_dim))
        d_in = cfg.history * cfg.proprio_dim + cfg.meta_dim + cfg.horizon * cfg.action_dim
        d_in += cfg.regime_dim if cfg.kind == "oracle" else 0
        self.net = mlp([d_in, cfg.hidden, cfg.hidden, 2 + cfg.horizon * 6])

    @torch.no_grad()
    def fit_normalizers(self, batch) -> None:
        self.norm.fit_motion(batch)
        r = batch.regime
        self.regime_mean.copy_(r.mean(0))
        self.regime_std.copy_(torch.maximum(r.std(0), 1e-3 + 0.05 * r.mean(0).abs()))

    def predict(self, batch, horizon: int | None = None) -> Motion:
        """The :class:`Motion` of the ``horizon`` (default: the trained one) steps after each window's history."""
        cfg, L = self.cfg, batch.history
        H = cfg.horizon if horizon is None else horizon
        if L < cfg.history or batch.horizon < H or H > cfg.horizon:
            raise ArgumentError(f"the reference MLP needs windows with history >= {cfg.history} and horizon >= {H} "
                                f"(at most {cfg.horizon}), got {L} and {batch.horizon}")
        n = len(batch)
        actions = batch.actions[:, L - 1 : L - 1 + H]
        if H < cfg.horizon:  # commands past the requested horizon cannot change it; hold the last one
            actions = torch.cat([actions, actions[:, -1:].expand(-1, cfg.horizon - H, -1)], 1)
        parts = [self.norm.normalize("proprio", batch.proprio[:, L - cfg.history : L]).flatten(1),
                 self.norm.normalize("meta", batch.meta), self.norm.normalize("action", actions).flatten(1)]
        if self.kind == "oracle":
            parts.append((batch.regime - self.regime_mean) / self.regime_std)
        out = self.net(torch.cat(parts, -1))
        norm = self.norm
        twist0, steps = out[:, :2], out[:, 2:].view(n, cfg.horizon, 6)[:, :H]
        twist = norm.twist_mean + norm.twist_std * torch.cat([twist0.unsqueeze(1), steps[..., :2]], 1)
        inc = norm.inc_mean + norm.inc_std * steps[..., 2:5]
        progress = norm.progress_scale * F.softplus(steps[..., 5])
        return Motion(twist=twist, increments=inc, progress=progress, pose=compose_increments(inc))

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters() if p.requires_grad)


@dataclass
class _NormSizes:
    """The sizes :class:`~.encoder.Normalizer` reads from a model configuration."""

    horizon: int = 32
    proprio_dim: int = 7
    meta_dim: int = 8
    action_dim: int = 2


def train_reference(train, cfg: ReferenceConfig, progress: bool = False) -> tuple[ReferenceMLP, dict]:
    """Fit a reference MLP on a window source (frame-less batches; windows of at least ``history + horizon``
    steps); returns the model (eval mode) and its training record."""
    import time

    from .losses import decoder_loss
    from .windows import as_windows

    cfg = cfg.validate()
    train = as_windows(train)
    if train.horizon < cfg.horizon or train.history < cfg.history:
        raise ArgumentError(f"reference training needs windows of history >= {cfg.history} and horizon >= "
                            f"{cfg.horizon}, got {train.history} and {train.horizon}")
    probe = train.batch(np.arange(1), frames=False)
    cfg = replace(cfg, proprio_dim=probe.proprio.shape[-1], meta_dim=probe.meta.shape[-1],
                  action_dim=probe.actions.shape[-1], regime_dim=probe.regime.shape[-1])
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        model = ReferenceMLP(cfg)
    everything = train.batch(np.arange(len(train)), frames=False)  # motion fields only: a few MB
    model.fit_normalizers(everything.index(slice(0, 4096)))
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    gen = torch.Generator().manual_seed(cfg.seed + 1)
    targets = motion_targets(everything, cfg.horizon)
    start, losses = time.monotonic(), []
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=cfg.steps, desc=f"train {cfg.kind}", unit="step")
    model.train()
    for step in range(cfg.steps):
        idx = torch.randint(len(everything), (min(cfg.batch_size, len(everything)),), generator=gen)
        for g in opt.param_groups:
            g["lr"] = cfg.lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * step / cfg.steps)))
        pred = model.predict(everything.index(idx))
        tgt = Motion(**{k: getattr(targets, k)[idx] for k in ("twist", "increments", "progress", "pose")})
        loss, _ = decoder_loss(pred, tgt, model.norm)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(loss.item())
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    model.eval()
    record = {"steps": cfg.steps, "final_loss": float(np.mean(losses[-50:])), "elapsed_s": time.monotonic() - start,
              "params": model.num_parameters(), "windows": len(everything)}
    return model, record


def save_reference(folder, model: ReferenceMLP, record: dict) -> Path:
    """Write ``folder/reference.pt`` atomically (the folder is created)."""
    from ..io import atomic_path

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / REFERENCE_NAME
    with atomic_path(path, suffix=".pt") as tmp:
        torch.save({"format": "pcntf-reference-mlp", "config": asdict(model.cfg), "state_dict": model.state_dict(),
                    "record": record}, tmp)
    return path


def load_reference(path, expect: str | None = None, label: str = "reference") -> ReferenceMLP:
    """A reference MLP from ``path`` (its folder or ``reference.pt``), with a clear error naming the file."""
    p = Path(path)
    p = p / REFERENCE_NAME if p.is_dir() else p
    if not p.is_file():
        raise CheckpointError(f"{label}: {str(p)!r} does not exist (train it with `pcntf bench wm`)")
    try:
        data = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - truncated file, foreign pickle, zip errors
        raise CheckpointError(f"{label}: {str(p)!r} cannot be read ({type(exc).__name__})") from None
    if not isinstance(data, dict) or data.get("format") != "pcntf-reference-mlp":
        raise CheckpointError(f"{label}: {str(p)!r} is not a reference-MLP checkpoint")
    cfg = ReferenceConfig(**{k: v for k, v in data["config"].items() if k in ReferenceConfig.__dataclass_fields__})
    if expect is not None and cfg.kind != expect:
        raise CheckpointError(f"{label}: {str(p)!r} holds a {cfg.kind!r} reference, expected {expect!r}")
    model = ReferenceMLP(cfg)
    try:
        model.load_state_dict(data["state_dict"])
    except RuntimeError as exc:
        raise CheckpointError(f"{label}: {str(p)!r} does not match its configuration ({str(exc).splitlines()[0]})"
                              ) from None
    return model.eval()


@dataclass
class SimulatorReferenceConfig:
    """The simulator row's horizon [steps of ``dt``] (it predicts any horizon the windows hold)."""

    horizon: int = 32


class SimulatorReference:
    """The ceiling that extrapolates: the Warp simulator itself, under each episode's true regime, in the episode's
    scene, from the window's recorded pose and twist and the recorded commands before it (what the actuation delay
    reaches back to), open loop under the window's future commands.

    Privileged far beyond the oracle MLP: it knows the scene, the regime and the physics, so nothing it predicts
    depends on having seen similar regimes in training. It is not exact: the dataset records pose and twist, not the
    wheel speeds, the servo references or the lateral slip. These are estimated from the history: the simulator
    starts ``L - 1 - D`` steps before ``t`` (``D`` the command history a delay needs) from the recorded pose and
    twist with the wheels rolling at their servo references (:func:`~pcntf_warp._src.sim.params.initial_state`),
    runs the recorded commands up to ``t``, and keeps that internal state under the recorded pose, forward speed and
    yaw rate at ``t``. Replaying a whole episode from its start reproduces it to float32 round-off; from the
    recorded state alone the yaw-rate error one step ahead is about 0.07 rad/s, after the 4-step warm-up about 0.01
    (extrapolated actuation). No parameters, nothing trained; ``root`` is the dataset (manifest and ``scenes/``).
    """

    kind = "simulator"

    def __init__(self, root, horizon: int = 32, threads: int | None = None):
        from ..data.store import load_dataset_scenes, load_manifest, scene_path
        from ..env.vector import history_for
        from ..sim.config import SimConfig
        from ..sim.worlds import WorldStack

        manifest = load_manifest(root)
        missing = [str(scene_path(root, n)) for n in manifest["config"]["scenes"] if not scene_path(root, n).is_file()]
        if missing:
            raise DatasetError(f"the simulator row needs the dataset's scenes; {missing[0]!r} does not exist"
                               f"{f' (and {len(missing) - 1} more)' if len(missing) > 1 else ''}; regenerate the "
                               "dataset, or leave the row out (pcntf eval wm --no-simulator)")
        self.cfg = SimulatorReferenceConfig(horizon=horizon)
        self.scenes = load_dataset_scenes(root, manifest)
        self.worlds = WorldStack([s.grid for s in self.scenes])
        self.sim = SimConfig()
        if abs(float(manifest["dt"]) - self.sim.dt) > 1e-9:
            raise ArgumentError(f"the dataset at {str(root)!r} has dt {manifest['dt']}, the simulator's control "
                                f"period is {self.sim.dt}")
        self.history = history_for([c[1] for c in manifest["config"]["configs"]], self.sim.dt)
        self.threads = threads

    def to(self, device) -> "SimulatorReference":
        return self  # the simulator runs on the CPU; its predictions are torch tensors on the CPU

    def num_parameters(self) -> int:
        return 0

    def predict(self, batch, horizon: int | None = None) -> Motion:
        """The simulated :class:`Motion` of the ``horizon`` (default: the windows') steps after each window's
        history."""
        from ..env.vector import Regime
        from ..sim.params import initial_state
        from ..sim.rollout import simulate
        from .decoders import simulated_motion

        L = batch.history
        H = batch.horizon if horizon is None else horizon
        if L <= self.history or batch.horizon < H:
            raise ArgumentError(f"the simulator reference needs windows with history > {self.history} and horizon "
                                f">= {H}, got {L} and {batch.horizon}")
        t, start = L - 1, self.history  # the warm-up starts where the window holds the commands a delay needs
        world = batch.scene_id.numpy().astype(np.int32)
        regimes = [Regime.from_vector(r) for r in batch.regime.numpy()]
        robots = [r.robot(self.scenes[s].robot) for r, s in zip(regimes, world)]
        params = np.stack([r.params(self.scenes[s].robot) for r, s in zip(regimes, world)])
        pose, twist, actions = batch.pose.double().numpy(), batch.twist.numpy(), batch.actions.numpy()
        run = lambda a, b, state0: simulate(self.worlds, world, params, actions[:, a:b],  # noqa: E731
                                            prev_command=actions[:, a - self.history : a], state0=state0,
                                            config=self.sim, threads=self.threads)
        state = np.stack([initial_state(*p, v, w, robot=rb) for p, (v, w), rb in zip(pose[:, start],
                                                                                      twist[:, start], robots)])
        if start < t:
            state = _with_recorded_motion(run(start, t, state).states[:, -1], pose[:, t], twist[:, t])
        # the heading continues the recorded (unwrapped) one of the start state, so relative headings need no wrap
        return simulated_motion(torch.as_tensor(run(t, t + H, state).substates), self.sim.substeps)


def _with_recorded_motion(state: np.ndarray, pose: np.ndarray, twist: np.ndarray) -> np.ndarray:
    """Simulator states ``[N, 10]`` moved to the recorded ``pose [N, 3]`` with the recorded forward speed and yaw
    rate ``twist [N, 2]``, keeping their lateral slip (in the body frame), wheel speeds and servo references."""
    out = state.copy()
    psi0 = state[:, 2]
    lateral = -np.sin(psi0) * state[:, 3] + np.cos(psi0) * state[:, 4]
    psi, v = pose[:, 2], twist[:, 0]
    out[:, :3] = pose
    out[:, 3] = np.cos(psi) * v - np.sin(psi) * lateral
    out[:, 4] = np.sin(psi) * v + np.cos(psi) * lateral
    out[:, 5] = twist[:, 1]
    return out
