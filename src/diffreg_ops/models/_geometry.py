"""Small tensor geometry shared by the encoders, the matching and the model (private).

Index gathering, pixel rays and fine-pixel grids: each is used by more than one module of
:mod:`diffreg_ops.models`, so it lives here once.
"""

from __future__ import annotations

import torch

from ..camera import pixel_rays

__all__ = ["fine_grid", "gather", "image_rays", "ray_depth"]


def gather(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``x`` (B, N, C) gathered at ``idx`` (B, ...) -> (B, ..., C)."""
    b = x.shape[0]
    flat = idx.reshape(b, -1)
    out = torch.gather(x, 1, flat[..., None].expand(-1, -1, x.shape[-1]))
    return out.reshape(*idx.shape, x.shape[-1])


def image_rays(h: int, w: int, K: torch.Tensor, like: torch.Tensor, cell: int) -> torch.Tensor:
    """``(B, h/cell, w/cell, 2)`` normalised rays ``K^-1 (u, v, 1)`` of the centres of the
    ``cell`` x ``cell`` pixel cells (``cell = 1``: of every pixel), skew honoured."""
    off = (cell - 1) / 2
    v, u = torch.meshgrid(
        torch.arange(h // cell, dtype=like.dtype, device=like.device) * cell + off,
        torch.arange(w // cell, dtype=like.dtype, device=like.device) * cell + off,
        indexing="ij",
    )
    uv = torch.stack((u, v), dim=-1).expand(K.shape[0] if K.dim() == 3 else 1, -1, -1, -1)
    return pixel_rays(uv, K)[..., :2]


def ray_depth(points: torch.Tensor) -> torch.Tensor:
    """``(..., 3)``: each point's ray ``(x/z, y/z)`` and depth ``z`` (clamped at 1 mm)."""
    z = points[..., 2:].clamp_min(1e-3)
    return torch.cat((points[..., :2] / z, z), dim=-1)


def fine_grid(h: int, w: int, stride: int, like: torch.Tensor) -> torch.Tensor:
    """``(h/s * w/s, 2)`` pixel coordinates ``(u, v)`` of the fine features (row-major)."""
    v, u = torch.meshgrid(
        torch.arange(0, h, stride, dtype=like.dtype, device=like.device),
        torch.arange(0, w, stride, dtype=like.dtype, device=like.device),
        indexing="ij",
    )
    return torch.stack((u, v), dim=-1).reshape(-1, 2)
