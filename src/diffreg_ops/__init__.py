"""diffreg_ops: differentiable image-to-point-cloud registration ops for PyTorch."""

from . import data, metrics, models
from ._checks import ShapeError
from .camera import (
    axis_angle_to_matrix,
    backproject_pixels,
    compose_poses,
    invert_pose,
    matrix_to_axis_angle,
    matrix_to_pose,
    pixel_rays,
    pose_to_matrix,
    project_points,
    rotation_angle_between,
    transform_points,
)
from .csd import (
    ControlSideScoreDistillation,
    CSDOutput,
    control_side_score_distillation,
    depth_control_image,
    inject_gradient,
)
from .csd_prior import DiffusersControlNetPrior
from .dct import (
    DeformableCorrespondenceTuning,
    NeighbourCorrespondenceTuning,
    deformable_correspondence_tuning,
    neighbour_correspondence_tuning,
)
from .densify import DepthDensifier, densify_depth, structuring_element
from .densify_multiscale import MultiscaleDepthDensifier, densify_depth_multiscale
from .losses import (
    CircleLoss,
    CoarseCircleLoss,
    FineCircleLoss,
    OffsetLoss,
    circle_loss,
    coarse_circle_loss,
    fine_circle_loss,
    offset_loss,
)
from .pnp import BPnP, PnPSolution, bpnp
from .ransac import RansacSolution, pnp_ransac
from .render import DepthRenderer, project_depth, render_depth

# Each layer module adds its import block above this line and its names to __all__ below
# (and to tests/public_api.txt).

__version__ = "0.2.0"

__all__ = [
    "BPnP",
    "CSDOutput",
    "CircleLoss",
    "CoarseCircleLoss",
    "ControlSideScoreDistillation",
    "DeformableCorrespondenceTuning",
    "DepthDensifier",
    "DepthRenderer",
    "DiffusersControlNetPrior",
    "FineCircleLoss",
    "MultiscaleDepthDensifier",
    "NeighbourCorrespondenceTuning",
    "OffsetLoss",
    "PnPSolution",
    "RansacSolution",
    "ShapeError",
    "__version__",
    "axis_angle_to_matrix",
    "backproject_pixels",
    "bpnp",
    "circle_loss",
    "coarse_circle_loss",
    "compose_poses",
    "control_side_score_distillation",
    "data",
    "deformable_correspondence_tuning",
    "densify_depth",
    "densify_depth_multiscale",
    "depth_control_image",
    "fine_circle_loss",
    "inject_gradient",
    "invert_pose",
    "matrix_to_axis_angle",
    "matrix_to_pose",
    "metrics",
    "models",
    "neighbour_correspondence_tuning",
    "offset_loss",
    "pixel_rays",
    "pnp_ransac",
    "pose_to_matrix",
    "project_depth",
    "project_points",
    "render_depth",
    "rotation_angle_between",
    "structuring_element",
    "transform_points",
]
