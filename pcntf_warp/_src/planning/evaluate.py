"""The closed-loop navigation benchmark (the paper's Tables 3 and 4): paired episodes, every method, metrics.

**Episodes.** A suite's benchmark scenes are ``scenes`` procedural scenes of seeds ``NAV_SCENE_SEED + k`` (never a
world-model training scene: those use seeds below 100), with the suite's own start-goal sampling (rooms and heldout
>= 4 m apart in a straight line, terrain per bay, all reachable); a ``--scene`` file uses its ``/World/Episodes``,
completed with :func:`~pcntf_warp._src.env.gym_env.sample_queries` (>= 2 m apart) when more are asked for.
Each episode draws its regime from :data:`REGIME_MIX`: 40% inside the world models' training ranges, 20% each with
one factor outside (actuation delay / motor lag, payload 48-80 kg, friction x0.12-0.16 or rolling x2.2-2.6), the
values from the world-model datasets' tables (``DatasetConfig``). ``--payload`` / ``--friction-scale`` override
the drawn values for every episode, and an episode's split is then that of its resulting regime (:func:`regime_split`).
All methods run the same episodes with the same seeds (paired).

**Maps.** ``map="known"`` (default): every method plans and executes on the scene's grid. ``map="online"``: each
robot starts from an empty map and adds its camera's newest depth frame every cycle (:mod:`.maps`); its field is
re-solved (grid, landmark times) and fine-tuned on the robot's map at every update (``condition_every`` cycles)
after the map changed, plans through unknown space optimistically, and the projection executes only into observed
free space. The neural fields then start untrained on the scene's box without obstacles (:func:`scene_field`), so
no method starts from the scene's geometry.

**Metrics** (per method, over all episodes and per split), each a fraction or in seconds:

- ``success_rate``: the robot's centre came within ``goal_radius`` (0.3 m) of the goal before the time limit
  ``2 t* + 10 s`` without touching an obstacle; ``t*`` is the ``s*``-optimal time to go under the episode's true
  regime (grid solver on the simulator's physics-speed envelope);
- ``spl``: success x ``l* / max(l, l*)``, ``l*`` the grid solver's geodesic for the footprint (the paper's SPL);
- ``time_spl``: success x ``t* / max(t, t*)`` (SPL rewards cutting across slow ground, time-SPL does not);
- ``collision_rate``: episodes with any contact between the footprint and an obstacle (the episode ends there);
- ``eikonal_residual``: mean ``|S |grad T| - 1|`` of the field the method planned with, at the end of the episode,
  against the speed it planned with (``s_geo``, the decoded ``s_eff`` or the true ``s*``), over 2,000 free points
  of the map it was last solved on;
- ``resolves_mean``: how many times per episode the grid solve of a robot's field (its grid, or its landmark times)
  was redone under the decoded ``s_eff`` or, online, on new geometry (0 for a method on a fixed speed on the known
  map; see ``resolve_change``);
- ``route_descents_mean``: how many times per episode a robot's route was descended (``--route``; 0 without), and
  ``route_unmet_mean`` how many of them did not meet, ``route_landmark_mean`` how many of those a landmark route
  replaced (``RouteConfig.landmark_fallback``; a robot given an unmet route planned on ``T(x, g)`` until the next),
  and ``route_kept_mean`` how many, after a change of the field's speed, left the robot on its route
  (``choose_route``: a descent that did not meet never replaces a route that did);
- ``map_known_mean``: the fraction of the map's cells the robot had observed at the end (1 on the known map);
- ``latency_ms_median`` / ``latency_ms_p95``: the replanning cycle of one robot (a dedicated single-robot run of
  ``latency_cycles`` cycles of the first episode), with the per-stage medians and means (``stages_ms_median``,
  ``stages_ms_mean``), its longest cycle (``latency_ms_max``) and its re-solves (``latency_resolves``);
- ``success_ci``: the Wilson 95% interval of the success rate.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ..errors import ArgumentError
from .methods import DEFAULT_METHODS, METHODS
from .planner import (
    GROUND_MARGIN,
    RESOLVE_CHANGE,
    CostConfig,
    Planner,
    PlannerConfig,
    ground_margin_speed,
    latency_summary,
)

NAV_SCENE_SEED = 1000
#: Training steps of a benchmark scene's neural field: what every navigation figure and the demo use (the field
#: preset's 1,250 steps take about 10 min a scene on 2 cores, 300 about 2 min; ``field_steps=1250`` trains those).
NAV_FIELD_STEPS = 300
#: Seed of the regimes a scene's neural field is trained under (``NavConfig.field_conditions``).
FIELD_CONDITION_SEED = 31337
SUITES = ("rooms", "heldout", "terrain")
#: (split, probability) of an episode's regime.
REGIME_MIX = (("in_range", 0.4), ("extrap_actuation", 0.2), ("extrap_payload", 0.2), ("extrap_ground", 0.2))
#: Splits reported beside the totals: by regime, and all regimes outside the training ranges together.
OUTSIDE = "outside_training"
#: What the methods plan on (``NavConfig.map``, ``--map``).
MAP_KINDS = ("known", "online")


@dataclass(frozen=True)
class NavConfig:
    """What ``pcntf eval nav`` runs (see the module docstring)."""

    episodes: int = 100
    seed: int = 0
    methods: tuple[str, ...] = DEFAULT_METHODS
    scenes: int = 4  # per suite
    payload: float | None = None  # [kg], overrides the drawn regimes
    friction_scale: float | None = None  # overrides the drawn regimes
    goal_radius: float = 0.3  # [m]
    latency_cycles: int = 40
    # neural-field training steps per scene (None: NAV_FIELD_STEPS); quick trains the quick preset (leave None)
    field_steps: int | None = None
    # landmarks of a scene's neural field (FieldConfig's default; 64 navigated no better in 24 paired episodes per
    # suite, and the planner re-solves every landmark when the decoded condition moves: README, "Landmarks: 32 or
    # 64")
    field_landmarks: int = 32
    # FieldConfig.landmark_interp of a scene's neural field: "bilinear" (the default, every figure) or "bicubic"
    # (README, "What training does to the landmark bound")
    field_interp: str = "bilinear"
    # PlannerConfig.resolve_change: the decoded s_eff's mean relative change since a field's last grid solve (its
    # grid, or its landmark times) that solves it again; 0: at every update
    resolve_change: float = RESOLVE_CHANGE
    # regimes a scene's neural field is trained under besides the clearance speed (drawn from REGIME_MIX with
    # FIELD_CONDITION_SEED; their s* envelopes re-solve its landmarks during training, see fields.train.train_field)
    field_conditions: int = 0
    # PlannerConfig.condition_steps: a neural field's fine-tuning steps per update (None: the planner's default)
    condition_steps: int | None = None
    # "known": every method plans on the scene's grid; "online": each robot starts from an empty map built from its
    # depth camera (planning.maps), and the neural fields are the scene's box trained without its obstacles
    map: str = "known"
    # the methods on a neural field rank by the time to go along the field's bidirectional route (fields.route;
    # PlannerConfig.route) instead of T(x, g), whose forward descent stalls at the landmarks (README, "Route
    # following in the closed loop"); False: T(x, g), every figure before 2026-12-23
    route: bool = True
    # PlannerConfig.skip_stopped: leave out of the ranking the candidates the projection would stop (README, "Ranking
    # what the projection lets move"); False: the projection alone reduces the pick, every figure before 2026-12-25
    skip_stopped: bool = True
    # CostConfig.heading of every method's ranking (the terminal turn); None: each method's own (MethodSpec.heading:
    # 1 for the oracle, 0 for the rest)
    heading: float | None = None
    # PlannerConfig.ground_margin [m]: the physics speeds (decoded s_eff; the true s* of oracle, pcntf-truespeed) are
    # planned on as the slowest ground within this distance (README, "A margin from slower ground")
    ground_margin: float = GROUND_MARGIN
    quick: bool = False

    def __post_init__(self):
        if self.map not in MAP_KINDS:
            raise ArgumentError(f"map must be one of {', '.join(MAP_KINDS)}, got {self.map!r}")
        if self.episodes < 1 or self.scenes < 1:
            raise ArgumentError(f"episodes and scenes must be >= 1, got {self.episodes}, {self.scenes}")
        unknown = [m for m in self.methods if m not in METHODS]
        if unknown or not self.methods:
            raise ArgumentError(f"unknown methods {unknown}; choose from {', '.join(METHODS)}")
        if len(set(self.methods)) != len(self.methods):
            raise ArgumentError(f"methods repeat: {list(self.methods)}")
        if self.payload is not None and not (math.isfinite(self.payload) and self.payload >= 0):
            raise ArgumentError(f"payload must be >= 0 [kg], got {self.payload}")
        if self.friction_scale is not None and not (math.isfinite(self.friction_scale) and self.friction_scale > 0):
            raise ArgumentError(f"friction_scale must be > 0, got {self.friction_scale}")
        if (not isinstance(self.field_landmarks, (int, np.integer)) or isinstance(self.field_landmarks, bool)
                or self.field_landmarks < 1):
            raise ArgumentError(f"field_landmarks must be an integer >= 1, got {self.field_landmarks!r}")
        from ..fields.model import LANDMARK_INTERPOLATIONS

        if self.field_interp not in LANDMARK_INTERPOLATIONS:
            raise ArgumentError(f"field_interp must be one of {', '.join(LANDMARK_INTERPOLATIONS)}, got "
                                f"{self.field_interp!r}")
        if self.field_steps is not None:
            if self.quick:
                raise ArgumentError(f"field_steps={self.field_steps} with quick, which trains the quick preset's "
                                    "fields: leave field_steps unset")
            if not isinstance(self.field_steps, (int, np.integer)) or self.field_steps < 1:
                raise ArgumentError(f"field_steps must be an integer >= 1, got {self.field_steps!r}")
        def count(v) -> bool:
            return isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= 0

        if not count(self.field_conditions):
            raise ArgumentError(f"field_conditions must be an integer >= 0, got {self.field_conditions!r}")
        if self.condition_steps is not None and not count(self.condition_steps):
            raise ArgumentError(f"condition_steps must be an integer >= 0 (or None), got {self.condition_steps!r}")
        if self.condition_steps == 0:
            tuned_only = [m for m in self.methods if METHODS[m].field == "neural" and not METHODS[m].resolve_landmarks
                          and (METHODS[m].speed == "eff" or self.map == "online")]
            if tuned_only:
                raise ArgumentError(f"condition_steps=0 with {', '.join(tuned_only)}, whose neural field follows the "
                                    "decoded speed by fine-tuning alone (no landmark re-solve): give it >= 1 step")
        if self.heading is not None and (isinstance(self.heading, bool) or not isinstance(self.heading, (int, float))
                                         or not (math.isfinite(self.heading) and self.heading >= 0)):
            raise ArgumentError(f"heading must be a finite weight >= 0 (or None: each method's own), got "
                                f"{self.heading!r}")
        if (isinstance(self.ground_margin, bool) or not isinstance(self.ground_margin, (int, float))
                or not (math.isfinite(self.ground_margin) and self.ground_margin >= 0)):
            raise ArgumentError(f"ground_margin must be a finite distance >= 0 [m], got {self.ground_margin!r}")
        for name in ("route", "skip_stopped"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ArgumentError(f"{name} must be True or False, got {getattr(self, name)!r}")
        if self.field_conditions and self.map == "online":
            raise ArgumentError(f"field_conditions={self.field_conditions} with map='online', whose neural fields "
                                "start untrained on the scene's empty box: nothing is trained under them")
        self.planner_config()  # checks resolve_change

    @property
    def field_train_steps(self) -> int | None:
        """The training steps of a scene's neural field: ``field_steps`` or :data:`NAV_FIELD_STEPS`; None with
        ``quick`` (the quick preset's)."""
        return None if self.quick else int(self.field_steps or NAV_FIELD_STEPS)

    def planner_config(self, spec=None) -> PlannerConfig:
        """The :class:`~.planner.PlannerConfig` method ``spec`` (a :class:`~.methods.MethodSpec`) plans with; without
        one, that of a method of the default cost."""
        from ..fields.route import RouteConfig

        steps = {} if self.condition_steps is None else {"condition_steps": int(self.condition_steps)}
        heading = self.heading if self.heading is not None else (spec.heading if spec is not None else
                                                                  CostConfig().heading)
        return PlannerConfig(resolve_change=self.resolve_change, route=RouteConfig() if self.route else None,
                             skip_stopped=bool(self.skip_stopped), cost=CostConfig(heading=float(heading)),
                             ground_margin=float(self.ground_margin), **steps)

    def field_config(self):
        """The :class:`~..fields.model.FieldConfig` of the scenes' neural fields (``quick``: the small network of
        :meth:`~..fields.model.FieldConfig.quick`, whose landmark count ``field_landmarks`` does not change)."""
        from ..fields.model import FieldConfig

        config = FieldConfig.quick() if self.quick else FieldConfig(landmarks=self.field_landmarks)
        return replace(config, landmark_interp=self.field_interp)


@dataclass
class NavEpisode:
    scene: int  # index into the suite's scenes
    start: tuple[float, float, float]
    goal: tuple[float, float]
    regime: object  # Regime
    split: str
    seed: int
    t_star: float = float("nan")  # [s]
    geodesic: float = float("nan")  # [m]

    @property
    def time_limit(self) -> float:
        return 2.0 * self.t_star + 10.0


# -- episodes -------------------------------------------------------------------------------------------------------
def draw_regimes(n: int, rng: np.random.Generator, payload=None, friction_scale=None):
    """``n`` ``(Regime, split)`` pairs from :data:`REGIME_MIX` and the datasets' regime tables; ``payload`` [kg] /
    ``friction_scale`` replace the drawn values, and the split is the resulting regime's (:func:`regime_split`)."""
    from ..data.generate import DatasetConfig
    from ..env.vector import Regime

    ds = DatasetConfig()
    names, probs = zip(*REGIME_MIX)
    out = []
    for _ in range(n):
        split = names[int(rng.choice(len(names), p=probs))]
        configs, surfaces = ds.regime_pools("train" if split == "in_range" else split)
        r = Regime.from_vector(ds.regime(int(rng.choice(configs)), int(rng.choice(surfaces))))
        if payload is not None:
            r = replace(r, payload_mass=float(payload))
        if friction_scale is not None:
            r = replace(r, friction_scale=float(friction_scale))
        out.append((r, regime_split(r, ds)))
    return out


def regime_split(regime, ds=None) -> str:
    """The split of a :class:`~..env.vector.Regime` by its values against the world models' training ranges (the
    span of each factor's values in the training tables of ``ds``, a ``DatasetConfig``; the default one if None):
    ``"in_range"`` when every factor lies inside, ``"extrap_<factor>"`` when one lies outside (``actuation``: the
    delay or the motor time constant; ``payload``; ``ground``: the friction or the rolling scale), the factors
    joined by ``+`` when several do (``"extrap_actuation+payload"``: a drawn actuation regime under ``--payload
    60``). A regime drawn from a split's pool (:meth:`~..data.generate.DatasetConfig.regime_pools`) gets that
    split's name."""
    from ..data.generate import DatasetConfig

    ds = ds or DatasetConfig()
    inside = lambda v, values: min(values) <= v <= max(values)  # noqa: E731
    frictions, rollings = zip(*ds.ground_modifiers)
    outside = [name for name, ok in (
        ("actuation", inside(regime.actuation_delay, ds.delays)
         and inside(regime.motor_time_constant, ds.motor_time_constants)),
        ("payload", inside(regime.payload_mass, ds.payloads)),
        ("ground", inside(regime.friction_scale, frictions) and inside(regime.rolling_scale, rollings))) if not ok]
    return "extrap_" + "+".join(outside) if outside else "in_range"


def suite_scenes(suite: str, count: int, per_scene: int, cache: Path):
    """The benchmark scenes of a suite (written once under ``cache/scenes``) and their loaded form."""
    from ..io import atomic_path
    from ..scenes.authoring import write_scene
    from ..scenes.loader import load_scene
    from ..scenes.suites import generate

    if suite not in SUITES:
        raise ArgumentError(f"unknown suite {suite!r}; choose one of {', '.join(SUITES)}")
    paths = []
    for k in range(count):
        p = cache / "scenes" / f"{suite}_{NAV_SCENE_SEED + k}_e{per_scene}.usda"
        if not p.exists():
            with atomic_path(p) as tmp:
                write_scene(generate(suite, NAV_SCENE_SEED + k, episodes=per_scene), tmp)
        paths.append(p)
    return paths, [load_scene(p) for p in paths]


def plan_episodes(scenes, n: int, cfg: NavConfig) -> list[NavEpisode]:
    """``n`` paired episodes over ``scenes`` (round robin), their regimes, ``t*`` and geodesics."""
    from ..env.gym_env import check_query, sample_queries

    rng = np.random.default_rng([cfg.seed, 7])
    per = [n // len(scenes) + (1 if i < n % len(scenes) else 0) for i in range(len(scenes))]
    regimes = draw_regimes(n, rng, cfg.payload, cfg.friction_scale)
    eps = []
    for si, (scene, k) in enumerate(zip(scenes, per)):
        queries = [(e.start, e.goal) for e in scene.episodes][:k]
        if len(queries) < k:
            queries += sample_queries(scene, k - len(queries), np.random.default_rng([cfg.seed, 8, si]))
        for start, goal in queries:
            check_query(scene, start, goal)
            r, split = regimes[len(eps)]
            eps.append(NavEpisode(si, tuple(float(v) for v in start), tuple(float(v) for v in goal), r, split,
                                  int(rng.integers(2**31))))
    for e in eps:
        e.t_star, e.geodesic = optimal_time(scenes[e.scene], e)
    return eps


def optimal_time(scene, ep: NavEpisode) -> tuple[float, float]:
    """``(t*, l*)``: the ``s*``-optimal time [s] under the episode's true regime and the geodesic length [m]."""
    from ..eikonal.query import geodesic_length, sample_time
    from ..eikonal.solver import EikonalConfig, solve_eikonal
    from ..eikonal.speed import footprint_blocked

    r = ep.regime
    g, fr = scene.grid, scene.robot.footprint_radius
    s_star = r.speed_grid(g, scene.robot)
    sol = solve_eikonal(g, ep.goal, s_star, blocked=footprint_blocked(g, fr), config=EikonalConfig(order=2))
    t, _ = sample_time(sol, [ep.start[:2]])
    return float(t[0]), float(geodesic_length(g, ep.start[:2], ep.goal, footprint_radius=fr))


# -- models ---------------------------------------------------------------------------------------------------------
@dataclass
class NavModels:
    """The frozen models the methods use (loaded once): world models, their physics decoders, neural fields."""

    elwm: object = None
    generic: object = None
    finetuned: object = None  # the fine-tuned ELWM (``pcntf-ft``)
    decoders: dict = field(default_factory=dict)  # world-model name -> PhysicsDecoders
    fields: dict = field(default_factory=dict)  # scene index -> TimeField
    finetuned_fields: dict = field(default_factory=dict)  # scene index -> fine-tuned TimeField, where there is one

    def world_model(self, name: str | None):
        """The world model a method's ``predictor`` names (``elwm``, ``generic``, ``elwm-ft``), or None."""
        return {"elwm": self.elwm, "generic": self.generic, "elwm-ft": self.finetuned}.get(name)


def load_world_models(names, elwm_dir, generic_dir, physics_dir, finetuned_dir=None) -> NavModels:
    """Load the world models and decoders ``names`` (``elwm``, ``generic``, ``elwm-ft``) need, with errors naming
    the option; ``elwm-ft`` reads ``finetuned_dir`` (``pcntf train finetune --out``: ``elwm/``, ``physics/``)."""
    from ..errors import CheckpointError
    from ..wm.checkpoint import load_checkpoint
    from ..wm.physics import load_physics_decoders

    models = NavModels()
    def sub(root, *parts):
        return None if root is None else Path(root).joinpath(*parts)

    sources = (("elwm", elwm_dir, sub(physics_dir, "elwm_physics.pt"), "elwm"),
               ("generic", generic_dir, sub(physics_dir, "generic_physics.pt"), "generic"),
               ("elwm-ft", sub(finetuned_dir, "elwm"), sub(finetuned_dir, "physics", "elwm_physics.pt"), "finetuned"))
    for name, folder, path, option in sources:
        if name not in names:
            continue
        kind = "elwm" if name == "elwm-ft" else name
        if folder is None or not Path(folder).exists():
            hint = (f"fine-tune one with `pcntf train finetune --out {finetuned_dir}`" if name == "elwm-ft" else
                    f"train one with `pcntf train wm --model {name} --out {folder}`, about "
                    f"{12 if name == 'elwm' else 3} min on 2 cores, then `python train/train_physics_decoders.py`")
            raise CheckpointError(f"--{option}: no world model at {folder} ({hint})")
        wm = load_checkpoint(folder, expect=kind, label=f"--{option}")
        if wm.cfg.payload_affine:
            # its networks' context has no payload, so physics decoders trained on it could not see the payload
            raise CheckpointError(f"--{option}: {folder} is a payload_affine world model, which the planner does not "
                                  "support yet (its physics decoders would not see the payload); give a model "
                                  "trained without --payload-affine")
        label = "--finetuned" if name == "elwm-ft" else "--physics"
        dec = load_physics_decoders(path, label=label)
        ctx, lat = wm.cfg.slow_dim + wm.cfg.meta_dim, wm.cfg.d_z
        got = (dec.ctx_dim, dec.latent_dim)
        if got != (ctx, lat):
            raise CheckpointError(f"{label}: {path} reads contexts of {got[0]} and latents of {got[1]}, the "
                                  f"--{option} model {folder} gives {ctx} and {lat} (decoders of another model?)")
        if not dec.reads_meta_of(wm):
            raise CheckpointError(f"{label}: {path} reads the robot's mass with meta statistics other than those of "
                                  f"the --{option} model {folder} (decoders of another model?)")
        setattr(models, "finetuned" if name == "elwm-ft" else name, wm)
        models.decoders[name] = dec
    return models


def finetuned_field(scene, finetuned_dir):
    """The fine-tuned field of ``scene`` under ``finetuned_dir/fields`` (by scene hash), or None."""
    from ..fields.checkpoint import load_field
    from ..fields.model import scene_hash

    path = Path(finetuned_dir) / "fields" / f"{scene_hash(scene.grid)[:16]}.pt"
    return load_field(path, grid=scene.grid)[0] if path.is_file() else None


#: The landmark count a cache name leaves out: the one of every cache from before the count could change.
UNNAMED_LANDMARKS = 32


def field_cache_name(scene, cfg: NavConfig) -> str:
    """The file name of a scene's cached neural field under ``cache/fields``: scene hash, encoding, steps, and
    ``_c{N}`` for ``N`` training conditions; the number of landmarks follows the encoding unless it is
    :data:`UNNAMED_LANDMARKS`, and ``-bicubic`` follows it for bicubic landmark reads (bilinear fields keep the
    names they had before the option)."""
    from ..fields.model import scene_hash

    config = cfg.field_config()
    steps_tag = "quick" if cfg.quick else f"s{cfg.field_train_steps}"
    encoding = config.encoding
    if encoding == "landmarks" and config.landmarks != UNNAMED_LANDMARKS and not cfg.quick:
        encoding += str(config.landmarks)
    if encoding.startswith("landmarks") and config.landmark_interp == "bicubic":
        encoding += "-bicubic"
    conditions = f"_c{cfg.field_conditions}" if cfg.field_conditions else ""
    return f"{scene_hash(scene.grid)[:16]}_{encoding}_{steps_tag}{conditions}.pt"


def training_record(train) -> dict:
    """What a cached field stores of its :class:`~..fields.train.FieldTrainConfig`: every field but ``threads``
    (which does not change the result)."""
    from dataclasses import asdict

    return {k: v for k, v in asdict(train).items() if k != "threads"}


def stale_training(recorded: dict | None, train) -> list[str]:
    """The preset fields in which a cached field's ``recorded`` training (:func:`training_record`, None for a
    cache from before it was stored) differs from ``train``, as ``name=old (this run: new)``. A field added to the
    preset after the record was written counts as what training did before it existed (:data:`PRESET_BEFORE`);
    other fields only one side knows are not compared."""
    if recorded is None:
        return []
    now = training_record(train)
    recorded = {**{k: v for k, v in PRESET_BEFORE.items() if k in now}, **recorded}
    return [f"{k}={recorded[k]!r} (this run: {v!r})" for k, v in now.items() if k in recorded and recorded[k] != v]


#: What a field trained before a preset field existed did, for :func:`stale_training`.
PRESET_BEFORE = {"data_loss": "mse"}


def field_conditions(scene, count: int) -> list:
    """The :class:`~..fields.model.EffSpeed` envelopes ``s*`` of ``count`` regimes drawn from :data:`REGIME_MIX`
    (seeded by :data:`FIELD_CONDITION_SEED`, never an episode's stream) for ``scene``'s robot: what a scene's neural
    field is trained under besides the clearance speed (``NavConfig.field_conditions``)."""
    from ..fields.model import EffSpeed

    regimes = draw_regimes(count, np.random.default_rng(FIELD_CONDITION_SEED))
    return [EffSpeed.for_robot(r.robot(scene.robot), friction_scale=r.friction_scale, rolling_scale=r.rolling_scale)
            for r, _ in regimes]


def blank_scene(scene):
    """``scene`` with its grid replaced by what a robot knows before it has seen anything: the same box, every cell
    free, no obstacle within the online map's distance range, the default material (an empty
    :class:`~..fields.online.OnlineMap` planned on optimistically). The neural fields of ``--map online`` start on
    it (:func:`scene_field`), so that no method knows the scene's geometry before its camera shows it."""
    from dataclasses import replace as replace_

    from ..fields.active import optimistic_grid
    from ..fields.online import OnlineMap

    return replace_(scene, grid=optimistic_grid(OnlineMap.like(scene.grid).to_grid()), cache={})


def scene_field(scene, cache: Path, cfg: NavConfig, log=print):
    """The scene's neural time field (clearance speed, and ``cfg.field_conditions`` more regimes' envelopes in
    training: :func:`field_conditions`), trained once and cached in ``cache`` by scene hash.

    A cached field is checked against what this run would train: its network configuration, its regimes and its
    training preset (:class:`~..fields.train.FieldTrainConfig`, stored since 2026-12-24; an older cache, the shipped
    one among them, carries none and is taken as it is), so a changed default never reuses a stale field.

    With ``cfg.map == "online"``: the untrained network of ``cfg.field_config()`` on the scene's
    :func:`blank_scene`, its landmarks spread over the whole box. Its head starts at zero, so ``T`` is the landmark
    bound ``U``; the planner re-solves the landmark times on each robot's map and fine-tunes the network there.
    Why not a network trained on the obstacle-free box: it learned to pull the bound down to the straight-line
    time, which walls then contradict, and its robots stalled more (README, "Planning on a map built online")."""
    from ..errors import CheckpointError
    from ..fields.checkpoint import load_field, save_field
    from ..fields.model import GeoSpeed
    from ..fields.train import FieldTrainConfig, initial_field, reachable_mask, train_field

    config = cfg.field_config()
    if cfg.map == "online":
        blank = blank_scene(scene).grid
        speed = GeoSpeed.for_robot(scene.robot)
        seed = FieldTrainConfig.quick().seed if cfg.quick else FieldTrainConfig().seed
        return initial_field(blank, config, speed, reachable_mask(blank, speed), landmark_seed=seed + 7).eval()
    path = cache / "fields" / field_cache_name(scene, cfg)
    train = FieldTrainConfig.quick() if cfg.quick else FieldTrainConfig().with_steps(cfg.field_train_steps)
    if path.exists():
        model, payload = load_field(path, grid=scene.grid)
        if model.config != config:
            raise CheckpointError(f"cached time field {str(path)!r} was trained with another configuration than its "
                                  f"name says ({model.config} != {config}); delete it to retrain")
        recorded = payload.get("meta", {}).get("conditions")
        if recorded is not None and recorded != [c.to_dict() for c in field_conditions(scene, cfg.field_conditions)]:
            raise CheckpointError(f"cached time field {str(path)!r} was trained under other regimes than "
                                  f"field_conditions={cfg.field_conditions} draws now; delete it to retrain")
        meta = payload.get("meta", {})
        stale = stale_training(meta.get("train", meta.get("train_config")), train)  # scene_field's, or train field's
        if stale:
            raise CheckpointError(f"cached time field {str(path)!r} was trained with another preset than this run's "
                                  f"({'; '.join(stale)}); delete it to retrain")
        return model
    t0 = time.perf_counter()
    res = train_field(scene, config, train, conditions=field_conditions(scene, cfg.field_conditions))
    speed = GeoSpeed.for_robot(scene.robot)
    save_field(path, res.model, speed=speed, grid=scene.grid,
               meta={"train_s": res.train_s, "steps": res.steps_run, "conditions": res.conditions,
                     "train": training_record(train)})
    log(f"trained the time field of {scene.path or 'the scene'} in "
        f"{time.perf_counter() - t0:.0f} s ({train.steps} steps) -> {path}")
    return res.model.eval()


# -- one method on the episodes of one scene ------------------------------------------------------------------------
def build_planner(spec, scene, eps, models: NavModels, params: np.ndarray, history: int, plan_cfg=None,
                  map_kind: str = "known", camera=None):
    """The :class:`~.planner.Planner` of method ``spec`` for episodes ``eps`` of ``scene``, on the scene's grid
    (``map_kind="known"``) or on maps built online from ``camera`` (a ``CameraConfig``, the environment's)."""
    from ..data.fields import meta_vector
    from ..fields.model import GeoSpeed
    from .maps import KnownMaps, OnlineMaps
    from .predictors import KinematicPredictor, SimulatorPredictor, WorldModelPredictor
    from .timefield import GridTimeToGo, NeuralTimeToGo

    plan_cfg = plan_cfg or PlannerConfig()
    robot = scene.robot
    margins = plan_cfg.cost.margin, plan_cfg.projection.margin
    goals = np.array([e.goal for e in eps])
    if map_kind == "online":
        maps = OnlineMaps(scene.grid, robot, goals, camera, *margins)
    else:
        maps = KnownMaps(scene.grid, robot, goals, *margins)
    # what the fields start from: the scene's grid, or (online) the empty map every robot starts with
    g, blocked = maps.planning_grid(0), maps.blocked(0)
    geo = GeoSpeed.for_robot(robot)

    def speed_model(i, grid):
        """The fixed speed of the method on ``grid``: ``s_geo``, or the true envelope ``s*`` of episode ``i``."""
        if spec.speed == "true":
            return ground_margin_speed(eps[i].regime.speed_grid(grid, robot), grid, plan_cfg.ground_margin)
        return geo.grid(grid).astype(np.float32)

    s_geo = geo.grid(g).astype(np.float32)
    # "eff" replaces these with the decoded speed at the first cycle
    speeds = [speed_model(i, g) if spec.speed == "true" else s_geo.copy() for i in range(len(eps))]
    if spec.field == "grid":
        field_ = GridTimeToGo(g, blocked, goals, speeds)
    else:
        si = eps[0].scene
        # a fine-tuned field was tuned on the scene's geometry: online, pcntf-ft starts untrained like the others
        tuned = models.finetuned_fields.get(si) if spec.predictor == "elwm-ft" and not maps.online else None
        # online, every neural field re-solves its landmarks on the robot's map (pcntf-noresolve excepted)
        resolve = spec.resolves_landmarks or (maps.online and spec.resolve_landmarks)
        field_ = NeuralTimeToGo(tuned if tuned is not None else models.fields[si], g, blocked, goals, s_geo,
                                resolve_landmarks=resolve, route=plan_cfg.route)
    if spec.predictor == "kinematic":
        pred = KinematicPredictor()
    elif spec.predictor == "simulator":
        pred = SimulatorPredictor([scene], params, np.zeros(len(eps), np.int64), history)
    else:
        wm = models.world_model(spec.predictor)
        meta = np.array([meta_vector(e.regime.robot(robot)) for e in eps], np.float32)
        pred = WorldModelPredictor(wm, models.decoders[spec.predictor], meta, spec.predictor, spec.shuffle_M)
    return Planner(spec.name, scene.grid, robot, field_, pred, speeds, condition=spec.speed == "eff",
                   config=plan_cfg, planner=spec.search, maps=maps,
                   speed_model=None if spec.speed == "eff" else speed_model)


def run_episodes(spec, scene, eps, models: NavModels, cfg: NavConfig, seed: int, max_cycles: int | None = None,
                 plan_cfg=None) -> dict:
    """Drive episodes ``eps`` of ``scene`` closed-loop with method ``spec`` in one batch of the environment;
    returns per-episode arrays (``success``, ``time``, ``length``, ``collision``, ``trajectory``, ...) and the
    planner (for its timings)."""
    from ..env.vector import EnvConfig, NavVectorEnv, history_for
    from .predictors import History

    wm = models.world_model(spec.world_model) or models.elwm
    hist_len = wm.cfg.history if wm is not None else 8
    params = np.stack([e.regime.params(scene.robot) for e in eps])
    history = max(3, history_for([e.regime.actuation_delay for e in eps], 0.1))
    limits = np.array([int(math.ceil(e.time_limit / 0.1)) for e in eps])
    if max_cycles is not None:
        limits = np.minimum(limits, max_cycles)
    online = cfg.map == "online"
    env_cfg = EnvConfig(goal_radius=cfg.goal_radius, history=history, render=online or spec.world_model is not None)
    env = NavVectorEnv([scene], env_cfg)
    obs = env.reset([e.start for e in eps], params, 0, [e.goal for e in eps], seed=seed, max_steps=limits)
    planner = build_planner(spec, scene, eps, models, params, history, plan_cfg or cfg.planner_config(spec),
                            map_kind=cfg.map, camera=env_cfg.camera_config())
    hist = History(hist_len)
    hist.push(obs, env)
    traj = [env.state[:, :3].copy()]
    length = np.zeros(len(eps))
    while not env.done.all():
        cmd = planner.act(hist, env.past[:, -1], active=~env.done)
        before = env.state[:, :2].copy()
        obs, _, _, _, info = env.step(cmd)
        length += np.linalg.norm(info["state"][:, :2] - before, axis=1)
        hist.push(obs, env)
        traj.append(env.state[:, :3].copy())
    t = env.done_step * 0.1
    success = env.goal_reached & ~env.collision
    return dict(success=success, time=t, length=length, collision=env.collision.copy(),
                trajectory=np.stack(traj, 1), planner=planner)


def episode_residual(planner, i: int, goal, n: int = 2000, seed: int = 0) -> float:
    """Mean ``|S |grad T| - 1|`` of robot ``i``'s field against its planning speed at ``n`` free points (the
    field's own ``T(x, g)``, also under route following)."""
    from ..eikonal.residual import residual_points

    g = planner.field.grids[i]  # the map the field was last solved on (the scene's, or the robot's online map)
    pts = residual_points(g, n, goal=np.asarray(goal)[None], blocked=planner.field.blockeds[i], seed=seed)
    _, grad = planner.field.query_subset([i], pts[None], along_route=False)
    s = g.sample(planner.speed_grids[i], pts)
    ok = s > 1e-3
    return float(np.abs(s[ok] * np.linalg.norm(grad[0][ok], axis=1) - 1.0).mean())


# -- metrics --------------------------------------------------------------------------------------------------------
def wilson_interval(successes: int, n: int, z: float = 1.959964) -> list[float]:
    """The Wilson score interval of a binomial proportion (95% by default)."""
    if n == 0:
        return [0.0, 1.0]
    p = successes / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    # at p = 0 or 1 the interval ends exactly at the bound; round-off must not move it past the estimate
    return [0.0 if successes == 0 else max(0.0, c - h), 1.0 if successes == n else min(1.0, c + h)]


def episode_scores(success, time_s, length, t_star, geodesic) -> dict:
    """Per-episode ``spl`` and ``time_spl`` (0 on failure)."""
    success = np.asarray(success, bool)
    spl = np.where(success, geodesic / np.maximum(length, geodesic), 0.0)
    tspl = np.where(success, t_star / np.maximum(time_s, t_star), 0.0)
    return {"spl": spl, "time_spl": tspl}


def episode_rows(res: dict, eps, seeds) -> list[dict]:
    """The metric rows of the episodes ``eps`` driven in one :func:`run_episodes` result ``res`` (``seeds``: the
    residual points' seed of each)."""
    sc = episode_scores(res["success"], res["time"], res["length"], np.array([e.t_star for e in eps]),
                        np.array([e.geodesic for e in eps]))
    field = res["planner"].field
    none = np.zeros(len(eps), np.int64)  # a field that follows no route (a grid field) counts nothing
    routes = {f"route_{k}": getattr(field, k, none) for k in ("descents", "unmet", "kept", "landmark_routes")}
    return [dict(success=bool(res["success"][j]), collision=bool(res["collision"][j]), time=float(res["time"][j]),
                 length=float(res["length"][j]), spl=float(sc["spl"][j]), time_spl=float(sc["time_spl"][j]),
                 resolves=int(res["planner"].resolves[j]), **{k: int(v[j]) for k, v in routes.items()},
                 map_known=res["planner"].maps.known_fraction(j),
                 residual=episode_residual(res["planner"], j, e.goal, seed=int(seed)))
            for j, (e, seed) in enumerate(zip(eps, seeds))]


def summarise(rows: list[dict]) -> dict:
    """The JSON block of one method over episode rows (``success``, ``spl``, ``time_spl``, ``collision``,
    ``residual``, ``resolves``)."""
    n = len(rows)
    s = int(sum(r["success"] for r in rows))
    mean = lambda k: float(np.mean([r[k] for r in rows])) if n else float("nan")  # noqa: E731
    return {"episodes": n, "success_rate": s / n if n else float("nan"), "spl": mean("spl"),
            "time_spl": mean("time_spl"), "collision_rate": mean("collision"), "eikonal_residual": mean("residual"),
            "resolves_mean": mean("resolves"), "route_descents_mean": mean("route_descents"),
            "route_unmet_mean": mean("route_unmet"), "route_kept_mean": mean("route_kept"),
            "route_landmark_mean": mean("route_landmark_routes"),
            "map_known_mean": mean("map_known"),
            "success_ci": wilson_interval(s, n)}


#: The Warp modules a navigation worker launches (the simulator, the renderer, the grid solver).
NAV_KERNELS = ("kernels.eikonal", "kernels.rollout", "kernels.sensors")


def warm_nav_kernels() -> None:
    """Load :data:`NAV_KERNELS` in this process (compiling them into Warp's shared cache if needed) before navigation
    workers start, so that they only read finished cache entries."""
    from ..runtime import load_kernel_modules

    load_kernel_modules(*NAV_KERNELS)


def nav_workers(workers: int | None = None, ray_address: str | None = None):
    """The :class:`~pcntf_warp._src.parallel.Workers` of :func:`evaluate_nav` (enter it early to find a bad option
    or an unreachable Ray cluster before any work)."""
    from ..parallel import Workers

    return Workers(workers, ray_address, warm=warm_nav_kernels)


def _run_nav_jobs(jobs, start, report, scenes, eps, models: NavModels, cfg: NavConfig, threads: int) -> list[dict]:
    """Run ``jobs``, ``(method, scene index)`` pairs, each the episodes of that scene in one :func:`run_episodes`
    batch (seeded by the scene) with ``threads`` torch threads (restored afterwards): per job its episode indices,
    metric rows and, for scene 0, the trajectories."""
    from ..runtime import torch_threads

    out = []
    with torch_threads(int(threads)):
        for name, si in jobs:
            idx = [i for i, e in enumerate(eps) if e.scene == si]
            sub = [eps[i] for i in idx]
            res = run_episodes(METHODS[name], scenes[si], sub, models, cfg, seed=cfg.seed * 1000 + si)
            out.append(dict(episodes=idx, rows=episode_rows(res, sub, seeds=idx),
                            trajectory=res["trajectory"] if si == 0 else None))
            report(len(sub))
    return out


def evaluate_nav(scene_paths, scenes, cfg: NavConfig, models: NavModels, out: Path | None = None, progress=None,
                 log=print, workers=None) -> dict:
    """Run every method of ``cfg`` on the same episodes of ``scenes``; returns the JSON of ``pcntf eval nav``.

    For each method, the episodes of each scene are one batch. ``workers`` (a number of local processes, or the
    entered :func:`nav_workers`, also for Ray) runs the scenes' batches side by side; default: one after another in
    this process. Every batch runs with this process's torch thread count, wherever it runs, and a batch is the same
    batch whoever runs it, so the episodes' results do not depend on ``workers`` (with N workers on C cores, give
    each C / N threads: ``torch.set_num_threads``, ``pcntf eval nav --threads``). One scene is one batch: nothing to
    share out. ``workers`` is closed when every method's batches are done; then the methods' single-robot latency
    runs follow, in this process, each after an untimed warm-up of two cycles (so that the one-time costs of a first
    cycle, which a serial run's batches have already paid, are paid in both cases before the clock starts). Idle
    workers left open slowed this process's torch by 1.7-2.8x (ANTF 4.2 -> 7.3 ms median, PC-NTF about 40 -> 110
    ms, 2 torch threads here, 1-2 in each worker); closed, the latency is the serial run's."""
    import torch

    from ..parallel import Workers
    from ..sim.sensors import portable_scenes

    if not isinstance(workers, Workers):
        with nav_workers(workers) as pool:
            return evaluate_nav(scene_paths, scenes, cfg, models, out, progress, log, pool)
    from ..io import write_json

    eps = plan_episodes(scenes, cfg.episodes, cfg)
    scene_ids = sorted({e.scene for e in eps})
    source = scenes if workers.serial else portable_scenes(scenes)
    threads = torch.get_num_threads()
    rows = {m: [] for m in cfg.methods}
    trajectories = {}
    for name in cfg.methods:
        done = workers.map_shards(_run_nav_jobs, [(name, si) for si in scene_ids], source, eps, models, cfg, threads,
                                  chunks=len(scene_ids), progress=progress, what=f"{name} episodes of scene")
        for job in (j for part in done for j in part):
            for i, row in zip(job["episodes"], job["rows"]):
                rows[name].append(dict(episode=i, split=eps[i].split, **row))
            if job["trajectory"] is not None:
                trajectories[name] = job["trajectory"]
        log(f"{name}: success {np.mean([r['success'] for r in rows[name]]):.2f}")
        if out is not None:  # what is finished survives an interrupted run
            write_json(out / "nav.partial.json", {"methods": {m: summarise(rows[m]) for m in rows if rows[m]},
                                                  "per_episode": rows})
    workers.close()  # idle workers slow this process's torch (see above): the latency runs go without them
    latency = {}
    for name in cfg.methods:
        spec = METHODS[name]
        # one robot (two for the shuffled-M ablation, which swaps M between robots)
        first = [e for e in eps if e.scene == eps[0].scene][: 2 if spec.shuffle_M else 1]
        for cycles in (2, cfg.latency_cycles):  # the warm-up, then the timed run
            lat_res = run_episodes(spec, scenes[first[0].scene], first, models, cfg, seed=cfg.seed,
                                   max_cycles=cycles)
        latency[name] = {**latency_summary(lat_res["planner"].timings),
                         "latency_resolves": int(lat_res["planner"].resolves.sum())}
        log(f"{name}: latency median {latency[name].get('latency_ms_median', float('nan')):.1f} ms")
    result = {"episodes": len(eps), "suite_scenes": [str(p) for p in scene_paths], "methods": {}, "splits": {},
              "config": {**{k: (list(v) if isinstance(v, tuple) else v) for k, v in cfg.__dict__.items()},
                         "field_train_steps": cfg.field_train_steps},
              "regime_mix": dict(REGIME_MIX)}
    for name in cfg.methods:
        result["methods"][name] = {**summarise(rows[name]), **latency[name]}
    splits = sorted({e.split for e in eps})
    for split in [*splits, OUTSIDE]:
        block = {}
        for name in cfg.methods:
            sel = [r for r in rows[name] if (r["split"] != "in_range" if split == OUTSIDE else r["split"] == split)]
            if sel:
                block[name] = summarise(sel)
        if block:
            result["splits"][split] = {"methods": block}
    result["per_episode"] = {name: rows[name] for name in cfg.methods}
    result["episode_table"] = [dict(scene=e.scene, start=list(e.start), goal=list(e.goal), split=e.split,
                                    regime=e.regime.vector(), t_star=e.t_star, geodesic=e.geodesic) for e in eps]
    if out is not None:
        plot_trajectories(scenes[0], [e for e in eps if e.scene == 0], trajectories, out / "trajectories.png")
        result["figure"] = str(out / "trajectories.png")
    return result


def plot_trajectories(scene, eps, trajectories: dict, dest: Path) -> None:
    """One panel per method: the episodes ``eps`` of ``scene``, same starts and goals, as driven."""
    import matplotlib

    from ..io import new_figure, save_figure
    from ..scenes.render import plot_scene

    names = list(trajectories)
    cols = min(3, len(names))
    rows = int(math.ceil(len(names) / cols))
    g = scene.grid
    aspect = g.shape[0] / max(g.shape[1], 1)
    fig, axes = new_figure(rows, cols, figsize=(4.5 * cols, max(3.5, 4.0 * aspect) * rows))
    axes = np.asarray(axes).reshape(rows, cols)
    cmap = matplotlib.colormaps["tab10"]
    for ax, name in zip(axes.flat, names):
        plot_scene(scene, ax=ax, episodes=False, title=name)
        tr = trajectories[name]
        for j, e in enumerate(eps):
            ax.plot(tr[j, :, 0], tr[j, :, 1], "-", color=cmap(j % 10), lw=1.2)
            ax.plot(*e.start[:2], "o", color=cmap(j % 10), ms=4)
            ax.plot(*e.goal, "*", color=cmap(j % 10), ms=8)
        if ax.get_legend() is not None:
            ax.get_legend().remove()
    for ax in list(axes.flat)[len(names):]:
        ax.axis("off")
    save_figure(fig, dest)
