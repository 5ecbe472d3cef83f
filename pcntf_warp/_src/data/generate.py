"""Interaction datasets for world-model training, simulated across scenes, surfaces, payloads and actuation.

Each *episode* is one robot driving for ``steps`` control steps through a scene under one physical regime, with a
reactive exploration policy (smoothly varying commands that turn away from walls it is about to hit). The episode
records what the robot senses (RGB-D frames, IMU, odometry, its own commands, its meta-information) and what
really happened (pose, twist, path length, kinetic energy, energy flows, contacts, the regime's values).

A regime is a robot configuration (payload, actuation delay, motor time constant) and a ground modifier (scales of
friction and rolling resistance applied to the scene's materials). Splits (whole episodes, so no window ever
straddles two splits):

- ``train`` / ``val``: training scenes (rooms and terrain suites) under training regimes (payload <= 32 kg,
  delay <= 0.10 s, motor time constant <= 0.18 s, friction scale >= 0.5, rolling scale <= 1.8);
- ``extrap_actuation``: the training scenes with a delay >= 0.2 s or a motor time constant >= 0.35 s (or both),
  the payload and ground from training;
- ``extrap_payload``: payloads of 48-80 kg, actuation and ground from training;
- ``extrap_ground``: grounds on which traction binds (friction scales that put ``mu g`` below the robot's
  ``max_accel`` on every material) or rolling scales >= 2, the robot configuration from training;
- ``heldout_scene``: held-out geometry (the ``heldout`` suite's corridors, loops and halls) under training regimes.

No extrapolation split shares a regime value of its factor with training: each tests one factor outside the
training range, the other factors inside it. The on-disk format is in :mod:`.store`.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from ..errors import ArgumentError
from .fields import REGIME_COLUMNS, meta_vector

SPLITS = ("train", "val", "extrap_actuation", "extrap_payload", "extrap_ground", "heldout_scene")
#: The extrapolation splits, one physical factor outside the training range each.
EXTRAP_SPLITS = ("extrap_actuation", "extrap_payload", "extrap_ground")



@dataclass(frozen=True)
class DatasetConfig:
    """What to simulate. Sizes are numbers of episodes; each episode has ``steps`` control steps of 0.1 s.

    The robot configurations (``configs``) and ground modifiers (``surfaces``) are tables whose indices the shards
    store (``config_id``, ``surface_id``); training values come first, then the extrapolation values.
    """

    seed: int = 0
    steps: int = 48
    train_rooms: int = 6  # rooms-suite scenes used for training (seeds 0..n-1)
    train_terrain: int = 4  # terrain-suite scenes used for training
    heldout_scenes: int = 6  # heldout-suite scenes
    episodes_train: int = 1200
    episodes_val: int = 150
    episodes_extrap: int = 200  # per extrapolation split
    episodes_heldout_scene: int = 200
    payloads: tuple[float, ...] = (0.0, 8.0, 16.0, 24.0, 32.0)  # [kg]
    delays: tuple[float, ...] = (0.0, 0.05, 0.1)  # [s]
    motor_time_constants: tuple[float, ...] = (0.1, 0.14, 0.18)  # [s]
    ground_modifiers: tuple[tuple[float, float], ...] = (  # (friction scale, rolling-resistance scale)
        (1.0, 1.0), (0.7, 1.0), (1.2, 0.8), (0.5, 1.3), (0.85, 1.6), (0.6, 1.8))
    extrap_payloads: tuple[float, ...] = (48.0, 64.0, 80.0)  # [kg]
    extrap_delays: tuple[float, ...] = (0.2, 0.3)  # [s]
    extrap_motor_time_constants: tuple[float, ...] = (0.35, 0.45)  # [s]
    # friction x0.12-0.16 puts mu g below max_accel (1.5 m/s^2) on every material (carpet 0.9 -> 1.41 m/s^2)
    extrap_ground_modifiers: tuple[tuple[float, float], ...] = ((0.12, 1.0), (0.16, 1.2), (1.0, 2.2), (0.7, 2.6))
    camera_width: int = 32
    camera_height: int = 24

    @staticmethod
    def quick() -> "DatasetConfig":
        """A tiny dataset for tests and smoke runs (seconds to generate)."""
        return DatasetConfig(steps=44, train_rooms=2, train_terrain=1, heldout_scenes=2, episodes_train=40,
                             episodes_val=10, episodes_extrap=8, episodes_heldout_scene=8)

    def __post_init__(self):
        seed_ok = isinstance(self.seed, (int, np.integer)) and not isinstance(self.seed, bool)
        if not (seed_ok and 0 <= self.seed < 2**32):
            raise ArgumentError(f"DatasetConfig.seed must be an integer in [0, 2**32), got {self.seed!r}")
        if self.steps < 4:
            raise ArgumentError(f"DatasetConfig.steps must be >= 4, got {self.steps}")
        for name in ("episodes_train", "episodes_val", "episodes_extrap", "episodes_heldout_scene"):
            if getattr(self, name) < 1:
                raise ArgumentError(f"DatasetConfig.{name} must be >= 1")
        for name, train, extrap in (("payloads", self.payloads, self.extrap_payloads),
                                    ("delays", self.delays, self.extrap_delays),
                                    ("motor_time_constants", self.motor_time_constants,
                                     self.extrap_motor_time_constants)):
            if not train or not extrap or min(extrap) <= max(train):
                raise ArgumentError(f"DatasetConfig.extrap_{name} must all exceed every value of {name}, "
                                    f"got {extrap} against {train}")
        if not self.ground_modifiers or not self.extrap_ground_modifiers:
            raise ArgumentError("DatasetConfig.ground_modifiers and extrap_ground_modifiers must be non-empty")
        if set(self.ground_modifiers) & set(self.extrap_ground_modifiers):
            raise ArgumentError("DatasetConfig.extrap_ground_modifiers must not repeat a training ground modifier")

    @property
    def configs(self) -> list[tuple[float, float, float]]:
        """All robot configurations ``(payload, delay, motor time constant)``; the config id is the index.

        Training configurations first, then those of ``extrap_actuation`` (a delay or a time constant, or both,
        beyond training), then those of ``extrap_payload``."""
        return [*self.train_configs(), *self.actuation_configs(), *self.payload_configs()]

    def train_configs(self) -> list[tuple[float, float, float]]:
        return [(p, d, t) for p in self.payloads for d in self.delays for t in self.motor_time_constants]

    def actuation_configs(self) -> list[tuple[float, float, float]]:
        delays, taus = (*self.delays, *self.extrap_delays), (*self.motor_time_constants,
                                                              *self.extrap_motor_time_constants)
        return [(p, d, t) for p in self.payloads for d in delays for t in taus
                if d in self.extrap_delays or t in self.extrap_motor_time_constants]

    def payload_configs(self) -> list[tuple[float, float, float]]:
        return [(p, d, t) for p in self.extrap_payloads for d in self.delays for t in self.motor_time_constants]

    @property
    def surfaces(self) -> list[tuple[float, float]]:
        """All ground modifiers ``(friction scale, rolling scale)``: training first; the surface id is the index."""
        return [*self.ground_modifiers, *self.extrap_ground_modifiers]

    def regime_pools(self, split: str) -> tuple[list[int], list[int]]:
        """``(config ids, surface ids)`` the episodes of ``split`` draw from."""
        n_train, n_act = len(self.train_configs()), len(self.actuation_configs())
        train_c = list(range(n_train))
        train_s = list(range(len(self.ground_modifiers)))
        if split == "extrap_actuation":
            return list(range(n_train, n_train + n_act)), train_s
        if split == "extrap_payload":
            return list(range(n_train + n_act, len(self.configs))), train_s
        if split == "extrap_ground":
            return train_c, list(range(len(self.ground_modifiers), len(self.surfaces)))
        return train_c, train_s

    def split_size(self, split: str) -> int:
        if split in EXTRAP_SPLITS:
            return self.episodes_extrap
        return getattr(self, f"episodes_{split}")

    def max_delay(self) -> float:
        """The longest actuation delay of any regime [s] (the command history the simulator keeps)."""
        return max(d for _, d, _ in self.configs)

    def regime(self, config_id: int, surface_id: int) -> list[float]:
        """The regime vector (``REGIME_COLUMNS``) of a config and a surface."""
        return [*self.configs[config_id], *self.surfaces[surface_id]]


@dataclass
class EpisodePlan:
    """What one episode simulates."""

    split: str
    scene_id: int
    config_id: int
    surface_id: int
    start: tuple[float, float, float]
    seed: int


@dataclass
class Episodes:
    """Recorded episodes of one split (arrays indexed ``[E, T, ...]``; see :mod:`.store` for the fields)."""

    arrays: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.arrays.get("config_id", ()))


def scene_specs(config: DatasetConfig) -> list[tuple[str, int]]:
    """``(suite, seed)`` of every scene of the dataset; the scene id is the index."""
    return ([("rooms", s) for s in range(config.train_rooms)] + [("terrain", s) for s in range(config.train_terrain)]
            + [("heldout", s) for s in range(config.heldout_scenes)])


def plan_episodes(config: DatasetConfig, scenes) -> list[EpisodePlan]:
    """Assign every episode its split, scene, regime and start pose, reproducibly from ``config.seed``."""
    from ..scenes.suites import reachable_components

    rng = np.random.default_rng([config.seed, 1])
    specs = scene_specs(config)
    train_scenes = [i for i, (suite, _) in enumerate(specs) if suite != "heldout"]
    heldout_scenes = [i for i, (suite, _) in enumerate(specs) if suite == "heldout"]
    free_points = {}
    for i, scene in enumerate(scenes):
        g = scene.grid
        labels = reachable_components(g, scene.robot.footprint_radius + 0.25)
        xs, ys = g.cell_centers()
        iy, ix = np.nonzero(labels >= 0)
        free_points[i] = np.stack([xs[ix], ys[iy]], axis=1)

    plans = []
    for split in SPLITS:
        configs, surfaces = config.regime_pools(split)
        scene_pool = heldout_scenes if split == "heldout_scene" else train_scenes
        for _ in range(config.split_size(split)):
            config_id, surface_id = int(rng.choice(configs)), int(rng.choice(surfaces))
            scene_id = int(rng.choice(scene_pool))
            pts = free_points[scene_id]
            x, y = pts[int(rng.integers(len(pts)))]
            plans.append(EpisodePlan(split, scene_id, config_id, surface_id,
                                     (float(x), float(y), float(rng.uniform(-math.pi, math.pi))),
                                     int(rng.integers(2**31))))
    return plans


def episode_noise(seed: int, steps: int) -> np.ndarray:
    """``[steps, 4]`` the exploration policy's randomness for one episode: two standard normals (speed, turn) and
    two uniforms (brake event, brake strength) per step, from the episode's own seed."""
    rng = np.random.default_rng(seed)
    return np.concatenate([rng.standard_normal((steps, 2)), rng.random((steps, 2))], axis=1)


def exploration_commands(noise, grid, robot, states, prev, dt: float) -> np.ndarray:
    """Next command ``[B, 2]`` of the exploration policy from current ``states [B, 10]``, the previous commands
    ``prev [B, 2]`` and this step's ``noise [B, 4]`` (:func:`episode_noise`).

    Commands vary smoothly (Ornstein-Uhlenbeck around a cruising speed) and turn away from obstacles: the policy
    probes the signed distance 0.5 m ahead, left-ahead and right-ahead and steers towards the clearer side when the
    way ahead closes in. It sometimes brakes hard or reverses, so the data shows the whole envelope.
    """
    x, y, psi = states[:, 0], states[:, 1], states[:, 2]

    def probe(angle, dist=0.5):
        return grid.sample("sdf", np.stack([x + dist * np.cos(psi + angle), y + dist * np.sin(psi + angle)], 1))

    ahead, left, right = probe(0.0), probe(0.6), probe(-0.6)
    theta = 1.0 - math.exp(-dt / 0.6)  # OU relaxation over ~0.6 s
    cruise = 0.6 * robot.max_speed
    v = prev[:, 0] + theta * (cruise - prev[:, 0]) + 0.12 * robot.max_speed * noise[:, 0]
    w = prev[:, 1] * (1 - theta) + 0.45 * robot.max_yaw_rate * noise[:, 1] * math.sqrt(theta)
    blocked = ahead < robot.footprint_radius + 0.2
    turn = np.where(left > right, 1.0, -1.0) * 0.8 * robot.max_yaw_rate
    v = np.where(blocked, np.minimum(v, 0.15 * robot.max_speed), v)
    w = np.where(blocked, turn, w)
    v = np.where(noise[:, 2] < 0.02, -0.3 * robot.max_speed * noise[:, 3], v)  # occasional hard brake / reverse
    v = np.clip(v, -0.4 * robot.max_speed, robot.max_speed)
    w = np.clip(w, -robot.max_yaw_rate, robot.max_yaw_rate)
    return np.stack([v, w], axis=1).astype(np.float32)


def simulate_episodes(plans: list[EpisodePlan], scenes, config: DatasetConfig, progress=None,
                      workers=None) -> Episodes:
    """Drive every planned episode of one split closed-loop (one control step at a time, episodes batched) and
    record it.

    The policy's randomness comes from each episode's seed, the sensor noise from seeds of the split keyed by the
    episode's index in the split, so no two splits share noise and an episode does not depend on which others
    share its batch: the episodes can be cut into contiguous chunks simulated by separate workers
    (``workers``: a :class:`~pcntf_warp._src.parallel.Workers`, or a number of local processes) with
    bit-identical results. ``progress`` (a tqdm bar or None) advances by one per robot-step.
    """
    from .. import parallel
    from ..sim.sensors import portable_scenes

    if not plans:
        return Episodes({})
    split = plans[0].split
    if any(p.split != split for p in plans):
        raise ArgumentError("simulate_episodes takes the episodes of one split")
    if not isinstance(workers, parallel.Workers):
        with parallel.Workers(workers, warm=warm_kernels) as pool:
            return simulate_episodes(plans, scenes, config, progress, pool)
    source = scenes if workers.serial else portable_scenes(scenes)
    update = progress.update if progress is not None else None
    parts = workers.map_shards(_simulate_chunk, plans, source, config, progress=update, what="episode")
    arrays = {k: np.concatenate([part[k] for part in parts]) for k in parts[0]}
    return Episodes(_finish(arrays, config, SPLITS.index(split)))


#: Modules a worker of :func:`simulate_episodes` imports; preloaded while the parent still builds the scenes.
WORKER_MODULES = ("pcntf_warp._src.data.generate", "pcntf_warp.sim", "pcntf_warp._src.sim.sensors",
                  "kernels.rollout", "kernels.sensors")


def warm_kernels() -> None:
    """Load (compiling once into Warp's shared kernel cache) every Warp module :func:`simulate_episodes` launches,
    so parallel workers only read finished cache entries."""
    from ..runtime import load_kernel_modules

    load_kernel_modules("kernels.rollout", "kernels.sensors")


def split_seed(config: DatasetConfig, split_index: int) -> int:
    """Seed of the sensor noise of one split (IMU ``seed``, camera ``seed + 1``)."""
    return int(np.random.default_rng([config.seed, 2, split_index]).integers(2**31))


def _simulate_chunk(plans, start: int, report, scenes, config: DatasetConfig) -> dict:
    """Simulate ``plans``, the episodes ``start ..`` of one split; every array but the IMU, which is cheap and
    computed over the whole split by :func:`_finish` (its noise counter is the episode's index in the split)."""
    from ...sim import Rollout, SimConfig
    from ..env.vector import EnvConfig, NavVectorEnv, history_for
    from ..sim.sensors import CameraConfig, SceneRenderer

    sim = SimConfig()
    n, steps = len(plans), config.steps
    seed = split_seed(config, SPLITS.index(plans[0].split))
    regimes = [_regime(p, config) for p in plans]
    params = np.stack([r.params(scenes[p.scene_id].robot) for r, p in zip(regimes, plans)])
    robots = [r.robot(scenes[p.scene_id].robot) for r, p in zip(regimes, plans)]
    # the command history reaches back as far as the longest actuation delay; frames are rendered afterwards, in
    # one batch, and the IMU over the whole split (see _finish)
    env = NavVectorEnv(scenes, EnvConfig(max_steps=steps, terminate_on_collision=False, render=False,
                                         history=history_for([config.max_delay()], sim.dt)), sim)
    env.reset([p.start for p in plans], params, world=[p.scene_id for p in plans])
    noise = np.stack([episode_noise(p.seed, steps) for p in plans])  # [E, T, 4]
    by_scene = {}
    for i, p in enumerate(plans):
        by_scene.setdefault(p.scene_id, []).append(i)

    sub_states = [env.state[:, None]]
    energy, contact, actions = [], [], []
    for t in range(steps):
        cmd = np.zeros((n, 2), np.float32)
        for sid, idx in by_scene.items():
            idx = np.asarray(idx)
            cmd[idx] = exploration_commands(noise[idx, t], scenes[sid].grid, robots[idx[0]], env.state[idx],
                                            env.past[idx, -1], sim.dt)
        _, _, _, _, info = env.step(cmd)
        sub_states.append(info["substates"])
        energy.append(info["energy"])
        contact.append(info["contact"])
        actions.append(cmd)
        report(n)
    roll = Rollout(np.concatenate(sub_states, axis=1), np.concatenate(energy, axis=1),
                   np.concatenate(contact, axis=1), sim.substeps, params, sim.dt)
    states = roll.states  # [E, T+1, 10]

    camera = CameraConfig(width=config.camera_width, height=config.camera_height)
    renderer = SceneRenderer(scenes)
    poses = states[:, :steps, :3]  # the frame seen at each step, before its command acts
    frames = renderer.render(poses.reshape(-1, 3), np.repeat([p.scene_id for p in plans], steps), camera,
                             seed=seed + 1, frame_offset=start * steps).reshape(n, steps, 4, camera.height,
                                                                                  camera.width)
    acts = np.stack(actions, axis=1)  # [E, T, 2]: command issued at each step
    prev_cmd = np.concatenate([np.zeros((n, 1, 2), np.float32), acts[:, :-1]], axis=1)
    psi = states[:, :steps, 2]
    v_body = np.cos(psi) * states[:, :steps, 3] + np.sin(psi) * states[:, :steps, 4]
    step_len = np.linalg.norm(np.diff(roll.substates[..., :2], axis=1), axis=2)
    progress_m = np.concatenate([np.zeros((n, 1)), roll.per_step(step_len)[:, :-1]], axis=1)
    meta = np.stack([meta_vector(robots[i]) for i in range(n)])
    kinetic = roll.kinetic_energy()[:, :: sim.substeps][:, :steps]
    return {
        "rgb": np.clip(np.round(frames[:, :, :3] * 255), 0, 255).astype(np.uint8),
        "depth": frames[:, :, 3].astype(np.float16),
        "prev_cmd": prev_cmd,
        "actions": acts.astype(np.float32),
        "meta": meta.astype(np.float32),
        "pose": states[:, :steps, :3].astype(np.float32),
        "twist": np.stack([v_body, states[:, :steps, 5]], axis=2).astype(np.float32),
        "progress": progress_m.astype(np.float32),
        "energy": roll.step_energy[:, :steps].astype(np.float32),  # during the step that starts at the index
        "kinetic": kinetic.astype(np.float32),
        "contact": roll.step_contact[:, :steps].astype(np.uint8),
        "scene_id": np.array([p.scene_id for p in plans], np.int64),
        "surface_id": np.array([p.surface_id for p in plans], np.int64),
        "config_id": np.array([p.config_id for p in plans], np.int64),
        "episode_seed": np.array([p.seed for p in plans], np.int64),
        "episode_id": np.arange(start, start + n, dtype=np.int64),
        "regime": np.array([config.regime(p.config_id, p.surface_id) for p in plans], np.float32),
        "substates": roll.substates,
        "params": params,
    }


def _finish(arrays: dict, config: DatasetConfig, split_index: int) -> dict:
    """The split's arrays from its concatenated chunks: the IMU over the whole split, then ``proprio``."""
    from ...sim import Rollout, SimConfig
    from ..sim.sensors import ImuConfig, imu_odometry
    from .fields import META_FIELDS

    sim, steps = SimConfig(), config.steps
    substates, params, prev_cmd = arrays.pop("substates"), arrays.pop("params"), arrays.pop("prev_cmd")
    roll = Rollout(substates, None, None, sim.substeps, params, sim.dt)
    imu = imu_odometry(roll, ImuConfig(), seed=split_seed(config, split_index))  # [E, T+1, 5]
    assert arrays["meta"].shape[1] == len(META_FIELDS)
    out = {}
    for name in ("rgb", "depth"):
        out[name] = arrays.pop(name)
    out["proprio"] = np.concatenate([imu[:, :steps], prev_cmd], axis=2).astype(np.float32)
    out.update(arrays)
    return out


def _regime(plan: EpisodePlan, config: DatasetConfig):
    from ..env.vector import Regime

    return Regime.from_vector(config.regime(plan.config_id, plan.surface_id))


def config_json(config: DatasetConfig) -> dict:
    d = asdict(config)
    d["configs"] = config.configs
    d["surfaces"] = config.surfaces
    d["regime_columns"] = [name for name, _ in REGIME_COLUMNS]
    d["splits"] = {split: {"configs": c, "surfaces": s} for split in SPLITS
                   for c, s in [config.regime_pools(split)]}
    d["scenes"] = [f"{suite}:{seed}" for suite, seed in scene_specs(config)]
    return d
