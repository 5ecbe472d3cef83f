"""End-to-end fine-tuning: gradients from the Warp simulator into ELWM, its physics decoders and the time fields.

The loop (:func:`finetune`): batches of ``robots`` episodes on training-suite scenes (never a benchmark scene: those
are seeds >= 1000), starts and goals sampled >= 2 m apart, regimes drawn from the benchmark's regime mix with
the fine-tuning's own seed. Each episode is driven in segments of ``cycles`` replanning cycles
(:func:`~.closed_loop.drive_segment`); every segment is one optimisation step on
:func:`~.closed_loop.segment_losses` (truncated back-propagation through time: the state and command history are
detached between segments). Adam with one learning rate per part; every step the gradients of the closed-loop part
and of the consistency part are each clipped to norm ``max_grad_norm`` before they are added
(:func:`balanced_step`); the soft selection's temperature is annealed geometrically from ``temperature[0]`` to
``temperature[1]`` (relative to the costs' spread) over the steps. Work is bounded by steps, never by the clock.

Outputs (``out``): ``elwm/checkpoint.pt`` (a world-model checkpoint; ``metrics.finetuned_from`` names the source),
``physics/elwm_physics.pt``, ``fields/<scene hash>.pt`` (one per scene tuned), ``finetune.json`` (configuration,
sources, per-step losses) and ``losses.png``. ``pcntf eval nav --methods pcntf-ft`` reads them.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..errors import ArgumentError
from .closed_loop import LOSS_KEYS, SoftPlanConfig, consistency_group

#: Where ``pcntf train finetune`` writes and ``pcntf eval nav`` looks for ``pcntf-ft`` by default.
DEFAULT_FINETUNE = "runs/finetune"
#: Training-suite scenes of the world models' dataset (seed 0 of the rooms and terrain suites).
DEFAULT_SCENES = ("scenes/terrain_0.usda", "scenes/rooms_0.usda")


@dataclass(frozen=True)
class FinetuneConfig:
    """What :func:`finetune` runs (see the module docstring)."""

    steps: int = 120  # optimisation steps, one per driven segment
    robots: int = 4  # episodes per batch
    cycles: int = 8  # K, replanning cycles per segment (<= the world model's horizon)
    segments_per_episode: int = 6  # then a new batch of episodes
    temperature: tuple[float, float] = (0.5, 0.05)  # in units of the costs' spread: start and end (geometric)
    lr_world_model: float = 2e-5
    lr_decoders: float = 1e-4
    lr_field: float = 2e-5
    max_grad_norm: float = 1.0
    soft: SoftPlanConfig = field(default_factory=SoftPlanConfig)
    seed: int = 0

    def __post_init__(self):
        for name in ("steps", "robots", "cycles", "segments_per_episode"):
            if int(getattr(self, name)) < 1:
                raise ArgumentError(f"FinetuneConfig.{name} must be >= 1, got {getattr(self, name)!r}")
        t0, t1 = self.temperature
        if not (math.isfinite(t0) and math.isfinite(t1) and t0 > 0 and t1 > 0):
            raise ArgumentError(f"FinetuneConfig.temperature must be two temperatures > 0, got {self.temperature}")
        for name in ("lr_world_model", "lr_decoders", "lr_field", "max_grad_norm"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ArgumentError(f"FinetuneConfig.{name} must be finite and >= 0, got {v!r}")

    @classmethod
    def quick(cls, **kw) -> FinetuneConfig:
        """A few steps on two robots (seconds to a minute): tests and smoke runs."""
        return cls(**{**dict(steps=3, robots=2, cycles=3, segments_per_episode=2), **kw})

    def temperature_at(self, step: int) -> float:
        t0, t1 = self.temperature
        return float(t0 * (t1 / t0) ** (step / max(1, self.steps - 1)))


@dataclass
class FinetuneResult:
    model: object
    decoders: object
    fields: dict  # scene index -> TimeField
    history: list[dict]
    seconds: float


def training_episodes(scene, count: int, rng: np.random.Generator):
    """``count`` (start, goal, regime, split) of fine-tuning episodes on ``scene`` (>= 2 m apart, the benchmark's
    regime mix)."""
    from ..env.gym_env import sample_queries
    from ..planning.evaluate import draw_regimes

    queries = sample_queries(scene, count, rng)
    regimes = draw_regimes(count, rng)
    return [(s, g, r, split) for (s, g), (r, split) in zip(queries, regimes)]


def finetune(model, decoders, scenes, fields: dict, config: FinetuneConfig = FinetuneConfig(), progress=None,
             log=print) -> FinetuneResult:
    """Fine-tune ``model`` (ELWM), ``decoders`` and the scenes' ``fields`` (``{index: TimeField}``) in place on
    closed-loop segments of ``scenes`` (see the module docstring)."""
    from ..data.fields import meta_vector
    from ..eikonal.residual import residual_points
    from ..env.vector import EnvConfig, NavVectorEnv, history_for
    from ..planning.predictors import History
    from ..sim.config import SimConfig
    from ..sim.worlds import WorldStack
    from .closed_loop import SoftPlanner, WarpStep, detached_parameters, drive_segment, segment_losses

    if getattr(model, "kind", None) != "elwm":
        raise ArgumentError("end-to-end fine-tuning tunes ELWM (its energy terms enter the consistency loss), got "
                            f"a {getattr(model, 'kind', type(model).__name__)} model")
    if config.cycles > model.cfg.horizon:
        raise ArgumentError(f"FinetuneConfig.cycles ({config.cycles}) must not exceed the world model's horizon "
                            f"({model.cfg.horizon}): the consistency rollout is standardised per horizon step")
    missing = [i for i in range(len(scenes)) if i not in fields]
    if missing:
        raise ArgumentError(f"no time field for scene(s) {missing}")
    groups = [{"params": list(model.parameters()), "lr": config.lr_world_model},
              {"params": list(decoders.parameters()), "lr": config.lr_decoders},
              {"params": [p for f in fields.values() for p in f.parameters()], "lr": config.lr_field}]
    opt = torch.optim.Adam(groups)
    model.train()
    decoders.train()
    for f in fields.values():
        f.train()
    rng = np.random.default_rng([config.seed, 12])
    sim = SimConfig()
    history, t_start, step, batch = [], time.perf_counter(), 0, 0
    while step < config.steps:
        si = batch % len(scenes)
        scene, fld = scenes[si], fields[si]
        eps = training_episodes(scene, config.robots, rng)
        params = np.stack([r.params(scene.robot) for _, _, r, _ in eps])
        hist_steps = max(3, history_for([r.actuation_delay for _, _, r, _ in eps], sim.dt))
        env = NavVectorEnv([scene], EnvConfig(history=hist_steps, render=True), sim=sim)
        goals = np.array([g for _, g, _, _ in eps])
        obs = env.reset([s for s, _, _, _ in eps], params, 0, goals, seed=int(rng.integers(2**31)),
                        max_steps=config.segments_per_episode * config.cycles + 1)
        meta = np.array([meta_vector(r.robot(scene.robot)) for _, _, r, _ in eps], np.float32)
        s_star = np.stack([r.speed_grid(scene.grid, scene.robot) for _, _, r, _ in eps])
        planner = SoftPlanner(model, decoders, fld, scene, goals, meta, config.soft, dt=sim.dt)
        hist = History(model.cfg.history)
        hist.push(obs, env)
        sensing = _EnvSensing(env, hist, planner, config.soft)
        warp = WarpStep(WorldStack([scene.grid]), np.zeros(len(eps), np.int32), torch.as_tensor(params), sim)
        for _ in range(config.segments_per_episode):
            if env.done.all() or step >= config.steps:
                break
            state = torch.as_tensor(env.state, dtype=torch.float32)
            past = torch.as_tensor(env.past, dtype=torch.float32)
            temp = config.temperature_at(step)
            seg = drive_segment(planner, warp, sensing, state, past, config.cycles, temp)
            pts = residual_points(scene.grid, config.soft.eikonal_points, goal=goals, blocked=planner.blocked,
                                  seed=config.seed * 100003 + step)
            losses = segment_losses(planner, seg, torch.as_tensor(params), detached_parameters(fld), pts, s_star)
            norms = balanced_step(opt, [p for g in groups for p in g["params"]], losses, config)
            gap = float(np.abs(env.state - seg.state.detach().numpy()).max())
            rec = {"step": step, "scene": si, "temperature": temp, **norms,
                   "entropy": float(np.mean([c.entropy for c in seg.cycles])), "shadow_gap": gap,
                   "collisions": int(env.collision.sum()), "reached": int(env.goal_reached.sum()),
                   **{k: float(v.detach()) for k, v in losses.items()}}
            history.append(rec)
            step += 1
            if progress is not None:
                progress(1)
        batch += 1
    model.eval()
    decoders.eval()
    for f in fields.values():
        f.eval()
    return FinetuneResult(model, decoders, fields, history, time.perf_counter() - t_start)


def balanced_step(opt, params: list, losses: dict, config: FinetuneConfig) -> dict:
    """One Adam step on the two parts of the segment loss, each part's gradient clipped to ``max_grad_norm`` on
    its own before they are added (the consistency part weighted by ``soft.w_consistency``): the closed-loop part
    (time-to-go, clearance, Eikonal), whose gradient passes the soft selection and grows as the temperature falls,
    and the consistency part, which keeps the models true to the simulation. Clipping their sum instead let the
    closed-loop part drown the other (measured: the consistency error rose from 0.20 to 0.28 over 120 steps).
    Returns the two norms before clipping."""
    soft = config.soft
    task = losses["time"] + soft.w_collision * losses["collision"] + soft.w_eikonal * losses["eikonal"]
    parts = {"grad_norm_task": task}
    cons = consistency_group(losses, soft)
    if cons.requires_grad and soft.w_consistency > 0:
        parts["grad_norm_consistency"] = cons
    total: list = [None] * len(params)
    norms = {"grad_norm_task": 0.0, "grad_norm_consistency": 0.0}
    for i, (name, loss) in enumerate(parts.items()):
        if not loss.requires_grad:
            continue
        grads = torch.autograd.grad(loss, params, allow_unused=True, retain_graph=i + 1 < len(parts))
        norm = torch.sqrt(sum((g.double().square().sum() for g in grads if g is not None),
                              torch.zeros((), dtype=torch.float64)))
        norms[name] = float(norm)
        if not torch.isfinite(norm):
            raise FloatingPointError(f"fine-tuning: the {name[10:]} gradient is not finite; no step was taken")
        limit = config.max_grad_norm
        scale = min(1.0, limit / (float(norm) + 1e-12)) if limit > 0 else 1.0
        weight = soft.w_consistency if name == "grad_norm_consistency" else 1.0
        for j, g in enumerate(grads):
            if g is not None:
                total[j] = g * (scale * weight) if total[j] is None else total[j] + g * (scale * weight)
    opt.zero_grad(set_to_none=True)
    for p, t in zip(params, total):
        p.grad = t  # None where nothing reached the parameter (another scene's field): Adam leaves it alone
    opt.step()
    return norms


class _EnvSensing:
    """Sensing from the vector environment: each advance steps the environment (its own copy of the physics, for
    the rendered observation) with the executed commands."""

    def __init__(self, env, hist, planner, soft: SoftPlanConfig):
        self.env, self.hist, self.planner, self.soft = env, hist, planner, soft

    def sense(self):
        from .closed_loop import sense

        p = self.planner
        return sense(self.hist, p.field, p.goals, self.env.past[:, -1], p.limits, self.soft.candidates,
                     ~self.env.done)

    def advance(self, commands: np.ndarray) -> None:
        obs, *_ = self.env.step(commands)
        self.hist.push(obs, self.env)


# -- sources and outputs --------------------------------------------------------------------------------------------
def scene_fields(scenes, cache: Path, quick: bool, log=print) -> tuple[dict, list[str]]:
    """The scenes' neural time fields of ``NAV_FIELD_STEPS`` (300) steps (``quick``: the quick preset), in the cache
    layout of ``pcntf eval nav`` (``cache/fields``; else the shipped ``checkpoints/fields``; else trained and cached in
    ``cache``), and the file each came from."""
    from ..nav_demo import CHECKPOINTS
    from ..planning.evaluate import NavConfig, field_cache_name, scene_field

    cfg = NavConfig(episodes=1, quick=quick)
    fields, sources = {}, []
    for i, scene in enumerate(scenes):
        name = field_cache_name(scene, cfg)
        root = next((c for c in (Path(cache), CHECKPOINTS) if (c / "fields" / name).exists()), Path(cache))
        fields[i] = scene_field(scene, root, cfg, log=log)
        sources.append(str(root / "fields" / name))
    return fields, sources


def save_finetuned(out: Path, result: FinetuneResult, scenes, sources: dict, config: FinetuneConfig) -> dict:
    """Write the fine-tuned models beside their provenance and ``losses.png`` to ``out`` (see the module docstring);
    returns what ``finetune.json`` holds."""
    from ..fields.checkpoint import save_field
    from ..fields.model import GeoSpeed, scene_hash
    from ..io import write_json
    from ..wm.checkpoint import save_checkpoint
    from ..wm.physics import save_physics_decoders

    out.mkdir(parents=True, exist_ok=True)
    prov = {"finetuned_from": sources, "finetune_steps": len(result.history)}
    save_checkpoint(out / "elwm" / "checkpoint.pt", result.model, metrics=prov, step=len(result.history))
    save_physics_decoders(out / "physics" / "elwm_physics.pt", result.decoders, "elwm", meta=prov)
    field_files = {}
    for i, scene in enumerate(scenes):
        dest = out / "fields" / f"{scene_hash(scene.grid)[:16]}.pt"
        save_field(dest, result.fields[i], speed=GeoSpeed.for_robot(scene.robot), grid=scene.grid,
                   meta={**prov, "finetuned_from": sources["fields"][i]})
        field_files[str(scene.path)] = str(dest.relative_to(out))
    summary = {"config": _config_dict(config), "sources": sources, "fields": field_files,
               "seconds": result.seconds, "steps": len(result.history), "history": result.history}
    write_json(out / "finetune.json", summary)
    plot_losses(result.history, out / "losses.png")
    return summary


def _config_dict(config: FinetuneConfig) -> dict:
    d = asdict(config)
    d["temperature"] = list(config.temperature)
    return d


def plot_losses(history: list[dict], dest: Path) -> None:
    """The per-step losses (:data:`~.closed_loop.LOSS_KEYS`) and the temperature."""
    from ..io import new_figure, save_figure

    fig, axes = new_figure(1, 2, figsize=(11, 3.8))
    steps = [h["step"] for h in history]
    for key in LOSS_KEYS:
        axes[0].plot(steps, [h[key] for h in history], label=key)
    axes[0].set_yscale("symlog", linthresh=1e-2)
    axes[0].set_xlabel("step")
    axes[0].set_title("segment losses [s]")
    axes[0].legend()
    axes[1].plot(steps, [h["temperature"] for h in history], label="temperature [x the costs' sd]")
    axes[1].plot(steps, [h["entropy"] for h in history], label="soft-weight entropy [nats]")
    axes[1].set_xlabel("step")
    axes[1].legend()
    save_figure(fig, dest)



