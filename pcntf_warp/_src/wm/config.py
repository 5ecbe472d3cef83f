"""Configuration dataclasses of the world models and their training, with quick and default presets.

:class:`ELWMConfig` describes the architecture shared by ELWM and the Generic WM (the Generic WM reuses the
encoder, control encoder and decoders and replaces only the transition), :class:`TrainConfig` the objective and
the optimiser. Both are plain dataclasses so that checkpoints can store them with :func:`dataclasses.asdict`
and rebuild them with :func:`config_from_dict`.

Presets: ``quick`` trains in seconds (tests, smoke runs); ``default`` takes about 15 minutes on 2 CPU cores.
Training is bounded by its step count only, so a run is reproducible on a loaded machine; a wall-clock limit is
opt-in (``TrainConfig.max_minutes``, ``--max-minutes``) and a run it cuts is marked ``truncated_by_time_limit``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

from ..errors import ArgumentError


@dataclass
class ELWMConfig:
    """Architecture of the world models (ELWM and Generic WM).

    Latent layout: ``M`` has ``slow_dim`` entries; ``Q`` and ``P`` (Generic WM: ``V``) have ``n = 2 * q_points``
    entries each, ``Q`` being read as ``q_points`` points in a latent plane so that a global translation is a
    2-D shift of all points; ``Z = [Q, P]`` has ``d_z = 2 n`` entries.
    """

    history: int = 8  # L, history steps the encoder sees
    horizon: int = 8  # K, future steps predicted (K * dt = 0.8 s)
    dt: float = 0.1  # control period [s]; the latent time unit is the second
    image_hw: tuple[int, int] = (24, 32)
    proprio_dim: int = 7
    meta_dim: int = 8
    action_dim: int = 2
    # latent sizes
    slow_dim: int = 8  # M
    q_points: int = 4  # Q = q_points planar points, n = 2 * q_points
    control_dim: int = 8  # u = E_u(a, o, mu_r); B u is a rank-m separable force, so m bounds its expressivity
    # commands before a_k the control port sees (a_{k-1} .. a_{k-D}): D dt = 0.3 s covers actuation delays up
    # to 0.3 s (a longer delay cannot be represented by the port; the dataset's longest is 0.3 s)
    command_history: int = 3
    # the port also reads the slow context M: u_k = E_u(a_k .. a_{k-D}, o_t, mu_r, M). Which of the D + 1 commands
    # drives the wheels now is the episode's actuation delay, which only M can know (mu_r does not hold it)
    port_sees_m: bool = False
    # payload structure (beyond the paper): no network reads the payload; it enters the port-Hamiltonian system as
    # the ratio lambda = payload / base mass, with G = G_0 + lambda G_1 and R = R_0 + lambda R_1 (G_1, R_1 PSD, from
    # the same networks), as the body's inertia and the rolling resistance (proportional to the normal force) do.
    # The networks see the base mass in place of the total and a zero payload, and the dissipation and port read
    # P / (1 + lambda) (a momentum per unit of relative mass); so a payload outside the training range moves no
    # network input out of its range, and the dynamics extrapolate in the mass as the structure says
    payload_affine: bool = False
    # encoder
    conv_channels: tuple[int, ...] = (16, 32, 32)
    frame_features: int = 32  # per-frame image feature size
    proprio_features: int = 32  # per-frame proprio feature size
    encoder_hidden: int = 128
    # port-Hamiltonian structure (all smooth tanh MLPs with two hidden layers)
    structure_hidden: int = 64
    control_hidden: int = 32
    inertia_eps: float = 1e-2  # G = L L^T + eps I
    inertia_depends_on_q: bool = True  # G(M, mu_r, c) with c = rho(Q): non-separable H, as in the paper
    dissipation_rank: int = 0  # columns of A in R = A A^T; 0 means n (full rank possible)
    # discrete-gradient integrator
    quad_nodes: int = 4  # Gauss-Legendre nodes of the AVF integral (exact for polynomial H of degree <= 7)
    substeps: int = 1  # integrator steps per control step
    fp_max_iters: int = 30  # fixed-point iterations without gradient, at most
    fp_rtol: float = 1e-6  # stop when |dz|_inf <= fp_rtol * (1 + |z|_inf)
    # final iterations with gradient (truncated Neumann series of the implicit gradient): 1 biased training enough
    # to cost 0.8 s / 3.2 s motion NRMSE 0.235 / 0.374 against 0.220 / 0.325 with 4 (800-step runs); without the
    # energy tie 2 and 4 gave the same (0.214 / 0.283 and 0.284)
    fp_grad_iters: int = 2
    fp_precondition: bool = True  # quasi-Newton step with the kinetic/dissipative part of the Jacobian
    # decoders
    decoder_hidden: int = 64
    decode_from_velocity: bool = True  # decoders read V (ELWM: G^{-1} P) rather than the second half of Z
    # Generic WM transition width; 0 = chosen so that the parameter count matches ELWM's
    generic_hidden: int = 0

    @property
    def n(self) -> int:
        """Size of Q (and of P)."""
        return 2 * self.q_points

    @property
    def d_z(self) -> int:
        return 2 * self.n

    @property
    def load_dim(self) -> int:
        """Width of the payload ratio ``lambda`` in the structure's context (1 with ``payload_affine``, else 0)."""
        return 1 if self.payload_affine else 0

    def validate(self) -> "ELWMConfig":
        if self.history < 1 or self.horizon < 1:
            raise ArgumentError(f"history and horizon must be >= 1, got {self.history}, {self.horizon}")
        if self.dt <= 0 or self.substeps < 1:
            raise ArgumentError(f"dt must be > 0 and substeps >= 1, got {self.dt}, {self.substeps}")
        if self.quad_nodes < 1 or self.fp_grad_iters < 0 or self.fp_max_iters < 0:
            raise ArgumentError("quad_nodes >= 1, fp_grad_iters >= 0 and fp_max_iters >= 0 are required")
        if self.fp_grad_iters + self.fp_max_iters < 1:
            raise ArgumentError("the fixed-point solve needs at least one iteration")
        if self.command_history < 1 or self.command_history > self.history:
            raise ArgumentError(f"command_history must be in [1, history={self.history}], got {self.command_history}")
        if self.q_points < 1:
            raise ArgumentError(f"q_points must be >= 1, got {self.q_points}")
        for name in ("port_sees_m", "payload_affine"):
            if not isinstance(getattr(self, name), bool):
                raise ArgumentError(f"{name} must be True or False, got {getattr(self, name)!r}")
        return self


@dataclass
class TrainConfig:
    """Objective and optimisation.

    Loss = ``lambda_pred`` * prediction + ``lambda_sig`` * SIGReg + ``lambda_dec`` * decoder loss
    + ``lambda_slow`` * slow-M drift + ``lambda_phys`` * physical energy loss (ELWM only)
    + ``lambda_regime`` * how badly ``M`` linearly encodes the non-input regime values
    (+ ``lambda_energy`` * target energy residual + ``lambda_momentum`` * target momentum residual, both 0 by
    default: putting them in the loss is the paper's ablation). See :mod:`.losses` for each term.
    """

    steps: int = 2500
    batch_size: int = 48
    lr: float = 1e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 100
    grad_clip: float = 1.0
    horizon_gamma: float = 1.0  # w_k proportional to gamma^(k-1), normalised to mean 1
    lambda_pred: float = 1.0  # weight of the future-latent prediction term
    lambda_sig: float = 0.05
    sig_slices: int = 256
    sig_on: str = "current"  # SIGReg on the "current" latents only, or on "all" (current, targets, rollout)
    # prediction error over the targets' per-dimension variance (an NMSE); off: with unclipped targets it dwarfed the
    # decoder loss at the start, gradient clipping then starved the decoders and training stalled (measured)
    normalized_prediction: bool = False
    lambda_dec: float = 1.0
    lambda_slow: float = 0.1  # M is an episode constant: its drift over the K + 1 histories of a window
    # ELWM: c dH, c y^T u h, c gbar^T R gbar h against the simulated KE change, work, losses; off by default: at 0.1
    # it cost motion NRMSE (0.8 s / 3.2 s 0.220 / 0.325 against 0.214 / 0.284, 800-step runs with four gradient
    # iterations) for a kinetic-energy NRMSE of 0.79 against 1.00 (target 0.1); the ``phys_tie`` ablation row of
    # ``pcntf bench wm`` turns it on
    lambda_phys: float = 0.0
    # privileged supervision of M with the episode's delay, motor time constant, friction and rolling scales
    # (losses.regime_decodability; beyond the paper)
    lambda_regime: float = 0.0
    decoder_to_encoder: bool = True  # decoder-loss gradients reach the rollout and the encoder
    stop_grad_targets: bool = False  # LeWorldModel style: no stop-gradient on the same-encoder targets
    lambda_energy: float = 0.0
    lambda_momentum: float = 0.0
    eval_every: int = 100
    val_windows: int = 256  # validation windows evaluated at each evaluation (a fixed subset)
    select_on: str = "motion_nrmse"  # validation metric the checkpoint is selected on (or "loss")
    # checkpoints whose validation rollout energy residual (per window the largest step residual over the largest
    # |H|, averaged over windows: the README's definition) exceeds this are not selected
    select_max_energy_residual: float = 1e-6
    seed: int = 0
    device: str = "cpu"
    threads: int = 0  # torch intra-op threads while training (restored afterwards); 0 = leave torch's default
    workers: int = 0  # DataLoader worker processes cutting the windows; 0 = in the training process
    max_minutes: float | None = None  # opt-in wall-clock limit; a run it cuts is marked truncated_by_time_limit
    progress: bool = True  # tqdm progress bar

    def validate(self) -> "TrainConfig":
        if self.steps < 1 or self.batch_size < 2:
            raise ArgumentError(f"steps >= 1 and batch_size >= 2 are required, got {self.steps}, {self.batch_size}")
        if self.select_on not in ("motion_nrmse", "loss"):
            raise ArgumentError(f"select_on must be 'motion_nrmse' or 'loss', got {self.select_on!r}")
        if self.sig_on not in ("current", "all"):
            raise ArgumentError(f"sig_on must be 'current' or 'all', got {self.sig_on!r}")
        negative = [name for name in ("lambda_pred", "lambda_sig", "lambda_dec", "lambda_slow", "lambda_phys",
                                      "lambda_regime") if getattr(self, name) < 0]
        if negative:
            got = ", ".join(f"{n}={getattr(self, n)!r}" for n in negative)
            raise ArgumentError(f"loss weights must be >= 0, got {got}")
        if self.lr <= 0 or self.eval_every < 1 or self.val_windows < 2:
            raise ArgumentError("lr > 0, eval_every >= 1 and val_windows >= 2 are required")
        if self.max_minutes is not None and not (isinstance(self.max_minutes, (int, float))
                                                 and math.isfinite(self.max_minutes) and self.max_minutes > 0):
            raise ArgumentError(f"max_minutes must be None or a finite number > 0, got {self.max_minutes!r}")
        if not (isinstance(self.workers, int) and self.workers >= 0):
            raise ArgumentError(f"workers must be an integer >= 0, got {self.workers!r}")
        if not (isinstance(self.seed, int) and 0 <= self.seed < 2**32):
            raise ArgumentError(f"seed must be an integer in [0, 2**32), got {self.seed!r}")
        return self


def quick_config() -> tuple[ELWMConfig, TrainConfig]:
    """A configuration that trains in seconds on CPU (tests and smoke runs)."""
    model = ELWMConfig(
        conv_channels=(8, 16, 16),
        frame_features=16,
        proprio_features=16,
        encoder_hidden=64,
        structure_hidden=32,
        control_hidden=16,
        decoder_hidden=32,
        fp_max_iters=20,
    )
    train = TrainConfig(
        steps=60, batch_size=16, warmup_steps=5, eval_every=20, val_windows=64, sig_slices=64, progress=False,
    )
    return model, train


def default_config() -> tuple[ELWMConfig, TrainConfig]:
    """The default configuration (about 15 minutes of training on 2 CPU cores, bounded by steps only)."""
    return ELWMConfig(), TrainConfig()


def preset(quick: bool) -> tuple[ELWMConfig, TrainConfig]:
    return quick_config() if quick else default_config()


#: fields added after checkpoints were shipped, with the value a configuration that lacks them was trained with
LEGACY_VALUES = {ELWMConfig: {"port_sees_m": False, "payload_affine": False}}


def config_from_dict(cls, data: dict):
    """Rebuild a config dataclass from :func:`dataclasses.asdict` output, ignoring unknown keys (older or newer
    checkpoints) and restoring tuples that JSON or pickling turned into lists. A field of ``LEGACY_VALUES`` that
    ``data`` lacks takes the value it had before the field existed, not today's default."""
    known = {f.name: f for f in fields(cls)}
    kwargs = dict(LEGACY_VALUES.get(cls, {}))
    for k, v in data.items():
        if k in known:
            kwargs[k] = tuple(v) if isinstance(v, list) else v
    return cls(**kwargs)


def config_dict(cfg) -> dict:
    return asdict(cfg)
