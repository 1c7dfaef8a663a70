"""Camera and pose conventions shared by every layer.

Conventions (see ``docs/conventions.rst``):

* **Pose** is camera-from-world: a world point ``x`` has camera coordinates
  ``x_cam = R @ x + t`` with ``R`` :math:`(B, 3, 3)` and ``t`` :math:`(B, 3)`.
* **Camera frame** (OpenCV): ``x`` right, ``y`` down, ``z`` forward (depth).
* **Intrinsics** ``K`` :math:`(B, 3, 3)` or :math:`(3, 3)` (broadcast over the batch), a
  pinhole matrix ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` (skew ``s`` allowed, last row
  ``(0, 0, 1)``).
* **Pixels** are ``(u, v) = (column, row)``; the centre of the top-left pixel is ``(0, 0)``
  (integer coordinates at pixel centres, as in OpenCV).
* **Axis-angle** ``rvec`` :math:`(*, 3)`: direction = axis, norm = angle in radians;
  ``R = exp([rvec]_x)`` (Rodrigues, as ``cv2.Rodrigues``).

All functions are differentiable, batch-first, device-agnostic and work in float32 and
float64.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import ParamSpec, TypeVar

import torch

from ._checks import (
    ShapeError,
    check_batched,
    check_float,
    check_intrinsics,
    check_like,
    check_shape,
)

__all__ = [
    "axis_angle_to_matrix",
    "backproject_pixels",
    "compose_poses",
    "invert_pose",
    "matrix_to_axis_angle",
    "matrix_to_pose",
    "pixel_rays",
    "pose_to_matrix",
    "project_points",
    "rotation_angle_between",
    "transform_points",
]

# Below these squared magnitudes the closed forms are replaced by Taylor series in the
# squared angle (smooth, so gradients are exact and finite at 0). The truncation error
# there is below 3e-16 relative, i.e. at float64 round-off.
_EXP_TAYLOR_THETA2 = 1e-4
_LOG_TAYLOR_SIN2 = 1e-8

_P = ParamSpec("_P")
_T = TypeVar("_T")


def _no_autocast(fn: Callable[_P, _T]) -> Callable[_P, _T]:
    """Run ``fn`` in its inputs' own dtype under ``torch.autocast``: geometry in bfloat16
    (3 significant digits) is metres off at 100 m, and autocast would also hand back a
    rotated point in another dtype than its translation."""

    @functools.wraps(fn)
    def wrapped(*args: _P.args, **kwargs: _P.kwargs) -> _T:
        device = next((a.device.type for a in args if isinstance(a, torch.Tensor)), "cpu")
        with torch.autocast(device, enabled=False):
            return fn(*args, **kwargs)

    return wrapped


def hat(w: torch.Tensor) -> torch.Tensor:
    """Skew-symmetric matrix: ``hat(w) @ x == cross(w, x)``; :math:`(*, 3) \\to (*, 3, 3)`."""
    zero = torch.zeros_like(w[..., 0])
    wx, wy, wz = w.unbind(-1)
    return torch.stack(
        [
            torch.stack([zero, -wz, wy], -1),
            torch.stack([wz, zero, -wx], -1),
            torch.stack([-wy, wx, zero], -1),
        ],
        -2,
    )


def _check_rotations(x: object, name: str, last: tuple[int, ...]) -> torch.Tensor:
    if not isinstance(x, torch.Tensor):
        raise ShapeError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    if x.dim() < len(last) or tuple(x.shape[x.dim() - len(last) :]) != last:
        want = "(*, " + ", ".join(map(str, last)) + ")"
        raise ShapeError(f"{name}: expected shape {want}, got {tuple(x.shape)}")
    check_float(x, name)
    return x


@_no_autocast
def axis_angle_to_matrix(rvec: torch.Tensor) -> torch.Tensor:
    """Rotation matrices from axis-angle vectors (Rodrigues' formula).

    ``R = I + a(θ) W + b(θ) W²`` with ``W = [rvec]_x``, ``a = sin θ / θ`` and
    ``b = (1 - cos θ) / θ² = ½ (sin(θ/2) / (θ/2))²`` (the half-angle form has no
    cancellation). Near ``θ = 0`` both are Taylor series in ``θ²``, so the result and its
    gradient are exact and finite at and around zero; the map is smooth at ``θ = π`` too.

    Args:
        rvec: :math:`(*, 3)` axis-angle vectors (radians).

    Returns:
        :math:`(*, 3, 3)` rotation matrices.

    Raises:
        ShapeError: if the last dimension is not 3.
        ValueError: if ``rvec`` is not floating point.

    Example:
        >>> R = axis_angle_to_matrix(torch.tensor([[0.0, 0.0, math.pi / 2]]))
        >>> R.shape
        torch.Size([1, 3, 3])
    """
    _check_rotations(rvec, "rvec", (3,))
    theta2 = (rvec * rvec).sum(-1)
    small = theta2 < _EXP_TAYLOR_THETA2
    theta = torch.where(small, torch.ones_like(theta2), theta2).sqrt()
    half = 0.5 * theta
    sinc_half = torch.sin(half) / half
    a = torch.where(small, 1.0 - theta2 / 6.0 + theta2 * theta2 / 120.0, torch.sin(theta) / theta)
    b = torch.where(
        small, 0.5 - theta2 / 24.0 + theta2 * theta2 / 720.0, 0.5 * sinc_half * sinc_half
    )
    W = hat(rvec)
    eye = torch.eye(3, dtype=rvec.dtype, device=rvec.device).expand_as(W)
    return eye + a[..., None, None] * W + b[..., None, None] * (W @ W)


@_no_autocast
def matrix_to_axis_angle(R: torch.Tensor) -> torch.Tensor:
    """Axis-angle vectors of rotation matrices (the inverse of :func:`axis_angle_to_matrix`).

    The angle is ``θ = atan2(sin θ, cos θ)`` with ``sin θ = ½ |vee(R - Rᵀ)|`` and
    ``cos θ = (tr R - 1) / 2``, which is accurate over ``[0, π]`` (``arccos`` is not near
    either end). Three regimes, each exact and with finite gradients:

    * ``sin² θ < 1e-8`` and ``cos θ > 0``: ``rvec = ½ vee(R - Rᵀ) · θ / sin θ`` with
      ``θ / sin θ`` as a Taylor series in ``sin² θ`` (smooth through the identity);
    * ``cos θ < -0.5`` (``θ > 2π/3``): the axis comes from the symmetric part,
      ``(R + Rᵀ)/2 - cos θ · I = (1 - cos θ) a aᵀ``, its column with the largest diagonal,
      signed to agree with ``vee(R - Rᵀ)``. This stays accurate up to ``θ = π``, where
      ``vee(R - Rᵀ)`` vanishes (at exactly ``π`` the sign of the axis is a convention);
    * otherwise the closed form ``rvec = θ / (2 sin θ) · vee(R - Rᵀ)``.

    Args:
        R: :math:`(*, 3, 3)` rotation matrices.

    Returns:
        :math:`(*, 3)` axis-angle vectors with norm in ``[0, π]``.

    Raises:
        ShapeError: if the last two dimensions are not ``(3, 3)``.
        ValueError: if ``R`` is not floating point.

    Example:
        >>> rvec = matrix_to_axis_angle(torch.eye(3).expand(4, 3, 3))
        >>> rvec.shape
        torch.Size([4, 3])
    """
    _check_rotations(R, "R", (3, 3))
    v = torch.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1
    )
    cos = 0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0)
    sin2 = 0.25 * (v * v).sum(-1)
    small = (sin2 < _LOG_TAYLOR_SIN2) & (cos > 0)
    near_pi = cos < -0.5
    one = torch.ones_like(sin2)

    # general regime (safe inputs elsewhere, so unselected branches give 0, not NaN, grads)
    sin_g = torch.where(small | near_pi, one, sin2).sqrt()
    theta_g = torch.atan2(sin_g, torch.where(small | near_pi, one, cos))
    factor = torch.where(small, 1.0 + sin2 / 6.0 + 0.075 * sin2 * sin2, theta_g / sin_g)
    rvec_g = 0.5 * factor[..., None] * v

    # near-pi regime
    sym = 0.5 * (R + R.transpose(-1, -2))
    M = sym - torch.where(near_pi, cos, -one)[..., None, None] * torch.eye(
        3, dtype=R.dtype, device=R.device
    )
    k = torch.diagonal(M, dim1=-2, dim2=-1).argmax(-1)
    col = torch.gather(M, -1, k[..., None, None].expand(*M.shape[:-1], 1)).squeeze(-1)
    axis = col / col.norm(dim=-1, keepdim=True)
    sign = torch.where((axis * v).sum(-1) < 0, -one, one)
    sin_p = torch.where(near_pi, sin2, one).clamp_min(torch.finfo(R.dtype).tiny).sqrt()
    theta_p = torch.atan2(sin_p, torch.where(near_pi, cos, -one))
    rvec_p = (sign * theta_p)[..., None] * axis

    return torch.where(near_pi[..., None], rvec_p, rvec_g)


@_no_autocast
def rotation_angle_between(R1: torch.Tensor, R2: torch.Tensor) -> torch.Tensor:
    """Angle of the relative rotation ``M = R1ᵀ R2``, in degrees.

    Computed as ``atan2(½ |vee(M - Mᵀ)|, (tr M - 1) / 2)``, accurate to round-off for all
    angles, unlike ``arccos((tr M - 1) / 2)`` that loses half the digits near 0 and 180.

    Args:
        R1: :math:`(*, 3, 3)` rotation matrices.
        R2: :math:`(*, 3, 3)` rotation matrices, broadcastable with ``R1``.

    Returns:
        :math:`(*)` angles in degrees, in ``[0, 180]``.

    Example:
        >>> R2 = axis_angle_to_matrix(torch.tensor([[0.0, 0.0, 0.5]]))
        >>> rotation_angle_between(torch.eye(3)[None], R2).shape
        torch.Size([1])
    """
    _check_rotations(R1, "R1", (3, 3))
    _check_rotations(R2, "R2", (3, 3))
    check_like(R2, "R2", R1, "R1")
    M = R1.transpose(-1, -2) @ R2
    v = torch.stack(
        [M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]], -1
    )
    sin = 0.5 * (v * v).sum(-1).clamp_min(torch.finfo(M.dtype).tiny).sqrt()
    cos = 0.5 * (M[..., 0, 0] + M[..., 1, 1] + M[..., 2, 2] - 1.0)
    return torch.rad2deg(torch.atan2(sin, cos))


def _check_pose(
    R: torch.Tensor, t: torch.Tensor, dims: dict[str, int], ref: torch.Tensor, ref_name: str
) -> None:
    check_shape(R, "R", ("B", 3, 3), dims)
    check_shape(t, "t", ("B", 3), dims)
    check_float(R, "R")
    check_like(R, "R", ref, ref_name)
    check_like(t, "t", ref, ref_name)


@_no_autocast
def transform_points(points: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Apply a pose: ``R @ x + t`` for every point.

    Args:
        points: :math:`(B, *, 3)` points (e.g. :math:`(B, N, 3)` or :math:`(B, H, W, 3)`).
        R: :math:`(B, 3, 3)` rotations.
        t: :math:`(B, 3)` translations.

    Returns:
        :math:`(B, *, 3)` transformed points.

    Raises:
        ShapeError: wrong rank or size, or mismatched batch.
        ValueError: non-float dtype, or dtype/device mismatch.

    Example:
        >>> R, t = torch.eye(3).expand(2, 3, 3), torch.ones(2, 3)
        >>> transform_points(torch.rand(2, 5, 3), R, t).shape
        torch.Size([2, 5, 3])
    """
    dims: dict[str, int] = {}
    check_batched(points, "points", 3, dims)
    check_float(points, "points")
    _check_pose(R, t, dims, points, "points")
    B = points.shape[0]
    flat = points.reshape(B, -1, 3)
    out = flat @ R.transpose(-1, -2) + t[:, None, :]
    return out.reshape(points.shape)


@_no_autocast
def project_points(
    points: torch.Tensor,
    K: torch.Tensor,
    R: torch.Tensor | None = None,
    t: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Project points to pixels with a pinhole camera.

    ``(u, v) = (K x_cam)_{0:2} / z`` with ``x_cam = points`` or, when a pose is given,
    ``x_cam = R @ points + t``. No clipping: points with ``z <= 0`` give meaningless
    pixels, so mask them with ``depth > 0``.

    Args:
        points: :math:`(B, *, 3)` points (camera frame, or world frame with ``R, t``).
        K: :math:`(B, 3, 3)` or :math:`(3, 3)` intrinsics.
        R: optional :math:`(B, 3, 3)` camera-from-world rotations.
        t: optional :math:`(B, 3)` camera-from-world translations (given with ``R``).

    Returns:
        ``(uv, depth)``: :math:`(B, *, 2)` pixels ``(u, v) = (column, row)`` and
        :math:`(B, *)` camera-frame depths ``z``.

    Raises:
        ShapeError: wrong rank or size, or mismatched batch.
        ValueError: non-float dtype, dtype/device mismatch, or only one of ``R``, ``t``.

    Example:
        >>> K = torch.tensor([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
        >>> uv, z = project_points(torch.tensor([[[0.0, 0.0, 2.0]]]), K)
        >>> uv
        tensor([[[320., 240.]]])
    """
    dims: dict[str, int] = {}
    check_batched(points, "points", 3, dims)
    check_float(points, "points")
    if (R is None) != (t is None):
        raise ValueError("R, t: give both or neither")
    if R is not None and t is not None:
        points = transform_points(points, R, t)
    B = points.shape[0]
    Kb = check_intrinsics(K, B, points)
    flat = points.reshape(B, -1, 3)
    z = flat[..., 2]
    uv = (flat @ Kb[:, :2, :].transpose(-1, -2)) / z[..., None]
    return uv.reshape(*points.shape[:-1], 2), z.reshape(points.shape[:-1])


@_no_autocast
def pixel_rays(uv: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Rays through pixels: ``K⁻¹ (u, v, 1)``, the camera-frame points at depth 1.

    Uses the closed-form inverse of the pinhole matrix (no matrix inverse).

    Args:
        uv: :math:`(B, *, 2)` pixels ``(u, v) = (column, row)``.
        K: :math:`(B, 3, 3)` or :math:`(3, 3)` intrinsics.

    Returns:
        :math:`(B, *, 3)` rays with ``z = 1``.

    Raises:
        ShapeError: wrong rank or size, or mismatched batch.
        ValueError: non-float dtype, or dtype/device mismatch.

    Example:
        >>> K = torch.tensor([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
        >>> pixel_rays(torch.tensor([[[320.0, 240.0]]]), K)
        tensor([[[0., 0., 1.]]])
    """
    dims: dict[str, int] = {}
    check_batched(uv, "uv", 2, dims)
    check_float(uv, "uv")
    B = uv.shape[0]
    Kb = check_intrinsics(K, B, uv, ref_name="uv")
    view = (B,) + (1,) * (uv.dim() - 2)
    fx, fy = Kb[:, 0, 0].reshape(view), Kb[:, 1, 1].reshape(view)
    cx, cy = Kb[:, 0, 2].reshape(view), Kb[:, 1, 2].reshape(view)
    skew = Kb[:, 0, 1].reshape(view)
    y = (uv[..., 1] - cy) / fy
    x = (uv[..., 0] - cx - skew * y) / fx
    return torch.stack([x, y, torch.ones_like(x)], -1)


@_no_autocast
def backproject_pixels(
    uv: torch.Tensor,
    depth: torch.Tensor,
    K: torch.Tensor,
    R: torch.Tensor | None = None,
    t: torch.Tensor | None = None,
) -> torch.Tensor:
    """Lift pixels with depth to 3-D: ``x_cam = depth · K⁻¹ (u, v, 1)``.

    The inverse of :func:`project_points`. With a pose, returns world points
    ``Rᵀ (x_cam - t)``.

    Args:
        uv: :math:`(B, *, 2)` pixels ``(u, v) = (column, row)``.
        depth: :math:`(B, *)` camera-frame depths ``z``.
        K: :math:`(B, 3, 3)` or :math:`(3, 3)` intrinsics.
        R: optional :math:`(B, 3, 3)` camera-from-world rotations.
        t: optional :math:`(B, 3)` camera-from-world translations (given with ``R``).

    Returns:
        :math:`(B, *, 3)` points (camera frame, or world frame with ``R, t``).

    Raises:
        ShapeError: wrong rank or size, or mismatched batch.
        ValueError: non-float dtype, dtype/device mismatch, or only one of ``R``, ``t``.

    Example:
        >>> K = torch.tensor([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
        >>> backproject_pixels(torch.tensor([[[320.0, 240.0]]]), torch.tensor([[2.0]]), K)
        tensor([[[0., 0., 2.]]])
    """
    dims: dict[str, int] = {}
    check_batched(uv, "uv", 2, dims)
    check_float(uv, "uv")
    if not isinstance(depth, torch.Tensor) or tuple(depth.shape) != tuple(uv.shape[:-1]):
        got = tuple(depth.shape) if isinstance(depth, torch.Tensor) else type(depth).__name__
        raise ShapeError(
            f"depth: expected shape {tuple(uv.shape[:-1])} (uv without its last dim), got {got}"
        )
    check_like(depth, "depth", uv, "uv")
    if (R is None) != (t is None):
        raise ValueError("R, t: give both or neither")
    x = depth[..., None] * pixel_rays(uv, K)
    if R is not None and t is not None:
        R_inv, t_inv = invert_pose(R, t)
        x = transform_points(x, R_inv, t_inv)
    return x


@_no_autocast
def compose_poses(
    R1: torch.Tensor, t1: torch.Tensor, R2: torch.Tensor, t2: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Compose two poses: first ``(R2, t2)``, then ``(R1, t1)``.

    ``x -> R1 (R2 x + t2) + t1``, i.e. ``(R1 R2, R1 t2 + t1)``; as 4x4 matrices
    ``T1 @ T2``.

    Args:
        R1: :math:`(B, 3, 3)`. t1: :math:`(B, 3)`. R2: :math:`(B, 3, 3)`. t2: :math:`(B, 3)`.

    Returns:
        ``(R, t)``: :math:`(B, 3, 3)` and :math:`(B, 3)`.

    Example:
        >>> I, z = torch.eye(3)[None], torch.zeros(1, 3)
        >>> R, t = compose_poses(I, z, I, torch.ones(1, 3))
        >>> t
        tensor([[1., 1., 1.]])
    """
    dims: dict[str, int] = {}
    check_shape(R1, "R1", ("B", 3, 3), dims)
    check_float(R1, "R1")
    check_shape(t1, "t1", ("B", 3), dims)
    check_shape(R2, "R2", ("B", 3, 3), dims)
    check_shape(t2, "t2", ("B", 3), dims)
    for x, n in ((t1, "t1"), (R2, "R2"), (t2, "t2")):
        check_like(x, n, R1, "R1")
    return R1 @ R2, (R1 @ t2[..., None])[..., 0] + t1


@_no_autocast
def invert_pose(R: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Invert a pose: ``(Rᵀ, -Rᵀ t)``.

    Args:
        R: :math:`(B, 3, 3)` rotations.
        t: :math:`(B, 3)` translations.

    Returns:
        ``(R_inv, t_inv)``: :math:`(B, 3, 3)` and :math:`(B, 3)`.

    Example:
        >>> R, t = invert_pose(torch.eye(3)[None], torch.ones(1, 3))
        >>> t
        tensor([[-1., -1., -1.]])
    """
    dims: dict[str, int] = {}
    check_shape(R, "R", ("B", 3, 3), dims)
    check_float(R, "R")
    check_shape(t, "t", ("B", 3), dims)
    check_like(t, "t", R, "R")
    Rt = R.transpose(-1, -2)
    return Rt, -(Rt @ t[..., None])[..., 0]


@_no_autocast
def pose_to_matrix(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Stack ``(R, t)`` into homogeneous :math:`(B, 4, 4)` matrices ``[[R, t], [0, 1]]``.

    Example:
        >>> pose_to_matrix(torch.eye(3)[None], torch.zeros(1, 3)).shape
        torch.Size([1, 4, 4])
    """
    dims: dict[str, int] = {}
    check_shape(R, "R", ("B", 3, 3), dims)
    check_float(R, "R")
    check_shape(t, "t", ("B", 3), dims)
    check_like(t, "t", R, "R")
    top = torch.cat([R, t[..., None]], -1)
    bottom = torch.zeros_like(top[:, :1, :])
    bottom[..., 3] = 1.0
    return torch.cat([top, bottom], -2)


@_no_autocast
def matrix_to_pose(T: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Split homogeneous :math:`(B, 4, 4)` matrices into ``(R, t)``.

    The last row is not read (it is assumed to be ``(0, 0, 0, 1)``).

    Example:
        >>> R, t = matrix_to_pose(torch.eye(4)[None])
        >>> R.shape, t.shape
        (torch.Size([1, 3, 3]), torch.Size([1, 3]))
    """
    check_shape(T, "T", (None, 4, 4))
    check_float(T, "T")
    return T[:, :3, :3], T[:, :3, 3]
