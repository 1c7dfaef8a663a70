r"""Pose-invariant geometry for the RGB-D reference model (``image_input = "rgbd"``).

With the image's own depth map, image pixels can be lifted to 3-D in the camera frame. The
image then shows the same kind of object as the cloud, a set of surface points, only in
another frame. Two things follow, both invariant to the unknown pose:

* :func:`lift_patches` gives each 8 x 8 image patch a 3-D centre and
  :func:`lift_pixels` a cloud of lifted pixels, so that one point encoder (shared
  weights, relative coordinates only) describes the local shape around an image patch and
  around a point node alike;
* :class:`PixelGeometry` describes every fine pixel from the point features of the lifted
  pixels around it, so that the fine level too compares like with like;
* :class:`DistanceEmbedding` turns the pairwise distances between the tokens of one side
  (image patch centres, or point nodes) into per-head attention biases, in the manner of
  GeoTransformer's geometric structure embedding: distances do not change under a rigid
  motion, so the self-attention of both sides sees the same structure.

Pixels without depth (``depth <= 0``) are never lifted; a patch without any valid pixel is
flagged invalid.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from .._checks import check_shape
from ._geometry import image_rays
from .encoders import _LocalAggregation, knn

__all__ = ["DistanceEmbedding", "PixelGeometry", "lift_patches", "lift_pixels"]


def _camera_points(depth: torch.Tensor, K: torch.Tensor, cell: int) -> torch.Tensor:
    """``(B, H/cell, W/cell, 3)`` camera-frame points of the pixels sampled every ``cell``."""
    d = depth[:, 0, ::cell, ::cell]
    h, w = depth.shape[-2:]
    rays = image_rays(h, w, K, depth, 1)[:, ::cell, ::cell]
    return torch.cat((rays * d[..., None], d[..., None]), dim=-1)


def lift_patches(
    depth: torch.Tensor, K: torch.Tensor, patch: int = 8
) -> tuple[torch.Tensor, torch.Tensor]:
    """3-D centres of the image patches: the mean of their pixels lifted with ``depth``.

    Args:
        depth: :math:`(B, 1, H, W)` depth in metres, ``<= 0`` where missing; ``H`` and
            ``W`` multiples of ``patch``.
        K: :math:`(B, 3, 3)` intrinsics.
        patch: patch size in pixels.

    Returns:
        ``(centres, valid)``: :math:`(B, P, 3)` camera-frame centres (row-major patches,
        ``P = H W / patch^2``; the centre of the valid ones where a patch has no depth) and
        :math:`(B, P)` bool, patches with at least one valid pixel.

    Raises:
        ShapeError: bad shapes.

    Example:
        >>> K = torch.tensor([[[20.0, 0, 7.5], [0, 20, 7.5], [0, 0, 1]]])
        >>> c, ok = lift_patches(torch.full((1, 1, 16, 16), 2.0), K)
        >>> c.shape, bool(ok.all()), float(c[..., 2].mean())
        (torch.Size([1, 4, 3]), True, 2.0)
    """
    dims = check_shape(depth, "depth", ("B", 1, "H", "W"))
    check_shape(K, "K", ("B", 3, 3), dims)
    b, _, h, w = depth.shape
    if h % patch or w % patch:
        raise ValueError(f"depth: H and W must be multiples of patch={patch}, got {h}x{w}")
    pts = _camera_points(depth, K, 1)  # (B, H, W, 3)
    ok = (depth[:, 0] > 0).to(depth.dtype)
    hp, wp = h // patch, w // patch
    tiles = lambda x: x.reshape(b, hp, patch, wp, patch, -1).sum((2, 4)).reshape(b, hp * wp, -1)
    n = tiles(ok[..., None])
    centres = tiles(pts * ok[..., None]) / n.clamp_min(1.0)
    valid = n[..., 0] > 0
    # a placeholder for patches without depth: the mean of the valid centres
    fill = (centres * valid[..., None]).sum(1, keepdim=True) / valid.sum(1).clamp_min(1)[
        :, None, None
    ]
    return torch.where(valid[..., None], centres, fill), valid


def lift_pixels(
    depth: torch.Tensor,
    K: torch.Tensor,
    num: int,
    *,
    stride: int = 2,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """A cloud of ``num`` lifted pixels per image, drawn with density even on the surfaces.

    Pixels of the ``stride`` grid with valid depth are drawn with probability proportional
    to ``z^2`` (the area a pixel covers on a surface facing the camera), so that the
    lifted cloud is about as evenly spread as a voxel-downsampled one; without
    replacement when there are at least ``num`` of them. An image without any valid depth
    gives ``num`` copies of the camera centre.

    Args:
        depth: :math:`(B, 1, H, W)` depth, ``<= 0`` where missing.
        K: :math:`(B, 3, 3)` intrinsics.
        num: points per image.
        stride: pixel grid step.
        generator: the draws (e.g. a fixed seed at inference).

    Returns:
        :math:`(B, num, 3)` camera-frame points.

    Raises:
        ShapeError: bad shapes.
        ValueError: ``num < 1``.

    Example:
        >>> K = torch.tensor([[[20.0, 0, 7.5], [0, 20, 7.5], [0, 0, 1]]])
        >>> lift_pixels(torch.full((1, 1, 16, 16), 2.0), K, 10).shape
        torch.Size([1, 10, 3])
    """
    dims = check_shape(depth, "depth", ("B", 1, "H", "W"))
    check_shape(K, "K", ("B", 3, 3), dims)
    if num < 1:
        raise ValueError(f"num: expected >= 1, got {num}")
    pts = _camera_points(depth, K, stride).flatten(1, 2)  # (B, Q, 3)
    z = pts[..., 2]
    weight = torch.where(z > 0, z.square(), torch.zeros_like(z))
    counts = (z > 0).sum(1).tolist()  # one host read for the batch
    out = []
    for i, count in enumerate(counts):  # per image: the number of valid pixels differs
        if count == 0:
            out.append(pts.new_zeros(num, 3))
            continue
        w = weight[i].float()
        if generator is not None:  # draw where the generator lives
            w = w.to(generator.device)
        idx = torch.multinomial(w, num, replacement=count < num, generator=generator)
        out.append(pts[i, idx.to(pts.device)])
    return torch.stack(out)


class PixelGeometry(nn.Module):
    r"""Fine pixel features in the point encoder's space, from the lifted pixels around them.

    Each fine pixel (every ``stride`` pixels) is lifted with its depth to :math:`q_i`, and
    described like a point of the cloud is by the point encoder's aggregation (a learnt
    MLP on the neighbour's feature and relative position, max over neighbours), over its
    ``k`` nearest points of the lifted-pixel cloud :math:`l_j` whose features :math:`f_j`
    the (shared) point encoder computed:
    :math:`h_i = \max_j \mathrm{MLP}([f_j, (l_j - q_i) / r])`, then a linear map that
    starts at zero (a model trained without it is unchanged), times ``gain``. The RGB-D model adds
    :math:`h_i` to the image encoder's fine feature, so the fine level matches a pixel to
    a point by a description of the same kind on both sides, as the coarse level does
    (docs/models.rst). Pixels without depth get zero.

    Args:
        dim: feature channels (the point encoder's fine channels).
        radius: metres; relative positions are divided by it.
        k: lifted neighbours of each pixel.
        gain: a fixed factor on the output, a learning-rate multiplier for the output map
            that starts at zero: Adam moves a weight by about the learning rate a step
            whatever its gradient's scale, and the features this one is added to are large
            (the shipped image encoder's fine features have a median norm of 11.7; with
            ``gain = 1`` this map's output was 1 % of that after 100 steps at lr 5e-4).

    Raises:
        ValueError: non-positive sizes.

    Example:
        >>> geo = PixelGeometry(8, 0.1)
        >>> K = torch.tensor([[[20.0, 0, 7.5], [0, 20, 7.5], [0, 0, 1]]])
        >>> depth = torch.full((1, 1, 16, 16), 2.0)
        >>> lifted = lift_pixels(depth, K, 20)
        >>> geo(depth, K, lifted, torch.randn(1, 20, 8), stride=2).shape
        torch.Size([1, 64, 8])
    """

    def __init__(self, dim: int, radius: float, k: int = 4, gain: float = 1.0) -> None:
        super().__init__()
        if dim < 1 or k < 1 or not radius > 0 or not gain > 0:
            raise ValueError("PixelGeometry: dim, k, radius and gain must be positive")
        self.k, self.gain = k, gain
        self.aggregate = _LocalAggregation(dim, dim, radius)
        self.out = nn.Linear(dim, dim)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(
        self,
        depth: torch.Tensor,
        K: torch.Tensor,
        lifted: torch.Tensor,
        lifted_features: torch.Tensor,
        stride: int = 2,
    ) -> torch.Tensor:
        """Describe the fine pixels.

        Args:
            depth: :math:`(B, 1, H, W)` depth, ``<= 0`` where missing.
            K: :math:`(B, 3, 3)` intrinsics.
            lifted: :math:`(B, N, 3)` the lifted-pixel cloud (:func:`lift_pixels`).
            lifted_features: :math:`(B, N, C)` its point features.
            stride: the fine grid's step in pixels.

        Returns:
            :math:`(B, (H / s) (W / s), C)` features of the fine pixels (row-major).

        Raises:
            ShapeError: shapes that do not agree.
        """
        dims = check_shape(depth, "depth", ("B", 1, "H", "W"))
        check_shape(K, "K", ("B", 3, 3), dims)
        check_shape(lifted, "lifted", ("B", "N", 3), dims)
        check_shape(lifted_features, "lifted_features", ("B", "N", "C"), dims)
        pixels = _camera_points(depth, K, stride).flatten(1, 2)  # (B, Q, 3)
        k = min(self.k, lifted.shape[1])
        with torch.no_grad():  # one sample at a time: a (Q, N) distance matrix each
            nb = torch.cat([knn(pixels[i : i + 1], lifted[i : i + 1], k) for i in range(dims["B"])])
        h = self.out(self.aggregate(lifted_features, lifted, pixels, nb))
        return h * (self.gain * (pixels[..., 2:] > 0).to(h.dtype))


class DistanceEmbedding(nn.Module):
    r"""Per-head attention biases from the pairwise geometry of a token set.

    ``bias[b, h, i, j] = MLP(sin_emb(||p_i - p_j|| / sigma))_h``, with the sinusoidal
    embedding of a transformer's positions; invariant to any rigid motion of ``p``.
    With ``offsets=True`` the MLP also reads the sinusoidal embedding of each coordinate of
    the offset ``p_j - p_i``: invariant to translations only, but it tells the directions
    apart (which way is up, what lies to the left), which distances alone cannot; use it
    where the two frames differ by small rotations.
    Tokens flagged invalid get a large negative bias as keys, so nobody attends to them.

    Args:
        heads: attention heads.
        sigma: metres per unit of the embedded distance.
        dim: channels of the sinusoidal embedding (even).
        offsets: also embed the offsets (see above).

    Example:
        >>> emb = DistanceEmbedding(heads=2)
        >>> emb(torch.rand(3, 5, 3)).shape
        torch.Size([3, 2, 5, 5])
    """

    def __init__(
        self, heads: int, sigma: float = 0.2, dim: int = 32, offsets: bool = False
    ) -> None:
        super().__init__()
        if heads < 1 or dim < (6 if offsets else 2) or dim % 2 or not sigma > 0:
            raise ValueError(
                f"DistanceEmbedding: bad sizes heads={heads}, dim={dim}, sigma={sigma}"
            )
        self.sigma, self.dim, self.offsets = sigma, dim, offsets
        cin = 2 * dim if offsets else dim
        self.mlp = nn.Sequential(nn.Linear(cin, dim), nn.ReLU(), nn.Linear(dim, heads))

    def _sinusoid(self, x: torch.Tensor, dim: int) -> torch.Tensor:
        half = dim // 2
        freq = torch.exp(
            torch.arange(half, dtype=x.dtype, device=x.device) * (-math.log(1e4) / half)
        )
        angle = x[..., None] * freq
        return torch.cat((angle.sin(), angle.cos()), dim=-1)

    def forward(self, positions: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
        """Biases of one token set.

        Args:
            positions: :math:`(B, L, 3)` token positions (metres).
            valid: :math:`(B, L)` bool, tokens that may be attended to (default: all).

        Returns:
            :math:`(B, heads, L, L)` additive attention biases.
        """
        check_shape(positions, "positions", ("B", "L", 3))
        emb = self._sinusoid(torch.cdist(positions, positions) / self.sigma, self.dim)
        if self.offsets:
            off = (positions[:, None, :, :] - positions[:, :, None, :]) / self.sigma
            # a third of the channels per coordinate, rounded down to an even count
            per = max(2, (self.dim // 3) // 2 * 2)
            parts = [self._sinusoid(off[..., k], per) for k in range(3)]
            pad = emb.new_zeros(*emb.shape[:-1], self.dim - 3 * per)
            emb = torch.cat((emb, *parts, pad), dim=-1)
        bias = self.mlp(emb).permute(0, 3, 1, 2)
        if valid is not None:
            bias = bias.masked_fill(~valid[:, None, None, :], -1e4)
        return bias
