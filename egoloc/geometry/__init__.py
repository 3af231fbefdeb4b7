"""Geometry: camera models, poses and Sim3, back-projection and multi-view aggregation.

Conventions live in the module docstrings that own them: :mod:`egoloc.geometry.camera`
(camera axes, pixel centres, z-depths), :mod:`egoloc.geometry.pose` (``T_world_cam``,
COLMAP's ``cam_from_world`` at the boundary, scan vs annotation frame) and
:mod:`egoloc.geometry.sim3` (similarity transforms).
"""

from egoloc.geometry.aggregate import AGGREGATIONS, aggregate
from egoloc.geometry.camera import MODELS, Camera
from egoloc.geometry.localize import backproject, box_center, to_camera_frame, triangulate
from egoloc.geometry.pose import (
    R_SCAN_FROM_ANNOTATION,
    annotation_to_scan,
    camera_center,
    invert_pose,
    look_at,
    make_pose,
    pose_from_colmap,
    pose_to_colmap,
    rotation_about_axis,
    rotation_angle_deg,
    scan_to_annotation,
    transform_points,
)
from egoloc.geometry.sim3 import (
    Sim3,
    estimate_sim3,
    estimate_sim3_from_poses,
    estimate_sim3_ransac,
)

__all__ = [
    "AGGREGATIONS",
    "MODELS",
    "R_SCAN_FROM_ANNOTATION",
    "Camera",
    "Sim3",
    "aggregate",
    "annotation_to_scan",
    "backproject",
    "box_center",
    "camera_center",
    "estimate_sim3",
    "estimate_sim3_from_poses",
    "estimate_sim3_ransac",
    "invert_pose",
    "look_at",
    "make_pose",
    "pose_from_colmap",
    "pose_to_colmap",
    "rotation_about_axis",
    "rotation_angle_deg",
    "scan_to_annotation",
    "to_camera_frame",
    "transform_points",
    "triangulate",
]
