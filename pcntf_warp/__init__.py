"""pcntf-warp: differentiable simulation for physics-aware robot navigation.

Public modules (each a thin layer over ``pcntf_warp._src``):

- :mod:`pcntf_warp.scenes`: USD scene convention, authoring, loading through Newton, procedural suites, ROS maps.
- :mod:`pcntf_warp.sim`: batched differentiable differential-drive rollouts, energy bookkeeping, sensors.
- :mod:`pcntf_warp.eikonal`: grid Eikonal solver, speed models, queries, geodesics.
- :mod:`pcntf_warp.data`: interaction datasets (simulation, on-disk format, training windows).
- :mod:`pcntf_warp.wm`: ELWM, the energy-structured latent world model, and the generic baseline.
- :mod:`pcntf_warp.errors`: the error types raised on bad input.

Heavy dependencies (pxr, newton, torch, trimesh, matplotlib) are imported only when used.
"""

__version__ = "0.1.0"
