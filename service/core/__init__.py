"""The ARAS engine: pure algorithms with no HTTP (camera geometry, risk fusion, road plane, dynamics, planner)."""

from service.core.camera import CameraMount, Extrinsics, Intrinsics, extrinsics_from_mount, project_points
from service.core.dynamics import BikeParams, simulate
from service.core.errors import InputError
from service.core.fusion import FusionWeights, Hazard, HazardBreakdown, RiskMap, fuse_risk_map
from service.core.planner import (
    BikeState,
    CostWeights,
    Obstacle,
    Planner,
    PlannerConfig,
    PlanRequest,
    PlanResult,
)
from service.core.road_plane import DepthEstimate, RoadPlaneParams, estimate_hazard_depths

__all__ = [
    "BikeParams",
    "BikeState",
    "CameraMount",
    "CostWeights",
    "DepthEstimate",
    "Extrinsics",
    "FusionWeights",
    "Hazard",
    "HazardBreakdown",
    "InputError",
    "Intrinsics",
    "Obstacle",
    "PlanRequest",
    "PlanResult",
    "Planner",
    "PlannerConfig",
    "RiskMap",
    "RoadPlaneParams",
    "estimate_hazard_depths",
    "extrinsics_from_mount",
    "fuse_risk_map",
    "project_points",
    "simulate",
]
