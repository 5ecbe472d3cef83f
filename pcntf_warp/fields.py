"""Neural time fields ``T(xs, xg) = |xg - xs| / tau(xs, xg)`` (NTFields structure, symmetric in start and goal,
one network per scene), initialised from the grid Eikonal solver and refined with the Eikonal PINN loss.

Example::

    from pcntf_warp.scenes import load_scene
    from pcntf_warp.fields import train_field, evaluate_field, save_field, load_field
    scene = load_scene("scenes/rooms_0.usda")
    result = train_field(scene)
    save_field("out/field/field.pt", result.model, speed=GeoSpeed.for_robot(scene.robot), grid=scene.grid)

Active NTF (an empty map, built from the depth camera; the field updated every cycle within a step budget)::

    from pcntf_warp.fields import ActiveField, ActiveConfig, OnlineMap
    active = ActiveField(model, speed, OnlineMap.like(scene.grid), ActiveConfig(steps_per_cycle=20))
    active.observe(poses, depth, rgb)      # frames of this cycle
    record = active.update(goal)           # {'steps': ..., 'seconds': ..., 'eikonal': ...}

Routes (the field's own bidirectional route, followed from the start: the landmark field's ``-grad T`` stalls at its
landmarks)::

    from pcntf_warp.fields import RouteConfig, follow_route, route_time
    route = follow_route(model, scene.grid, speed_grid, blocked, start, goal, RouteConfig())
    t, grad = route_time(route, points, scene.grid, speed_grid, blocked, RouteConfig())
"""

from ._src.fields import (
    CHECKPOINT_NAME,
    ActiveConfig,
    ActiveField,
    FieldConfig,
    FieldTrainConfig,
    FieldTrainResult,
    GeoSpeed,
    OnlineMap,
    OnlineMapConfig,
    Route,
    RouteConfig,
    TimeField,
    choose_route,
    descend_routes,
    evaluate_field,
    follow_paths,
    follow_route,
    load_field,
    ntf_speed_loss,
    optimistic_grid,
    route_time,
    save_field,
    save_plots,
    scene_box,
    scene_hash,
    tour_poses,
    train_field,
    train_online,
    truncated_sdf,
)

__all__ = [
    "ActiveConfig", "ActiveField", "OnlineMap", "OnlineMapConfig", "optimistic_grid", "tour_poses", "train_online",
    "truncated_sdf", "CHECKPOINT_NAME", "FieldConfig", "FieldTrainConfig", "FieldTrainResult", "GeoSpeed", "TimeField",
    "evaluate_field", "follow_paths", "load_field", "ntf_speed_loss", "save_field", "save_plots", "scene_box",
    "scene_hash", "train_field", "Route", "RouteConfig", "choose_route", "descend_routes", "follow_route", "route_time",
]
