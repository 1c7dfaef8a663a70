"""Differentiable depth maps of point clouds: a z-buffer and its densified render.

:func:`project_depth` splats each point onto the pixel nearest to its projection and keeps
the nearest point per pixel (a hard z-buffer). Its value depends on the pose only through
the depth ``z`` of the winning points, so its gradient reaches the pose only through ``z``:
exactly zero for the translation ``t_x, t_y`` and for the rotation about the optical axis.

:func:`render_depth` densifies that z-buffer (:func:`~diffreg_ops.densify_depth`) and, with
``gradient="warp"``, gives a gradient on all six pose degrees of freedom while keeping the
value exactly. The render is made at the pose detached from the graph; the gradient is that
of the same dense map *warped* by the pose increment ``(dR, dt) = (R R_0^T, t - dR t_0)``
(the identity in value) to first order: each valid pixel ``q`` back-projects to
``X = D(q) K^{-1} (q, 1)``, moves to ``dR X + dt``, and the new map at ``q`` is the depth of
the moved surface, read where the inverse motion brings ``q``:

.. math::

    D'(q) \\approx D(q) + [dR\\,X + dt - X]_z
        + \\nabla D(q) \\cdot \\big(\\pi(dR^\\top (X - dt)) - q\\big).

``\\nabla D`` is a central difference where both neighbours are valid (``D > 0``),
one-sided where one is, and zero where none is: a difference against an empty pixel would
read the 0 of "no depth" as a depth and flip the sign of the gradient along the border of
the valid region. Central differences are the derivative of a resampling exact at pixel
centres (bicubic ``grid_sample`` is 1.5x that, bilinear one-sided). The gradient is
dominated by depth edges, where a small motion changes the depth seen by a pixel most.

Scale of the six components: a rotation by ``δ`` radians about the camera's ``x`` or ``y``
axis moves the image by about ``f δ`` pixels, a translation by ``δ`` metres along ``x`` or
``y`` by ``f δ / z``. The rotation gradient is therefore about ``z̄`` (the scene's mean
depth, in metres) times the translation gradient: at 3 m, 1 degree (0.017 rad) moves the
image like 5 cm. Precondition accordingly (e.g. step the rotation ``1 / z̄²`` as far as the
translation, or measure translation in units of ``z̄``).

``gradient="z"`` keeps the behaviour of the paper authors' release: the z-buffer's own
gradient, through ``z`` only.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Mapping, Sequence
from typing import Any, Literal, get_args

import torch
import torch.nn.functional as F
from torch import nn

from ._checks import (
    check_choice,
    check_float,
    check_image_size,
    check_intrinsics,
    check_like,
    check_shape,
)
from ._func import first_order_only, fold_vmap
from .densify import DepthDensifier, densify_depth

__all__ = ["DepthRenderer", "project_depth", "render_depth"]

Gradient = Literal["warp", "z"]
GRADIENTS = get_args(Gradient)
_I64_MAX = 2**63 - 1


def _check_range(near: float, far: float | None) -> None:
    if isinstance(near, bool) or not isinstance(near, int | float) or not math.isfinite(near):
        raise ValueError(f"near: expected a finite number, got {near!r}")
    if near < 0:
        raise ValueError(f"near: expected near >= 0, got {near}")
    if far is not None and (
        isinstance(far, bool) or not isinstance(far, int | float) or not far > near
    ):
        raise ValueError(f"far: expected None or a number > near={near}, got {far!r}")


def _check_inputs(
    points: torch.Tensor, R: torch.Tensor, t: torch.Tensor, K: torch.Tensor
) -> torch.Tensor:
    dims: dict[str, int] = {}
    check_shape(points, "points", ("B", "N", 3), dims)
    check_float(points, "points")
    check_shape(R, "R", ("B", 3, 3), dims)
    check_shape(t, "t", ("B", 3), dims)
    check_like(R, "R", points, "points")
    check_like(t, "t", points, "points")
    return check_intrinsics(K, dims["B"], points)


def project_depth(
    points: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    K: torch.Tensor,
    image_size: Sequence[int],
    *,
    near: float = 1e-3,
    far: float | None = None,
) -> torch.Tensor:
    """Z-buffer depth maps of point clouds.

    Each point with ``near < z`` (and ``z < far``) lands on the pixel nearest to its
    projection, ``(col, row) = floor((u, v) + 0.5)`` (pixel centres at integer
    coordinates); the nearest point wins, ties go to the point with the smallest index.
    Points behind the camera, outside the image or not finite are ignored. Vectorised: one
    ``scatter_reduce`` of (depth, index) keys (two passes in float64), no loop over points.

    The gradient of a pixel reaches the winning point, and ``R``, ``t``, through its depth
    ``z = (R p + t)_z`` only; empty pixels (0) have no gradient.

    Args:
        points: :math:`(B, N, 3)` world points.
        R: :math:`(B, 3, 3)` camera-from-world rotations.
        t: :math:`(B, 3)` camera-from-world translations.
        K: :math:`(B, 3, 3)` or :math:`(3, 3)` intrinsics.
        image_size: ``(H, W)``.
        near: points with ``z <= near`` are ignored.
        far: if given, points with ``z >= far`` are ignored.

    Returns:
        :math:`(B, 1, H, W)` depth maps, 0 where no point lands.

    Raises:
        ShapeError: wrong rank or size, or mismatched batch.
        ValueError: non-float dtype, dtype/device mismatch, or a bad ``image_size``,
            ``near`` or ``far``.

    Example:
        >>> K = torch.tensor([[50.0, 0, 15.5], [0, 50, 11.5], [0, 0, 1]])
        >>> pts = torch.randn(2, 500, 3) * 0.3 + torch.tensor([0.0, 0.0, 2.0])
        >>> depth = project_depth(pts, torch.eye(3).expand(2, 3, 3), torch.zeros(2, 3), K, (24, 32))
        >>> depth.shape
        torch.Size([2, 1, 24, 32])
    """
    Kb = _check_inputs(points, R, t, K)
    H, W = check_image_size(image_size, "image_size")
    _check_range(near, far)
    B, N = points.shape[:2]
    if B * N >= 2**32 - 1:
        raise ValueError(f"points: at most 2^32 - 2 points in a batch, got {B * N}")
    far_ = math.inf if far is None else float(far)
    return _ZBuffer.apply(points, R, t, Kb, H, W, float(near), far_)[0]


def _zbuffer(
    points: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    K: torch.Tensor,
    H: int,
    W: int,
    near: float,
    far: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Depth maps ``(B, 1, H, W)`` in ``points``' dtype and the winning point of each pixel
    ``(B, H W)`` (its index in the sample, ``N`` if none)."""
    B, N = points.shape[:2]
    n_pix, n_pts = B * H * W, B * N
    # pixel positions in float32 at least: in bfloat16 (8 bits of mantissa) or float16 the
    # rounded columns and rows, and the flat pixel index, are wrong beyond 256 / 2048
    out_dtype = points.dtype
    cdt = torch.float64 if out_dtype == torch.float64 else torch.float32
    points, R, t, K = (v.to(cdt) for v in (points, R, t, K))
    # One matmul gives z and the rounded pixel's numerators: (a, b, z) = S K (R p + t),
    # S shifting by half a pixel, so that col = floor(a / z) (K's last row is (0, 0, 1)).
    shift = torch.tensor([[1.0, 0.0, 0.5], [0.0, 1.0, 0.5], [0.0, 0.0, 1.0]], dtype=R.dtype)
    A = shift.to(R.device) @ K
    q = torch.baddbmm(A @ t[..., None], A @ R, points.transpose(1, 2))  # (B, 3, N)
    z = q[:, 2]
    col = torch.floor(q[:, 0] / z)
    row = torch.floor(q[:, 1] / z)
    colc, rowc = col.clamp(0, W - 1), row.clamp(0, H - 1)
    # inside the image iff clamping changes nothing (NaN fails the comparison)
    ok = (col.sub_(colc).abs_().add_(row.sub_(rowc).abs_()) == 0) & (z > near)
    if far < math.inf:
        ok &= z < far
    ftype = torch.float64 if n_pix >= 2**24 else z.dtype  # exact pixel indices
    base = (torch.arange(B, device=z.device, dtype=ftype) * (H * W)).view(B, 1)
    pixf = rowc.to(ftype).mul_(W).add_(colc).add_(base)
    # invalid points go to a dummy pixel: (pix - dummy) ok + dummy, exact in integers
    # (ok as uint8: a free view in eager; a cast under torch.compile, whose inductor has
    # reduced uint8 views of bool masks wrongly, see _circle_kernel)
    ok8 = ok.to(torch.uint8) if torch.compiler.is_compiling() else ok.view(torch.uint8)
    pixf.nan_to_num_(0.0, 0.0, 0.0).sub_(n_pix).mul_(ok8).add_(n_pix)
    pix = pixf.reshape(-1).to(torch.int64)
    zf = z.reshape(-1)
    if z.element_size() <= 4 and n_pts < 2**31 - 1:
        # key = (depth bits << 32) | point index (z > 0: the bits order as the floats):
        # one amin finds the nearest depth and its point. The initial key (NaN bits, index
        # B N) loses to every point and decodes to (0, no point).
        key = torch.bitwise_left_shift(zf.float().view(torch.int32).to(torch.int64), 32)
        key.bitwise_or_(torch.arange(n_pts, device=z.device))
        empty = (0x7FFFFFFF << 32) | n_pts
        best = torch.full((n_pix + 1,), empty, dtype=torch.int64, device=z.device)
        best.scatter_reduce_(0, pix, key, "amin")
        best = best[:n_pix]
        if sys.byteorder == "little":  # the high half of each key, as a strided view
            bits = best.view(torch.int32).view(n_pix, 2)[:, 1]
        else:
            bits = torch.bitwise_right_shift(best, 32).to(torch.int32)
        depth = bits.view(torch.float32).nan_to_num(0.0).to(z.dtype)
        win = best.bitwise_and_(0xFFFFFFFF)
    else:
        # float64: amin over the depth bits, then the smallest index among the nearest
        ids64 = torch.arange(n_pts, device=z.device)
        best = torch.full((n_pix + 1,), _I64_MAX, dtype=torch.int64, device=z.device)
        key = zf.view(torch.int64)  # positive float64s order as their bit patterns
        best.scatter_reduce_(0, pix, key, "amin")
        cand = torch.where(key == best[pix], ids64, n_pts)
        win = torch.full_like(best, n_pts).scatter_reduce_(0, pix, cand, "amin")[:n_pix]
        depth = torch.cat([zf, zf.new_zeros(1)]).index_select(0, win)
    # each sample's own point index, N where no point lands: batch-first, like the map
    first = (torch.arange(B, device=z.device) * N).view(B, 1)
    win = win.view(B, H * W)
    win = torch.where(win == n_pts, N, win - first)
    return depth.view(B, 1, H, W).to(out_dtype), win


class _ZBuffer(torch.autograd.Function):
    """Hard z-buffer; the gradient of a pixel goes to its winner's depth ``z``.

    The backward is written in differentiable torch ops, out of place: the second
    derivatives are exact (``z = R_2 p + t_2`` of the fixed winners) and ``torch.func``
    can vmap it (``jacrev``). ``vmap`` folds the vmapped dimension into the batch.
    """

    @staticmethod
    def forward(
        points: torch.Tensor,
        R: torch.Tensor,
        t: torch.Tensor,
        K: torch.Tensor,
        H: int,
        W: int,
        near: float,
        far: float,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        # autocast would run the projection's matmuls in half precision (wrong pixels)
        with torch.autocast(points.device.type, enabled=False):
            return _zbuffer(points, R, t, K, H, W, near, far)

    @staticmethod
    def setup_context(ctx: Any, inputs: tuple[Any, ...], output: Any) -> None:
        points, R = inputs[:2]
        _, win = output
        ctx.mark_non_differentiable(win)
        ctx.save_for_backward(points, R, win)

    @staticmethod
    def backward(ctx: Any, g: torch.Tensor, *_: Any) -> tuple[torch.Tensor | None, ...]:
        points, R, win = ctx.saved_tensors
        B, N = points.shape[:2]
        # a point wins at most one pixel (empty pixels all hit the dropped slot N)
        gz = torch.zeros(B, N + 1, dtype=g.dtype, device=g.device)
        gz = gz.scatter_add(1, win, g.reshape(B, -1))[:, :N].to(points.dtype)
        gp = gR = gt = None
        if ctx.needs_input_grad[0]:  # z = R[2] . p + t[2]
            gp = gz[..., None] * R[:, 2:3, :]  # an outer product per sample
        if ctx.needs_input_grad[1]:
            row = (gz[:, None, :] @ points).to(R.dtype)  # (B, 1, 3)
            gR = torch.cat([torch.zeros_like(R[:, :2]), row], 1)
        if ctx.needs_input_grad[2]:
            gt = F.pad(gz.sum(1, keepdim=True), (2, 0))
        return gp, gR, gt, None, None, None, None, None

    @staticmethod
    def vmap(info: Any, in_dims: tuple[Any, ...], *args: Any) -> tuple[Any, Any]:
        return fold_vmap(_ZBuffer, info, in_dims, *args)


def _image_gradient(D: torch.Tensor, valid: torch.Tensor, dim: int) -> torch.Tensor:
    """Central difference along ``dim`` (1 rows, 2 columns) between valid neighbours,
    one-sided at the border of the valid region (and of the image), 0 with no valid
    neighbour."""
    pad = (1, 1) if dim == 2 else (0, 0, 1, 1)
    Dp, vp = F.pad(D, pad), F.pad(valid, pad)
    L = D.shape[dim]
    nxt, prv = Dp.narrow(dim, 2, L), Dp.narrow(dim, 0, L)
    v_nxt, v_prv = vp.narrow(dim, 2, L), vp.narrow(dim, 0, L)
    num = (nxt - D).mul_(v_nxt).add_((D - prv).mul_(v_prv))
    return num.div_((v_nxt + v_prv).clamp_min_(1.0)).mul_(valid)


def _weighted_sums(
    q: torch.Tensor, u: torch.Tensor, ry: torch.Tensor, K: torch.Tensor
) -> torch.Tensor:
    """``sum_pixels q r`` for the ray ``r = K^-1 (u, v, 1) = ((u - s r_y) / f_x, r_y, 1)``:
    ``q (B, H, W)``, ``u = col - c_x (B, 1, W)``, ``ry = (row - c_y) / f_y (B, H, 1)``
    -> ``(B, 3)``, from one row and one column reduction."""
    rows, cols = q.sum(2), q.sum(1)  # (B, H), (B, W)
    s_ry = (rows * ry[..., 0]).sum(1)
    s_u = (cols * u[:, 0]).sum(1)
    return torch.stack([(s_u - K[:, 0, 1] * s_ry) / K[:, 0, 0], s_ry, rows.sum(1)], -1)


class _PoseWarp(torch.autograd.Function):
    """Identity on the dense map; the first-order warp's gradient for ``(dR, dt)``."""

    @staticmethod
    def forward(
        dense: torch.Tensor, dR: torch.Tensor, dt: torch.Tensor, K: torch.Tensor
    ) -> torch.Tensor:
        return dense.clone()

    @staticmethod
    def setup_context(ctx: Any, inputs: tuple[Any, ...], output: Any) -> None:
        dense, dR, dt, K = inputs
        ctx.save_for_backward(dense, K, dR, dt)

    @staticmethod
    def backward(
        ctx: Any, g: torch.Tensor
    ) -> tuple[torch.Tensor | None, torch.Tensor | None, torch.Tensor | None, None]:
        """With ``X = D r`` (``r = K^-1 (q, 1)``) at a valid pixel and the image gradient
        ``(D_u, D_v)``, the warped map changes by ``[dR X + dt]_z - X_z`` plus ``grad D``
        times the pixel motion ``d pi(dR^T (X - dt))``. Write ``a = grad D^T d pi / dX =
        c / D`` with ``c = (f_x D_u, s D_u + f_y D_v, -(D_u (u - c_x) + D_v (v - c_y)))``:

        * ``dL/d dt = e_z sum g - sum g c / D``;
        * ``dL/d dR = e_z (sum g X)^T + sum g X a^T``, and ``X a^T = r c^T`` (D cancels).
        """
        dense, K, dR, dt = ctx.saved_tensors
        B, _, H, W = dense.shape
        D = dense[:, 0]
        valid = (D > 0).to(D.dtype)
        Du, Dv = _image_gradient(D, valid, 2), _image_gradient(D, valid, 1)
        fx, s, cx = (K[:, 0, i].view(B, 1, 1) for i in range(3))
        fy, cy = K[:, 1, 1].view(B, 1, 1), K[:, 1, 2].view(B, 1, 1)
        u = torch.arange(W, dtype=D.dtype, device=D.device).view(1, 1, W) - cx  # (B, 1, W)
        v = torch.arange(H, dtype=D.dtype, device=D.device).view(1, H, 1) - cy  # (B, H, 1)
        ry = v / fy
        gv = g[:, 0] * valid
        gc = [gv * (fx * Du), gv * (s * Du + fy * Dv), -(Du * u + Dv * v) * gv]
        grad_dR = torch.stack([_weighted_sums(q, u, ry, K) for q in gc], -1)  # sum g r c^T
        grad_dR[:, 2, :] += _weighted_sums(gv * D, u, ry, K)  # e_z (sum g X)^T
        inv_d = valid / D.clamp_min(torch.finfo(D.dtype).tiny)
        grad_dt = -torch.stack([(q * inv_d).sum((1, 2)) for q in gc], -1)
        grad_dt[:, 2] += gv.sum((1, 2))
        # the warp is a first-order model: it has no second derivative to give
        out_dR, out_dt = first_order_only(
            (grad_dR, grad_dt), "render_depth (gradient='warp')", dense, dR, dt
        )
        return (g if ctx.needs_input_grad[0] else None), out_dR, out_dt, None

    @staticmethod
    def vmap(info: Any, in_dims: tuple[Any, ...], *args: Any) -> tuple[Any, Any]:
        return fold_vmap(_PoseWarp, info, in_dims, *args)


_DENSIFY_KEYS = (
    "max_depth",
    "preset",
    "blur",
    "sigma",
    "extrapolate",
    "kernel",
    "sigma_color",
    "sigma_space",
)


def _densify_options(densify: object) -> dict[str, Any]:
    if densify is None:
        return {}
    if isinstance(densify, DepthDensifier):
        return densify.options
    if isinstance(densify, Mapping):
        unknown = sorted(set(densify) - set(_DENSIFY_KEYS))
        if unknown:
            raise ValueError(f"densify: unknown options {unknown}; valid keys are {_DENSIFY_KEYS}")
        return dict(densify)
    raise ValueError(
        "densify: expected None, a mapping of densify_depth options or a DepthDensifier, "
        f"got {type(densify).__name__}"
    )


def render_depth(
    points: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    K: torch.Tensor,
    image_size: Sequence[int],
    *,
    densify: Mapping[str, Any] | DepthDensifier | None = None,
    gradient: str = "warp",
    near: float = 1e-3,
    far: float | None = None,
) -> torch.Tensor:
    """Dense depth maps of point clouds, with gradients on the whole pose.

    The value is exactly ``densify_depth(project_depth(points, R, t, K, image_size))``.
    With ``gradient="warp"`` the gradient reaches all six pose degrees of freedom through
    the first-order warp of the dense map (see the module documentation), and the points
    through the z-buffer's depths; with ``gradient="z"`` it is the z-buffer's own gradient
    (through ``z`` only; zero for ``t_x``, ``t_y`` and the rotation about the optical
    axis), as in the paper authors' release. No gradient reaches ``K``.

    Args:
        points: :math:`(B, N, 3)` world points.
        R: :math:`(B, 3, 3)` camera-from-world rotations.
        t: :math:`(B, 3)` camera-from-world translations.
        K: :math:`(B, 3, 3)` or :math:`(3, 3)` intrinsics.
        image_size: ``(H, W)``.
        densify: keyword options of :func:`~diffreg_ops.densify_depth` (a mapping), or a
            :class:`~diffreg_ops.DepthDensifier`; ``None`` for its defaults.
        gradient: ``"warp"`` or ``"z"``.
        near: points with ``z <= near`` are ignored.
        far: if given, points with ``z >= far`` are ignored.

    Returns:
        :math:`(B, 1, H, W)` dense depth maps, 0 where nothing is seen.

    Raises:
        ShapeError: wrong rank or size, or mismatched batch.
        ValueError: non-float dtype, dtype/device mismatch, a bad ``image_size``, ``near``,
            ``far``, ``densify`` option or ``gradient`` (the message lists the choices).

    Example:
        >>> K = torch.tensor([[50.0, 0, 15.5], [0, 50, 11.5], [0, 0, 1]])
        >>> pts = torch.rand(1, 4000, 3) * torch.tensor([3.0, 2.0, 0.0])
        >>> pts = pts - torch.tensor([1.5, 1.0, -3.0])  # a wall at z = 3
        >>> t = torch.zeros(1, 3, requires_grad=True)
        >>> depth = render_depth(pts, torch.eye(3)[None], t, K, (24, 32))
        >>> depth.mean().backward()
        >>> depth.shape, t.grad.shape
        (torch.Size([1, 1, 24, 32]), torch.Size([1, 3]))
    """
    check_choice(gradient, "gradient", Gradient)
    opts = _densify_options(densify)
    Kb = _check_inputs(points, R, t, K)
    if gradient == "z":
        sparse = project_depth(points, R, t, Kb, image_size, near=near, far=far)
        return densify_depth(sparse, **opts)
    R0, t0 = R.detach(), t.detach()
    sparse = project_depth(points, R0, t0, Kb, image_size, near=near, far=far)
    dense = densify_depth(sparse, **opts)
    if not (torch.is_grad_enabled() and (R.requires_grad or t.requires_grad)):
        return dense
    with torch.autocast(R.device.type, enabled=False):
        dR = R @ R0.transpose(-1, -2)
        dt = t - (dR @ t0[..., None])[..., 0]
    return _PoseWarp.apply(dense, dR, dt, Kb)


class DepthRenderer(nn.Module):
    """:func:`render_depth` as a module holding its options.

    Args:
        image_size: ``(H, W)``.
        densify: :func:`~diffreg_ops.densify_depth` options or a
            :class:`~diffreg_ops.DepthDensifier` (held as a submodule); ``None`` for the
            defaults.
        gradient: ``"warp"`` or ``"z"``.
        near: points with ``z <= near`` are ignored.
        far: if given, points with ``z >= far`` are ignored.

    Raises:
        ValueError: if an option is invalid.

    Example:
        >>> renderer = DepthRenderer((24, 32), densify={"preset": "diff2i2p"})
        >>> K = torch.tensor([[50.0, 0, 15.5], [0, 50, 11.5], [0, 0, 1]])
        >>> pts = torch.randn(1, 300, 3) + torch.tensor([0.0, 0.0, 4.0])
        >>> renderer(pts, torch.eye(3)[None], torch.zeros(1, 3), K).shape
        torch.Size([1, 1, 24, 32])
    """

    def __init__(
        self,
        image_size: Sequence[int],
        *,
        densify: Mapping[str, Any] | DepthDensifier | None = None,
        gradient: str = "warp",
        near: float = 1e-3,
        far: float | None = None,
    ) -> None:
        super().__init__()
        self.image_size = check_image_size(image_size, "image_size")
        check_choice(gradient, "gradient", Gradient)
        _check_range(near, far)
        self.densifier = (
            densify
            if isinstance(densify, DepthDensifier)
            else DepthDensifier(**_densify_options(densify))
        )
        self.gradient, self.near, self.far = gradient, near, far

    def forward(
        self, points: torch.Tensor, R: torch.Tensor, t: torch.Tensor, K: torch.Tensor
    ) -> torch.Tensor:
        """Render :math:`(B, N, 3)` points at poses ``R`` :math:`(B, 3, 3)`, ``t``
        :math:`(B, 3)` with intrinsics ``K``; returns :math:`(B, 1, H, W)`."""
        return render_depth(
            points,
            R,
            t,
            K,
            self.image_size,
            densify=self.densifier,
            gradient=self.gradient,
            near=self.near,
            far=self.far,
        )

    def extra_repr(self) -> str:
        return (
            f"image_size={self.image_size}, gradient={self.gradient!r}, near={self.near}, "
            f"far={self.far}"
        )
