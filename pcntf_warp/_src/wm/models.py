"""ELWM and the Generic WM: one encoder, control encoder and decoders; two latent transitions.

Both models map a history to a :class:`LatentState` ``(M, Z)``, roll ``Z`` forward under a sequence of
commands (``M`` is the slow latent and stays fixed over the 0.8 s horizon), and decode observable motion.

- :class:`ELWM`: ``Z = [Q, P]`` with ``P = G(M, mu_r, rho(Q)) V``; the transition is the port-Hamiltonian
  vector field ``(J - R) grad H + B u`` integrated by the AVF discrete gradient (:mod:`.integrator`).
- :class:`GenericWM`: ``Z = [Q, V]`` (no inertia, no energy); the transition is an unconstrained residual MLP
  ``z_{k+1} = z_k + dt f(z_k, M, mu_r, u_k)`` whose width is chosen so that the whole model has the same
  parameter count as ELWM (within ~1%, see :func:`generic_hidden_width`).

Indexing of a window (``S = L + K`` steps, the current time ``t`` is index ``L - 1``): the command
``actions[:, j]`` is issued at index ``j`` and held until ``j + 1``, so the rollout from ``t`` to ``t + k`` uses
``actions[:, L-1 : L-1+k]``; the history of ``t + k`` covers indices ``k .. k + L - 1``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import torch
from torch import nn

from ..data.fields import META_FIELDS
from ..errors import ArgumentError
from .batch import PROPRIO_FIELDS, WMBatch
from .config import ELWMConfig
from .decoders import Motion, MotionDecoders
from .encoder import HistoryEncoder, Normalizer, mlp
from .integrator import avf_gradient, gauss_legendre, integrate_control_step
from .structure import ControlEncoder, PortHamiltonian, translation_momentum


@dataclass
class LatentState:
    """The encoded state at ``t``: ``M [N, m]``, ``z [N, d_z]``, normalised ``meta_n [N, 8]``, the normalised
    latest proprio vector ``obs_n [N, 7]`` (the ``o_t`` of the control encoder) and the commands executed over
    the ``D`` steps before ``t``, ``past_actions [N, D, 2]`` (physical units, oldest first; the last is the
    command of the step just before ``t``), which the control port sees at the start of a rollout, and the
    payload ratio ``load [N, 1]`` (payload / base mass) that only the port-Hamiltonian structure reads
    (``ELWMConfig.payload_affine``; ``[N, 0]`` otherwise)."""

    M: torch.Tensor
    z: torch.Tensor
    meta_n: torch.Tensor
    obs_n: torch.Tensor
    past_actions: torch.Tensor
    load: torch.Tensor

    @property
    def prev_action(self) -> torch.Tensor:
        """The command executed over the step before ``t``, ``[N, 2]``."""
        return self.past_actions[:, -1]

    @property
    def ctx(self) -> torch.Tensor:
        """``[M, mu_r]``, the context of every network."""
        return torch.cat([self.M, self.meta_n], -1)

    @property
    def structure_ctx(self) -> torch.Tensor:
        """``[M, mu_r, lambda]``, the context of the latent transition (``lambda`` absent without
        ``payload_affine``: then the same as :attr:`ctx`)."""
        return torch.cat([self.M, self.meta_n, self.load], -1)

    def __len__(self) -> int:
        return self.z.shape[0]

    def map(self, fn) -> "LatentState":
        return LatentState(**{f.name: fn(getattr(self, f.name)) for f in fields(self)})

    def index(self, idx) -> "LatentState":
        return self.map(lambda t: t[idx])

    def repeat_interleave(self, repeats: int) -> "LatentState":
        """Each state ``repeats`` times in a row (e.g. one per candidate action sequence of a planner)."""
        return self.map(lambda t: t.repeat_interleave(repeats, 0))

    def with_slow(self, M: torch.Tensor) -> "LatentState":
        """The same state with another slow latent (slow-M intervention)."""
        return replace(self, M=M)


@dataclass
class EnergyLog:
    """Per-step energy bookkeeping of an ELWM rollout, ``[N, K]`` (momentum terms ``[N, K, 2]``)."""

    H0: torch.Tensor
    H1: torch.Tensor
    work: torch.Tensor  # h y^T u
    dissipated: torch.Tensor  # h gbar^T R gbar >= 0
    residual: torch.Tensor  # float64: H1 - H0 - (work - dissipated)
    momentum_residual: torch.Tensor  # float64 [N, K, 2]
    momentum: torch.Tensor  # translation momenta after each step [N, K, 2]
    converged: torch.Tensor  # bool
    iterations: list


@dataclass
class LatentRollout:
    """Predicted latents ``z [N, K, d_z]`` at ``t+1 .. t+K``, the latent inputs ``u [N, K, m]`` and, for ELWM,
    the energy bookkeeping."""

    z: torch.Tensor
    u: torch.Tensor
    energy: EnergyLog | None = None


@dataclass
class WindowEncoding:
    """Encodings of a training window: the current state and the same-encoder targets at ``t+1 .. t+K``."""

    current: LatentState
    target_z: torch.Tensor  # [N, K, d_z]
    target_M: torch.Tensor  # [N, K, m]


class WorldModel(nn.Module):
    """Shared encoder, control encoder and decoders; subclasses define the latent and the transition."""

    kind = "base"

    def __init__(self, cfg: ELWMConfig):
        super().__init__()
        self.cfg = cfg.validate()
        self.norm = Normalizer(cfg)
        self.encoder = HistoryEncoder(cfg)
        self.control = ControlEncoder(cfg)
        self.decoders = MotionDecoders(cfg)

    # -- to be provided by subclasses -------------------------------------------------------------------------
    def to_latent(self, M, Q, V, meta_load) -> torch.Tensor:  # pragma: no cover - abstract
        """The latent ``z`` of the encoder's ``M, Q, V``; ``meta_load`` is ``[mu_r, lambda]`` (see
        :attr:`LatentState.structure_ctx`)."""
        raise NotImplementedError

    def transition(self, state: LatentState, u: torch.Tensor):  # pragma: no cover - abstract
        raise NotImplementedError

    # -- encoding ------------------------------------------------------------------------------------------------
    def fit_normalizers(self, data) -> None:
        """Fit input/output statistics on the training split (call once before training): a :class:`WMBatch`
        or a window source (:mod:`.windows`, read in chunks)."""
        data = getattr(data, "data", data)  # windows.BatchWindows: fit on the batch itself, exactly as before
        if isinstance(data, WMBatch):
            self.norm.fit(data)
        else:
            self.norm.fit_windows(data)

    def forward(self, batch: WMBatch, train_cfg, generator: torch.Generator | None = None,
                with_residuals: bool = False, gather: bool = False):
        """The training objective on ``batch`` (an :class:`~.losses.ObjectiveOutput`: ``loss``, logged terms,
        encodings, rollout, decoded motion), so that the model is called as ``model(batch, train_cfg, ...)``
        (the nn.Module convention DDP relies on). ``gather``: compute SIGReg on the batch all-gathered over the
        process group (see :func:`~.losses.wm_objective`)."""
        from .losses import wm_objective

        return wm_objective(self, batch, train_cfg, generator, with_residuals=with_residuals, gather=gather)

    def _encode_steps(self, rgbd, proprio, meta):
        feats = self.encoder.step_features(self.norm.normalize_rgbd(rgbd), self.norm.normalize("proprio", proprio))
        meta, load = self._split_payload(meta)
        meta_n = self.norm.normalize("meta", meta)
        M, Q, V = self.encoder.aggregate(feats, meta_n)
        return M, Q, V, meta_n, load

    def _split_payload(self, meta: torch.Tensor):
        """``(meta the networks read, payload ratio [N, 1] or [N, 0])``. With ``payload_affine`` the networks see
        the base mass as the total mass and a zero payload, and ``lambda = payload / base mass`` goes to the
        structure alone (see :mod:`.structure`)."""
        if not self.cfg.payload_affine:
            return meta, meta.new_zeros(meta.shape[0], 0)
        payload = meta[:, _PAYLOAD]
        base = meta[:, _MASS] - payload
        if bool((payload < 0).any()) or bool((base <= 0).any()):
            lo, hi = payload.min().item(), payload.max().item()
            raise ArgumentError("meta: payload_mass must be >= 0 and below mass_total for every robot "
                                f"(payload_affine); got payload {lo:.3g}..{hi:.3g} kg, "
                                f"base mass down to {base.min().item():.3g} kg")
        sanitized = meta.clone()
        sanitized[:, _MASS] = base
        sanitized[:, _PAYLOAD] = 0.0
        return sanitized, (payload / base).unsqueeze(-1)

    def encode(self, rgbd: torch.Tensor, proprio: torch.Tensor, meta: torch.Tensor) -> LatentState:
        """History ``rgbd [N, T, 4, H, W]``, ``proprio [N, T, 7]`` (the last ``L`` steps are used), ``meta [N, 8]``
        -> the :class:`LatentState` at the last step."""
        L = self.cfg.history
        if rgbd.shape[1] < L or proprio.shape[1] < L:
            raise ArgumentError(f"a history of at least L={L} steps is needed, got {rgbd.shape[1]}")
        M, Q, V, meta_n, load = self._encode_steps(rgbd[:, -L:], proprio[:, -L:], meta)
        M, Q, V = M[:, 0], Q[:, 0], V[:, 0]
        return LatentState(M=M, z=self.to_latent(M, Q, V, torch.cat([meta_n, load], -1)), meta_n=meta_n,
                           obs_n=self.norm.normalize("proprio", proprio[:, -1]),
                           past_actions=_past_commands(proprio[:, -L:], self.cfg.command_history), load=load)

    def encode_windows(self, batch: WMBatch) -> WindowEncoding:
        """Current state and same-encoder targets of each window (per-step features computed once)."""
        self._check_batch(batch)
        L, K = self.cfg.history, self.cfg.horizon
        M, Q, V, meta_n, load = self._encode_steps(batch.rgbd[:, : L + K], batch.proprio[:, : L + K], batch.meta)
        z = self.to_latent(M, Q, V, torch.cat([meta_n, load], -1).unsqueeze(1).expand(-1, K + 1, -1))  # [N, K+1, d_z]
        proprio_t = batch.proprio[:, L - 1]
        current = LatentState(M=M[:, 0], z=z[:, 0], meta_n=meta_n, obs_n=self.norm.normalize("proprio", proprio_t),
                              past_actions=_past_commands(batch.proprio[:, :L], self.cfg.command_history), load=load)
        return WindowEncoding(current=current, target_z=z[:, 1:], target_M=M[:, 1:])

    def _check_batch(self, batch: WMBatch) -> None:
        L, K = self.cfg.history, self.cfg.horizon
        if batch.history != L or batch.horizon < K:
            raise ArgumentError(
                f"batch has history {batch.history} and horizon {batch.horizon}; the model needs L={L}, K>={K}"
            )
        if abs(batch.dt - self.cfg.dt) > 1e-9:
            raise ArgumentError(f"batch dt {batch.dt} differs from the model's dt {self.cfg.dt}")

    # -- prediction ----------------------------------------------------------------------------------------------
    def future_actions(self, batch: WMBatch) -> torch.Tensor:
        """Commands applied over the horizon: ``actions[:, L-1 : L-1+K]``."""
        L, K = self.cfg.history, self.cfg.horizon
        return batch.actions[:, L - 1 : L - 1 + K]

    def control_input(self, state: LatentState, actions: torch.Tensor) -> torch.Tensor:
        """``u_k = E_u(a_k, a_{k-1} .. a_{k-D}, o_t, mu_r[, M])`` for commands ``actions [N, K', 2]`` (physical units).

        The commands before ``a_k`` are known when planning (planned ones, or the executed ones of
        ``state.past_actions`` before ``t``); the sensor readings after ``t`` are not, so ``o_t`` is held. This
        lets the port represent an actuation delay of up to ``D = command_history`` steps.
        """
        norm = lambda a: self.norm.normalize("action", a)  # noqa: E731
        return self.control(norm(actions), norm(state.past_actions), state.obs_n, state.meta_n, state.M)

    def rollout(self, state_or_batch, actions: torch.Tensor | None = None) -> LatentRollout:
        """Roll the latent forward under ``actions [N, K', 2]`` (``K'`` any length; default: a batch's own
        future commands). ``state_or_batch`` is a :class:`LatentState` or a :class:`WMBatch` (encoded first)."""
        if isinstance(state_or_batch, WMBatch):
            if actions is None:
                actions = self.future_actions(state_or_batch)
            L = self.cfg.history
            state = self.encode(state_or_batch.rgbd[:, :L], state_or_batch.proprio[:, :L], state_or_batch.meta)
        else:
            state = state_or_batch
            if actions is None:
                raise ArgumentError("rollout from a LatentState needs actions [N, K, 2]")
        u = self.control_input(state, actions)
        z, energy = self.transition(state, u)
        return LatentRollout(z=z, u=u, energy=energy)

    def decode(self, state: LatentState, rollout: LatentRollout, detach: bool = False) -> Motion:
        """Observable motion of a rollout (twist at ``t .. t+K'``, increments, progress and poses relative to
        ``t``). ``detach`` stops decoder gradients at the latents."""
        z_seq = torch.cat([state.z.unsqueeze(1), rollout.z], 1)
        ctx, structure_ctx = state.ctx, state.structure_ctx
        if detach:
            z_seq, ctx, structure_ctx = z_seq.detach(), ctx.detach(), structure_ctx.detach()
        n = self.cfg.n
        w = self.latent_velocity(z_seq, structure_ctx) if self.cfg.decode_from_velocity else z_seq[..., n:]
        return self.decoders(z_seq[..., :n], w, ctx, self.norm)

    def latent_velocity(self, z_seq: torch.Tensor, ctx: torch.Tensor) -> torch.Tensor:
        """The latent velocity ``V [N, T, n]`` of latents ``z_seq [N, T, d_z]`` with the structure context ``ctx``
        (:attr:`LatentState.structure_ctx`)."""
        return z_seq[..., self.cfg.n :]

    def predict_motion(self, state: LatentState, actions: torch.Tensor) -> Motion:
        """The decoded motion of ``actions [N, K', 2]`` from ``state`` (differentiable)."""
        return self.decode(state, self.rollout(state, actions))

    @torch.no_grad()
    def planning_rollout(self, state: LatentState, actions: torch.Tensor) -> LatentRollout:
        """:meth:`rollout` for a planner: no gradients, and the model may take a faster path to the same latents
        (ELWM: :mod:`.fast_integrator`). The energy bookkeeping may be absent."""
        return self.rollout(state, actions)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters() if p.requires_grad)


_PREV_CMD = PROPRIO_FIELDS.index("prev_cmd_v")
_MASS, _PAYLOAD = META_FIELDS.index("mass_total"), META_FIELDS.index("payload_mass")


def _past_commands(proprio: torch.Tensor, count: int) -> torch.Tensor:
    """The ``count`` commands executed before ``t`` from the history's proprio vectors ``[N, T, 7]`` (``t`` the
    last step; the vector at step ``j`` holds the command of step ``j - 1``): ``[N, count, 2]``, oldest first."""
    return proprio[:, -count:, _PREV_CMD : _PREV_CMD + 2]


class ELWM(WorldModel):
    """Energy-structured latent world model (port-Hamiltonian transition, AVF discrete-gradient integrator)."""

    kind = "elwm"

    def __init__(self, cfg: ELWMConfig):
        super().__init__(cfg)
        self.ph = PortHamiltonian(cfg)
        # log of c [J per unit of H]: c H is read as the body's mechanical energy, c y^T u h as actuator work and
        # c gbar^T R gbar h as the slip + rolling + contact losses (the physical energy loss ties them, see .losses)
        self.energy_log_scale = nn.Parameter(torch.zeros(()))

    @property
    def energy_scale(self) -> torch.Tensor:
        """``c`` [J per unit of H] (positive)."""
        return self.energy_log_scale.exp()

    def to_latent(self, M, Q, V, meta_load):
        ctx = torch.cat([M, meta_load], -1)
        lead = Q.shape[:-1]
        P = self.ph.momentum(Q.reshape(-1, Q.shape[-1]), V.reshape(-1, V.shape[-1]), ctx.reshape(-1, ctx.shape[-1]))
        return torch.cat([Q, P.view(*lead, -1)], -1)

    def latent_velocity(self, z_seq, ctx):
        """``V = dH/dP = G(Q)^{-1} P``."""
        n, (N, T, d) = self.cfg.n, z_seq.shape
        z = z_seq.reshape(N * T, d)
        c = ctx.unsqueeze(1).expand(-1, T, -1).reshape(N * T, -1)
        G = self.ph.inertia(z[:, :n], c)
        return torch.linalg.solve(G, z[:, n:]).view(N, T, n)

    @torch.no_grad()
    def planning_rollout(self, state: LatentState, actions: torch.Tensor) -> LatentRollout:
        """The latents of :meth:`rollout` by the planner-time integrator (:class:`.fast_integrator.FastTransition`:
        the same fixed point to ~``fp_rtol``, several times faster, no energy bookkeeping); the reference integrator
        for the samples that did not converge in it, and for all where it does not apply (another structure: then
        with the energy log)."""
        u = self.control_input(state, actions)
        fast = self._fast_transition()
        if fast is None:
            z, energy = self.transition(state, u)
            return LatentRollout(z=z, u=u, energy=energy)
        z, _, converged = fast.rollout(state.z, u, state.structure_ctx)
        if not bool(converged.all()):
            bad = torch.nonzero(~converged).squeeze(-1)
            z = z.index_put((bad,), self.transition(state.index(bad), u[bad])[0])
        return LatentRollout(z=z, u=u)

    def _fast_transition(self):
        """The cached :class:`.fast_integrator.FastTransition` of the current configuration and weights, ``None`` if
        the structure is unsupported. The cache compares the weights by value (about 60 us), so any change reaches
        it: an optimiser step, ``load_state_dict``, writes through ``.data``, ``.to`` / ``.double()``."""
        from .fast_integrator import FastTransition

        if not FastTransition.supports(self.cfg):
            return None
        params = [p.detach() for p in self.ph.parameters()]
        cached = getattr(self, "_fast_cache", None)
        if (cached is None or cached[0] != self.cfg or len(cached[1]) != len(params)
                or not all(a.dtype == b.dtype and a.device == b.device and torch.equal(a, b)
                           for a, b in zip(cached[1], params))):
            cached = (self.cfg, [p.clone() for p in params], FastTransition(self.ph, self.cfg))
            self._fast_cache = cached  # a plain attribute: not in the state_dict
        return cached[2]

    def energy(self, z: torch.Tensor, ctx: torch.Tensor) -> torch.Tensor:
        """``H(z) [B]`` for ``z [B, d_z]``, ``ctx [B, c]``."""
        n = self.cfg.n
        return self.ph.energy(z[:, :n], z[:, n:], ctx)

    def transition(self, state: LatentState, u: torch.Tensor):
        ctx, z = state.structure_ctx, state.z
        zs, logs, H = [], [], None
        for k in range(u.shape[1]):
            z, terms = integrate_control_step(self.ph, z, u[:, k], ctx, self.cfg.dt, self.cfg, H0=H)
            H = terms.H1
            zs.append(z)
            logs.append(terms)
        n = self.cfg.n
        zs = torch.stack(zs, 1)
        stack = lambda name: torch.stack([getattr(t, name) for t in logs], 1)  # noqa: E731
        energy = EnergyLog(
            H0=stack("H0"),
            H1=stack("H1"),
            work=stack("work"),
            dissipated=stack("dissipated"),
            residual=stack("residual"),
            momentum_residual=stack("momentum_residual"),
            momentum=translation_momentum(zs[..., n:], self.cfg.q_points),
            converged=stack("converged"),
            iterations=[t.iterations for t in logs],
        )
        return zs, energy

    def balance_residuals(self, z_seq: torch.Tensor, u: torch.Tensor, ctx: torch.Tensor):
        """One-step discrete balance residuals along a *given* latent trajectory (no inner solve).

        For the same-encoder targets ``z_seq [N, K+1, d_z]`` (current latent first), inputs ``u [N, K, m]`` and the
        structure context ``ctx`` (:attr:`LatentState.structure_ctx`),
        with ``gbar`` the AVF gradient between consecutive targets and ``R, B`` at their midpoint:

        - energy: ``H(z_{k+1}) - H(z_k) - dt (gbar^T B u - gbar^T R gbar)``, ``[N, K]``;
        - momentum: change of the translation momenta minus ``dt [B u - R gbar]`` summed over the points,
          ``[N, K, 2]`` (the symmetry-masked momentum residual).

        Both vanish iff the targets follow the model's discrete transition along ``gbar`` (energy) and along
        the symmetric directions (momentum); the paper logs them for checkpoint selection and adding them to the
        loss is an ablation (``TrainConfig.lambda_energy`` / ``lambda_momentum``). Returns also ``H [N, K+1]``.
        """
        cfg, n = self.cfg, self.cfg.n
        N, K1, d = z_seq.shape
        K = K1 - 1
        z0 = z_seq[:, :-1].reshape(N * K, d)
        z1 = z_seq[:, 1:].reshape(N * K, d)
        c = ctx.unsqueeze(1).expand(-1, K, -1).reshape(N * K, -1)
        s, w = gauss_legendre(cfg.quad_nodes, z0.dtype, z0.device)
        gq, gp = avf_gradient(self.ph, z0, z1, c, s, w)
        zm = 0.5 * (z0 + z1)
        A, Bp = self.ph.dissipation_port(zm[:, :n], zm[:, n:], c)
        At_gp = (A.mT @ gp.unsqueeze(-1)).squeeze(-1)
        bu = (Bp @ u.reshape(N * K, -1).unsqueeze(-1)).squeeze(-1)
        r_gp = (A @ At_gp.unsqueeze(-1)).squeeze(-1)
        H = self.ph.energy(z_seq[..., :n].reshape(-1, n), z_seq[..., n:].reshape(-1, n),
                           ctx.unsqueeze(1).expand(-1, K1, -1).reshape(N * K1, -1)).view(N, K1)
        work = cfg.dt * ((gp * bu).sum(-1) - (At_gp * At_gp).sum(-1))
        e_res = (H[:, 1:] - H[:, :-1]) - work.view(N, K)
        pts = cfg.q_points
        m_res = translation_momentum(z1[:, n:] - z0[:, n:], pts) - cfg.dt * translation_momentum(bu - r_gp, pts)
        return e_res, m_res.view(N, K, 2), H


def generic_hidden_width(cfg: ELWMConfig) -> int:
    """Hidden width of the Generic WM's transition MLP (two hidden layers) whose parameter count is closest to
    that of ELWM's port-Hamiltonian structure (all other parts of the two models are identical)."""
    if cfg.generic_hidden > 0:
        return cfg.generic_hidden
    target = sum(p.numel() for p in PortHamiltonian(cfg).parameters())
    d_in, d_out = cfg.d_z + cfg.slow_dim + cfg.meta_dim + cfg.load_dim + cfg.control_dim, cfg.d_z
    # params(W) = (d_in + 1) W + (W + 1) W + (W + 1) d_out = W^2 + (d_in + d_out + 2) W + d_out
    b = d_in + d_out + 2
    w = (-b + math.sqrt(b * b + 4 * max(target - d_out, 1))) / 2
    return max(1, round(w))


class GenericWM(WorldModel):
    """Same encoder, control encoder and decoders as ELWM; unconstrained residual-MLP latent transition."""

    kind = "generic"

    def __init__(self, cfg: ELWMConfig):
        super().__init__(cfg)
        width = generic_hidden_width(cfg)
        self.hidden_width = width
        d_in = cfg.d_z + cfg.slow_dim + cfg.meta_dim + cfg.load_dim + cfg.control_dim
        self.f = mlp([d_in, width, width, cfg.d_z])

    def to_latent(self, M, Q, V, meta_load):
        return torch.cat([Q, V], -1)

    def transition(self, state: LatentState, u: torch.Tensor):
        # with payload_affine the payload ratio is one more input of the MLP: the same information as ELWM's
        # structure, without the structure
        ctx, z = state.structure_ctx, state.z
        h = self.cfg.dt / self.cfg.substeps
        zs = []
        for k in range(u.shape[1]):
            for _ in range(self.cfg.substeps):
                z = z + h * self.f(torch.cat([z, ctx, u[:, k]], -1))
            zs.append(z)
        return torch.stack(zs, 1), None


MODELS = {"elwm": ELWM, "generic": GenericWM}


def build_model(kind: str, cfg: ELWMConfig | None = None) -> WorldModel:
    """A fresh ``"elwm"`` or ``"generic"`` model (parameters drawn from torch's global generator)."""
    if kind not in MODELS:
        raise ArgumentError(f"model must be one of {sorted(MODELS)}, got {kind!r}")
    return MODELS[kind](cfg or ELWMConfig())
