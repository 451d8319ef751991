"""Poses, cameras, rotations and crop geometry."""

from surfemb_core.geometry.crop import (
    CropTransform,
    crop_source_region,
    inference_crop,
    inference_crops,
    training_crop,
    warp_crop,
    warp_crops,
)
from surfemb_core.geometry.pose import Camera, Pose, check_K, project
from surfemb_core.geometry.rotations import (
    axis_angle_to_matrix,
    matrix_to_axis_angle,
    matrix_to_quaternion,
    quaternion_to_matrix,
    random_rotations,
    rotation_about_axis,
    rotation_angle,
)

__all__ = [
    "Camera",
    "CropTransform",
    "Pose",
    "axis_angle_to_matrix",
    "check_K",
    "crop_source_region",
    "inference_crop",
    "inference_crops",
    "matrix_to_axis_angle",
    "matrix_to_quaternion",
    "project",
    "quaternion_to_matrix",
    "random_rotations",
    "rotation_about_axis",
    "rotation_angle",
    "training_crop",
    "warp_crop",
    "warp_crops",
]
