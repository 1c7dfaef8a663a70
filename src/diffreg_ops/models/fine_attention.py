"""Attention inside each matched patch pair (the fine level of the RGB-D model).

The fine features of neighbouring pixels and of neighbouring points are nearly the same
(cosine 0.998-1.000 on the shipped model, docs/models.rst): a convolution or a kNN
aggregation describes the surface around a pixel or a point, not *where on it* the pixel
or point lies, so the fine matching inside a patch pair cannot tell a point from its
neighbours. :class:`FineAttention` gives every token of a patch pair that position: a few
rounds of self-attention inside each side, biased by the pairwise 3-D distances of its
tokens (lifted pixels in the camera frame, cloud points in the cloud frame; invariant to
the unknown pose, :class:`~diffreg_ops.models.DistanceEmbedding`), and cross-attention
between the two sides on content. Its output is added to the centred set features through
a projection that starts at zero, so a model that gets it starts where it was; that output
is centred on each set's mean, so that the attention cannot make a set's members alike
(what the fine circle loss rewards over poor features: a first training run did).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from .._checks import check_shape
from .attention import CoarseAttention

__all__ = ["FineAttention"]


class FineAttention(nn.Module):
    """``layers`` rounds of (self 2-D, self 3-D, cross 2-D<-3-D, cross 3-D<-2-D) attention
    inside each patch pair, with distance biases in the self-attention.

    Args:
        dim: feature channels of both sides.
        layers: rounds.
        heads: attention heads (``dim`` must be a multiple).
        sigma: metres per unit of the embedded distances.

    Raises:
        ValueError: bad sizes.

    Example:
        >>> att = FineAttention(8, layers=1, heads=2)
        >>> f2, f3 = att(torch.randn(2, 3, 16, 8), torch.rand(2, 3, 16, 3),
        ...              torch.randn(2, 3, 12, 8), torch.rand(2, 3, 12, 3))
        >>> f2.shape, f3.shape
        (torch.Size([2, 3, 16, 8]), torch.Size([2, 3, 12, 8]))
    """

    def __init__(self, dim: int, layers: int = 1, heads: int = 4, sigma: float = 0.05) -> None:
        super().__init__()
        if dim < 1 or layers < 1 or heads < 1 or dim % heads or not sigma > 0:
            raise ValueError(
                f"FineAttention: bad sizes dim={dim}, layers={layers}, heads={heads}, sigma={sigma}"
            )
        # the rounds are CoarseAttention's geometric ones, run on each patch pair's sets
        self.attention = CoarseAttention(dim, layers, heads, geometric=True, sigma=sigma)
        self.out_2d = nn.Linear(dim, dim)
        self.out_3d = nn.Linear(dim, dim)
        for lin in (self.out_2d, self.out_3d):  # start as the identity on the features
            nn.init.zeros_(lin.weight)
            nn.init.zeros_(lin.bias)

    def forward(
        self,
        feats_2d: torch.Tensor,
        pos_2d: torch.Tensor,
        feats_3d: torch.Tensor,
        pos_3d: torch.Tensor,
        valid_2d: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Contextualise the pixels and points of each patch pair.

        Args:
            feats_2d: :math:`(B, K, S, C)` features of each pair's ``S`` pixels.
            pos_2d: :math:`(B, K, S, 3)` the pixels lifted with the image's depth (camera
                frame, metres; any value where invalid).
            feats_3d: :math:`(B, K, G, C)` features of each pair's ``G`` points.
            pos_3d: :math:`(B, K, G, 3)` the points (cloud frame, metres).
            valid_2d: :math:`(B, K, S)` bool, pixels with depth (default: all); the others
                are attended to by nobody.

        Returns:
            ``(feats_2d, feats_3d)``: each side centred on its set's mean and L2-normalised
            (as :func:`~diffreg_ops.models.set_features` gives them), plus the attention's
            projected output centred on its set's mean (of the pixels with depth); the same
            shapes.

        Raises:
            ShapeError: shapes that do not agree.
        """
        dims = check_shape(feats_2d, "feats_2d", ("B", "K", "S", "C"))
        check_shape(pos_2d, "pos_2d", ("B", "K", "S", 3), dims)
        check_shape(feats_3d, "feats_3d", ("B", "K", "G", "C"), dims)
        check_shape(pos_3d, "pos_3d", ("B", "K", "G", 3), dims)
        b, k, s, c = feats_2d.shape
        g = feats_3d.shape[2]
        valid = None
        if valid_2d is not None:
            check_shape(valid_2d, "valid_2d", ("B", "K", "S"), dims)
            valid = valid_2d.reshape(b * k, s)
        # the tokens: what varies inside each set, at unit norm times sqrt(C) (the scale
        # the blocks' layer norms work at)
        scale = math.sqrt(c)
        x2 = feats_2d - feats_2d.mean(2, keepdim=True)
        x3 = feats_3d - feats_3d.mean(2, keepdim=True)
        x2 = F.normalize(x2, dim=-1).reshape(b * k, s, c)
        x3 = F.normalize(x3, dim=-1).reshape(b * k, g, c)
        h2, h3 = self.attention(
            x2 * scale,
            pos_2d.reshape(b * k, s, 3).to(x2.dtype),
            x3 * scale,
            pos_3d.reshape(b * k, g, 3).to(x3.dtype),
            valid,
        )
        o2, o3 = self.out_2d(h2) / scale, self.out_3d(h3) / scale
        if valid is None:
            y2 = x2 + o2 - o2.mean(1, keepdim=True)
        else:  # the mean of the pixels with depth (the others read nothing of them)
            w = valid[..., None].to(o2.dtype)
            y2 = x2 + o2 - (o2 * w).sum(1, keepdim=True) / w.sum(1, keepdim=True).clamp_min(1)
        y3 = x3 + o3 - o3.mean(1, keepdim=True)
        return y2.reshape(b, k, s, c), y3.reshape(b, k, g, c)
