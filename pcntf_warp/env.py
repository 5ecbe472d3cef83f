"""The one closed loop: robots in USD scenes stepped on the Warp simulator.

- :class:`NavVectorEnv`: a batch of robots, explicit resets (no autoreset, so episodes stay paired across methods);
  the demo, the dataset generator and the navigation benchmark all step through it.
- :class:`NavEnv`: one robot as a ``gymnasium.Env`` (passes ``gymnasium.utils.env_checker.check_env``).

Example (success: the robot drives 1 m forward in about 1.4 s and ``info["goal_reached"]`` turns true)::

    from pcntf_warp.env import NavEnv, Regime
    env = NavEnv("scenes/rooms_0.usda", Regime(payload_mass=20.0, friction_scale=0.5))
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step([0.5, 0.0])
"""

from ._src.env.gym_env import REVERSE_FRACTION, NavEnv, check_query, sample_queries
from ._src.env.vector import EnvConfig, NavVectorEnv, Regime, history_for

__all__ = ["REVERSE_FRACTION", "EnvConfig", "NavEnv", "NavVectorEnv", "Regime", "check_query", "history_for",
           "sample_queries"]
