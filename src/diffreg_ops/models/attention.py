"""Self- and cross-attention between image patches and point patches (the coarse level).

Coarse matching needs context that a convolution or a kNN aggregation does not see: which
part of the scene a patch shows. As in 2D3D-MATR, a few transformer layers let every image
patch attend to the other image patches (self) and to the point patches (cross), and the
other way round, before the patches are matched. Each token carries a learned embedding of
its position: the image patch's normalised ray ``K^-1 (u, v, 1)``, the point node's ray
``(x/z, y/z)`` and depth in the cloud's frame.

With ``geometric=True`` (the RGB-D model) the tokens carry no absolute position at all: both
sides come with 3-D positions (lifted image patch centres in the camera frame, point nodes
in the cloud frame), and each self-attention adds per-head biases of the pairwise
distances (:class:`~diffreg_ops.models.geometric.DistanceEmbedding`), which a rigid motion
does not change. Cross-attention compares content only.
"""

from __future__ import annotations

import torch
from torch import nn

from .._checks import check_shape
from .geometric import DistanceEmbedding

__all__ = ["CoarseAttention"]


class _Block(nn.Module):
    """Pre-norm attention (self or cross) followed by a feed-forward layer."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.norm_q = nn.LayerNorm(dim)
        self.norm_kv = nn.LayerNorm(dim)
        self.attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.norm_ff = nn.LayerNorm(dim)
        self.ff = nn.Sequential(nn.Linear(dim, 2 * dim), nn.ReLU(), nn.Linear(2 * dim, dim))

    def forward(
        self, x: torch.Tensor, context: torch.Tensor, bias: torch.Tensor | None = None
    ) -> torch.Tensor:
        q, kv = self.norm_q(x), self.norm_kv(context)
        mask = None if bias is None else bias.flatten(0, 1).to(q.dtype)  # (B heads, L, S)
        x = x + self.attn(q, kv, kv, attn_mask=mask, need_weights=False)[0]
        return x + self.ff(self.norm_ff(x))


class CoarseAttention(nn.Module):
    """``layers`` rounds of (self, self, cross 2D<-3D, cross 3D<-2D) attention.

    Args:
        dim: feature channels of both modalities.
        layers: rounds.
        heads: attention heads (``dim`` must be a multiple).
        geometric: pose-invariant mode: 3-D positions on both sides, distance biases in
            the self-attention, no position embeddings.
        offsets: geometric mode: the biases also read the offsets between the tokens
            (translation-invariant only; :class:`~diffreg_ops.models.DistanceEmbedding`).
        sigma: geometric mode: metres per unit of the embedded distances.

    Raises:
        ValueError: bad sizes.

    Example:
        >>> att = CoarseAttention(16, layers=1, heads=2)
        >>> f2, f3 = att(torch.randn(2, 12, 16), torch.rand(2, 12, 2),
        ...              torch.randn(2, 7, 16), torch.rand(2, 7, 3))
        >>> f2.shape, f3.shape
        (torch.Size([2, 12, 16]), torch.Size([2, 7, 16]))
    """

    def __init__(
        self,
        dim: int,
        layers: int = 2,
        heads: int = 4,
        geometric: bool = False,
        offsets: bool = False,
        sigma: float = 0.2,
    ) -> None:
        super().__init__()
        if dim < 1 or layers < 0 or heads < 1 or dim % heads:
            raise ValueError(
                f"CoarseAttention: bad sizes dim={dim}, layers={layers}, heads={heads}"
            )
        self.geometric = geometric
        if geometric:
            self.dist_2d = DistanceEmbedding(heads, sigma=sigma, offsets=offsets)
            self.dist_3d = DistanceEmbedding(heads, sigma=sigma, offsets=offsets)
        else:
            self.pos_2d = nn.Sequential(nn.Linear(2, dim), nn.ReLU(), nn.Linear(dim, dim))
            self.pos_3d = nn.Sequential(nn.Linear(3, dim), nn.ReLU(), nn.Linear(dim, dim))
        self.blocks = nn.ModuleList(_Block(dim, heads) for _ in range(4 * layers))

    def forward(
        self,
        feats_2d: torch.Tensor,
        rays_2d: torch.Tensor,
        feats_3d: torch.Tensor,
        geom_3d: torch.Tensor,
        valid_2d: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Contextualise both token sets.

        Args:
            feats_2d: :math:`(B, P, C)` image patch features.
            rays_2d: :math:`(B, P, 2)` normalised rays of the patch centres; geometric
                mode: :math:`(B, P, 3)` the patches' lifted 3-D centres.
            feats_3d: :math:`(B, N_c, C)` node features.
            geom_3d: :math:`(B, N_c, 3)` nodes' ``(x/z, y/z, z)`` in the cloud frame;
                geometric mode: the nodes' positions.
            valid_2d: :math:`(B, P)` bool, image patches that may be attended to
                (geometric mode; default all).

        Returns:
            ``(feats_2d, feats_3d)`` of the same shapes.

        Raises:
            ShapeError: shapes that do not agree.
        """
        dims = check_shape(feats_2d, "feats_2d", ("B", "P", "C"))
        check_shape(rays_2d, "rays_2d", ("B", "P", 3 if self.geometric else 2), dims)
        check_shape(feats_3d, "feats_3d", ("B", "Nc", "C"), dims)
        check_shape(geom_3d, "geom_3d", ("B", "Nc", 3), dims)
        bias_2d = bias_3d = cross_2d = None
        if self.geometric:
            x2, x3 = feats_2d, feats_3d
            bias_2d = self.dist_2d(rays_2d, valid_2d)
            bias_3d = self.dist_3d(geom_3d)
            if valid_2d is not None:  # point tokens attend to valid image patches only
                cross_2d = (~valid_2d[:, None, None, :]).to(x2.dtype) * -1e4
                cross_2d = cross_2d.expand(-1, bias_2d.shape[1], geom_3d.shape[1], -1)
        else:
            x2 = feats_2d + self.pos_2d(rays_2d)
            x3 = feats_3d + self.pos_3d(geom_3d)
        for i in range(0, len(self.blocks), 4):
            x2 = self.blocks[i](x2, x2, bias_2d)
            x3 = self.blocks[i + 1](x3, x3, bias_3d)
            x2, x3 = self.blocks[i + 2](x2, x3), self.blocks[i + 3](x3, x2, cross_2d)
        return x2, x3
