"""Write rollouts as animated USD: robots as time-sampled Xforms over the scene they drove in.

The output stage sublayers the scene file (by relative path), so any USD viewer shows the world and the robots
moving through it. Time codes are control steps (``timeCodesPerSecond = 1 / dt``).
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from ..io import atomic_path

ROLLOUT_COLORS = ((0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16), (0.58, 0.4, 0.74),
                  (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.5, 0.5, 0.5), (0.74, 0.74, 0.13), (0.09, 0.75, 0.81))


def write_rollouts_usd(dest, scene_path, poses: np.ndarray, dt: float, footprint_radius: float,
                       names: list[str] | None = None) -> None:
    """Write ``poses[B, T+1, 3]`` (x, y, psi per control step) as animated robots over the scene at
    ``scene_path``, to ``dest`` (``.usda``/``.usd``)."""
    from pxr import Usd

    dest = Path(dest)
    names = names or [f"robot_{i:03d}" for i in range(len(poses))]
    dest.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(dest) as tmp:
        # authored at the temporary path next to dest, so the relative sublayer resolves now and after the rename
        stage = Usd.Stage.CreateNew(str(tmp))
        stage.GetRootLayer().subLayerPaths.append(os.path.relpath(Path(scene_path).resolve(), dest.resolve().parent))
        _author_rollouts(stage, poses, dt, footprint_radius, names)
        stage.GetRootLayer().Save()


def _author_rollouts(stage, poses, dt, footprint_radius, names) -> None:
    from pxr import Gf, Usd, UsdGeom

    b, steps = poses.shape[:2]
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetStartTimeCode(0)
    stage.SetEndTimeCode(steps - 1)
    stage.SetTimeCodesPerSecond(1.0 / dt)
    stage.SetFramesPerSecond(1.0 / dt)
    stage.SetDefaultPrim(stage.OverridePrim("/World"))
    UsdGeom.Scope.Define(stage, "/World/Rollouts")
    for i, name in enumerate(names):
        xf = UsdGeom.Xform.Define(stage, f"/World/Rollouts/{name}")
        translate = xf.AddTranslateOp()
        rotate = xf.AddRotateZOp()
        for t in range(steps):
            x, y, psi = (float(v) for v in poses[i, t])
            translate.Set(Gf.Vec3d(x, y, 0.0), Usd.TimeCode(t))
            rotate.Set(math.degrees(psi), Usd.TimeCode(t))
        color = Gf.Vec3f(*ROLLOUT_COLORS[i % len(ROLLOUT_COLORS)])
        body = UsdGeom.Cylinder.Define(stage, xf.GetPath().AppendChild("Body"))
        body.CreateRadiusAttr(footprint_radius)
        body.CreateHeightAttr(0.25)
        body.CreateAxisAttr(UsdGeom.Tokens.z)
        UsdGeom.XformCommonAPI(body).SetTranslate(Gf.Vec3d(0, 0, 0.125))
        body.CreateDisplayColorAttr([color])
        nose = UsdGeom.Cube.Define(stage, xf.GetPath().AppendChild("Heading"))
        nose.CreateSizeAttr(1.0)
        api = UsdGeom.XformCommonAPI(nose)
        api.SetTranslate(Gf.Vec3d(0.6 * footprint_radius, 0, 0.27))
        api.SetScale(Gf.Vec3f(0.8 * footprint_radius, 0.06, 0.04))
        nose.CreateDisplayColorAttr([Gf.Vec3f(0.1, 0.1, 0.1)])
        path = UsdGeom.BasisCurves.Define(stage, f"/World/Rollouts/{name}_path")
        path.CreateTypeAttr(UsdGeom.Tokens.linear)
        path.CreateCurveVertexCountsAttr([steps])
        path.CreatePointsAttr([Gf.Vec3f(float(p[0]), float(p[1]), 0.02) for p in poses[i]])
        path.CreateWidthsAttr([0.03])
        path.CreateDisplayColorAttr([color])
    stage.GetRootLayer().customLayerData = {"pcntf:dt": float(dt), "pcntf:rollouts": int(b)}
