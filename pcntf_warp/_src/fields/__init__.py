"""Neural time fields: the goal-conditioned ``T(xs, xg)`` of the paper's PC-NTF, initialised from the grid
Eikonal solver and refined with the Eikonal PINN loss (see :mod:`.model`, :mod:`.train`, :mod:`.evaluate`)."""

from .active import ActiveConfig, ActiveField, optimistic_grid, tour_poses, train_online
from .checkpoint import CHECKPOINT_NAME, load_field, save_field
from .evaluate import evaluate_field, follow_paths, save_plots
from .model import FieldConfig, GeoSpeed, TimeField, scene_box, scene_hash
from .online import OnlineMap, OnlineMapConfig, truncated_sdf
from .route import Route, RouteConfig, choose_route, descend_routes, follow_route, route_time
from .train import FieldTrainConfig, FieldTrainResult, ntf_speed_loss, train_field

__all__ = [
    "ActiveConfig", "ActiveField", "OnlineMap", "OnlineMapConfig", "optimistic_grid", "tour_poses", "train_online",
    "truncated_sdf", "CHECKPOINT_NAME", "FieldConfig", "FieldTrainConfig", "FieldTrainResult", "GeoSpeed", "TimeField",
    "evaluate_field", "follow_paths", "load_field", "ntf_speed_loss", "save_field", "save_plots", "scene_box",
    "scene_hash", "train_field", "Route", "RouteConfig", "choose_route", "descend_routes", "follow_route", "route_time",
]
