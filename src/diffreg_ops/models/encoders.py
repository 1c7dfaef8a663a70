"""The reference model's two backbones: a small ResNet-FPN image encoder and a kNN point encoder.

Both give a **coarse** level (image patches of ``patch`` x ``patch`` pixels; point patches
around farthest-point-sampled nodes) and a **fine** level (image features every ``stride``
pixels; one feature per point). Inputs carry their geometry explicitly: the image encoder
sees the normalised ray ``K^-1 (u, v, 1)`` of each pixel as two extra channels, the point
encoder the coordinates. Everything is plain torch (no compiled extensions), batched, and
device-agnostic.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .._checks import check_shape
from ._geometry import gather, image_rays, ray_depth

__all__ = [
    "ImageEncoder",
    "ImageFeatures",
    "PointEncoder",
    "PointFeatures",
    "farthest_point_sampling",
    "knn",
]


def knn(query: torch.Tensor, ref: torch.Tensor, k: int) -> torch.Tensor:
    """Indices of the ``k`` nearest reference points of each query point.

    CPU input is searched with a k-d tree per sample (scipy's ``cKDTree``: exact
    distances in float64, O(M k) memory; under ``torch.compile`` it runs eagerly, a graph
    break). CUDA tensors, input wrapped by a ``torch.func`` transform and input that is
    not finite take the distance matrix (``torch.cdist``: O(M N) memory; its expansion of
    ``|q - r|^2`` can order near-tied neighbours differently).

    Args:
        query: :math:`(B, M, 3)` query points.
        ref: :math:`(B, N, 3)` reference points, ``N >= k``.
        k: neighbours.

    Returns:
        :math:`(B, M, k)` int64 indices into ``ref``, nearest first.

    Raises:
        ShapeError: shapes that do not agree.
        ValueError: if ``k`` is not in ``[1, N]``.

    Example:
        >>> knn(torch.rand(2, 5, 3), torch.rand(2, 9, 3), 4).shape
        torch.Size([2, 5, 4])
    """
    dims = check_shape(query, "query", ("B", "M", 3))
    check_shape(ref, "ref", ("B", "N", 3), dims)
    if not 1 <= k <= ref.shape[1]:
        raise ValueError(f"k: expected 1 <= k <= {ref.shape[1]}, got {k}")
    if query.device.type == "cpu":
        idx = _knn_tree(query, ref, k)
        if idx is not None:
            return idx
    return torch.cdist(query, ref).topk(k, dim=-1, largest=False).indices


@torch.compiler.disable  # numpy reads the values: a compiled caller runs it eagerly
def _knn_tree(query: torch.Tensor, ref: torch.Tensor, k: int) -> torch.Tensor | None:
    """:func:`knn` by a k-d tree per sample: O((M + N) log N) time and O(M k) memory, where
    the distance matrix costs O(M N) of both (1 GiB of float32 at M = N = 16384). None where
    numpy cannot read the input (wrapped by a ``torch.func`` transform) or it is not finite."""
    from scipy.spatial import cKDTree

    wrapped = torch._C._functorch.is_functorch_wrapped_tensor
    if wrapped(query) or wrapped(ref) or not bool(query.isfinite().all() & ref.isfinite().all()):
        return None
    q = query.detach().double().numpy()
    r = ref.detach().double().numpy()
    workers = torch.get_num_threads()
    idx = np.zeros((q.shape[0], q.shape[1], k), dtype=np.int64)
    for i in range(q.shape[0]):
        idx[i] = cKDTree(r[i]).query(q[i], k, workers=workers)[1].reshape(-1, k)
    return torch.from_numpy(idx)


def farthest_point_sampling(points: torch.Tensor, num: int) -> torch.Tensor:
    """Deterministic farthest point sampling, starting from point 0.

    Args:
        points: :math:`(B, N, 3)`.
        num: how many points to pick, ``1 <= num <= N``.

    Returns:
        :math:`(B, num)` int64 indices.

    Raises:
        ShapeError: if ``points`` is not :math:`(B, N, 3)`.
        ValueError: if ``num`` is out of range.

    Example:
        >>> farthest_point_sampling(torch.rand(2, 50, 3), 8).shape
        torch.Size([2, 8])
    """
    check_shape(points, "points", ("B", "N", 3))
    b, n, _ = points.shape
    if not 1 <= num <= n:
        raise ValueError(f"num: expected 1 <= num <= {n}, got {num}")
    picks = [torch.zeros(b, 1, dtype=torch.long, device=points.device)]
    dist = torch.full((b, n), float("inf"), dtype=points.dtype, device=points.device)
    last = points[:, :1]
    for _ in range(1, num):  # a loop over picks, not over samples or points
        dist = torch.minimum(dist, (points - last).square().sum(-1))
        picks.append(dist.argmax(dim=1, keepdim=True))
        last = torch.gather(points, 1, picks[-1][..., None].expand(-1, -1, 3))
    # the picks are concatenated, not written into a preallocated index tensor: inductor
    # (torch 2.13, CPU) mis-compiles that in-place write in the loop when the indices are
    # then gathered (other samples' picks came back; tests/test_models_compile.py)
    return torch.cat(picks, dim=1)


class _ResBlock(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1)
        self.norm1 = nn.GroupNorm(4, cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1)
        self.norm2 = nn.GroupNorm(4, cout)
        self.skip = nn.Conv2d(cin, cout, 1, stride)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.norm1(self.conv1(x)))
        return F.relu(self.norm2(self.conv2(y)) + self.skip(x))


class ImageFeatures(NamedTuple):
    """Image features of :class:`ImageEncoder`.

    Attributes:
        coarse: :math:`(B, C_c, H/p, W/p)` patch features (``p`` the patch size).
        fine: :math:`(B, C_f, H/s, W/s)` fine features (``s`` the fine stride).
    """

    coarse: torch.Tensor
    fine: torch.Tensor


class ImageEncoder(nn.Module):
    """ResNet-style encoder with a small FPN: fine features at stride 2, coarse at stride 8.

    Args:
        coarse_dim: channels of the coarse (patch) features.
        fine_dim: channels of the fine features.
        width: channels of the first stage (later stages use 1.5x and 2x).
        depth_input: also read the image's own depth map (RGB-D): its inverse depth
            ``1 / z`` and a validity channel (0 where the depth is missing).

    Raises:
        ValueError: non-positive sizes.

    Example:
        >>> enc = ImageEncoder(coarse_dim=16, fine_dim=8, width=8)
        >>> K = torch.tensor([[60.0, 0, 31.5], [0, 60, 23.5], [0, 0, 1]])
        >>> out = enc(torch.rand(2, 3, 48, 64), K)
        >>> out.coarse.shape, out.fine.shape
        (torch.Size([2, 16, 6, 8]), torch.Size([2, 8, 24, 32]))
    """

    stride = 2
    patch = 8

    def __init__(
        self, coarse_dim: int = 64, fine_dim: int = 32, width: int = 24, depth_input: bool = False
    ) -> None:
        super().__init__()
        if min(coarse_dim, fine_dim, width) < 1:
            raise ValueError("coarse_dim, fine_dim, width: expected positive ints")
        self.depth_input = depth_input
        w1, w2, w3 = width, width * 3 // 2, width * 2
        cin = 7 if depth_input else 5
        self.stem = nn.Sequential(nn.Conv2d(cin, w1, 4, 2, 1), nn.GroupNorm(4, w1), nn.ReLU())
        self.stage1 = _ResBlock(w1, w1, 1)  # stride 2
        self.stage2 = _ResBlock(w1, w2, 2)  # stride 4
        self.stage3 = _ResBlock(w2, w3, 2)  # stride 8
        self.lat1 = nn.Conv2d(w1, fine_dim, 1)
        self.lat2 = nn.Conv2d(w2, fine_dim, 1)
        self.lat3 = nn.Conv2d(w3, fine_dim, 1)
        self.fine_out = nn.Conv2d(fine_dim, fine_dim, 3, 1, 1)
        self.coarse_out = nn.Conv2d(w3, coarse_dim, 1)

    def forward(
        self, image: torch.Tensor, K: torch.Tensor, depth: torch.Tensor | None = None
    ) -> ImageFeatures:
        """Encode images.

        Args:
            image: :math:`(B, 3, H, W)` RGB in ``[0, 1]``; ``H`` and ``W`` multiples of 8.
            K: :math:`(3, 3)` or :math:`(B, 3, 3)` intrinsics.
            depth: :math:`(B, 1, H, W)` the image's depth in metres, ``<= 0`` where
                missing; required with ``depth_input``, ignored otherwise.

        Returns:
            :class:`ImageFeatures`.

        Raises:
            ShapeError: a bad image shape.
            ValueError: ``depth_input`` without ``depth``.
        """
        dims = check_shape(image, "image", ("B", 3, "H", "W"))
        _, _, h, w = image.shape
        if h % self.patch or w % self.patch:
            raise ValueError(f"image: H and W must be multiples of {self.patch}, got {h}x{w}")
        Kb = K.expand(dims["B"], 3, 3) if K.dim() == 2 else K
        rays = image_rays(h, w, Kb, image, 1).permute(0, 3, 1, 2)
        parts = [(image - 0.5) * 2.0, rays]
        if self.depth_input:
            if depth is None:
                raise ValueError("depth: required by an RGB-D image encoder (depth_input=True)")
            check_shape(depth, "depth", ("B", 1, h, w), dims)
            ok = depth > 0
            inv = torch.where(ok, 1.0 / depth.clamp_min(1e-3), torch.zeros_like(depth))
            parts += [inv, ok.to(image.dtype)]
        x = torch.cat(parts, dim=1)
        x0 = self.stem(x)
        x1 = self.stage1(x0)
        x2 = self.stage2(x1)
        x3 = self.stage3(x2)
        size = x1.shape[-2:]
        fine = (
            self.lat1(x1)
            + F.interpolate(self.lat2(x2), size=size, mode="bilinear", align_corners=False)
            + F.interpolate(self.lat3(x3), size=size, mode="bilinear", align_corners=False)
        )
        return ImageFeatures(self.coarse_out(x3), self.fine_out(F.relu(fine)))


class _LocalAggregation(nn.Module):
    """``h_i = max_j MLP([f_j, (x_j - x_i) / r])`` over the ``k`` neighbours ``j`` of ``i``."""

    def __init__(self, cin: int, cout: int, radius: float) -> None:
        super().__init__()
        self.radius = radius
        self.mlp = nn.Sequential(nn.Linear(cin + 3, cout), nn.ReLU(), nn.Linear(cout, cout))
        self.norm = nn.LayerNorm(cout)

    def forward(
        self,
        feats: torch.Tensor,
        points: torch.Tensor,
        centres: torch.Tensor,
        neighbours: torch.Tensor,
    ) -> torch.Tensor:
        f = gather(feats, neighbours)  # (B, M, k, C)
        rel = (gather(points, neighbours) - centres[:, :, None]) / self.radius
        return F.relu(self.norm(self.mlp(torch.cat((f, rel), dim=-1)).amax(dim=2)))


class PointFeatures(NamedTuple):
    """Point features of :class:`PointEncoder`.

    Attributes:
        coarse: :math:`(B, N_c, C_c)` node (point-patch) features.
        fine: :math:`(B, N, C_f)` per-point features.
        nodes: :math:`(B, N_c, 3)` node positions.
        groups: :math:`(B, N_c, G)` indices of each node's patch points.
    """

    coarse: torch.Tensor
    fine: torch.Tensor
    nodes: torch.Tensor
    groups: torch.Tensor


class PointEncoder(nn.Module):
    """kNN local-aggregation point encoder with farthest-point-sampled coarse nodes.

    Each point enters with its coordinates relative to the cloud's centroid, its ray
    ``(x/z, y/z)`` and its depth ``z`` (in the cloud's own frame). With
    ``absolute=False`` it sees relative coordinates only (translation-invariant features:
    the RGB-D model runs one such encoder on the cloud and on the lifted image pixels).

    Args:
        coarse_dim: channels of the node features.
        fine_dim: channels of the point features.
        num_nodes: coarse nodes (point patches).
        group_size: points in each node's patch (its nearest points).
        k: neighbours of the fine aggregation.
        radius: metres; relative coordinates are divided by it.
        absolute: feed each point's absolute position (see above).

    Raises:
        ValueError: non-positive sizes.

    Example:
        >>> enc = PointEncoder(coarse_dim=16, fine_dim=8, num_nodes=8, group_size=8, k=4)
        >>> out = enc(torch.rand(2, 64, 3))
        >>> out.coarse.shape, out.fine.shape, out.groups.shape
        (torch.Size([2, 8, 16]), torch.Size([2, 64, 8]), torch.Size([2, 8, 8]))
    """

    def __init__(
        self,
        coarse_dim: int = 64,
        fine_dim: int = 32,
        num_nodes: int = 128,
        group_size: int = 16,
        k: int = 16,
        radius: float = 0.1,
        absolute: bool = True,
    ) -> None:
        super().__init__()
        if min(coarse_dim, fine_dim, num_nodes, group_size, k) < 1 or radius <= 0:
            raise ValueError("PointEncoder: sizes and radius must be positive")
        self.num_nodes, self.group_size, self.k = num_nodes, group_size, k
        self.absolute = absolute
        # relative mode: every point starts from one learned feature
        self.embed = nn.Linear(6 if absolute else 1, fine_dim)
        self.fine1 = _LocalAggregation(fine_dim, fine_dim, radius)
        self.fine2 = _LocalAggregation(fine_dim, fine_dim, radius)
        self.pool = _LocalAggregation(fine_dim, coarse_dim, 3 * radius)
        self.node_pos = nn.Linear(3, coarse_dim) if absolute else None
        self.node1 = _LocalAggregation(coarse_dim, coarse_dim, 6 * radius)
        self.coarse_out = nn.Linear(coarse_dim, coarse_dim)
        self.fine_out = nn.Linear(fine_dim + coarse_dim, fine_dim)

    def forward(
        self,
        points: torch.Tensor,
        nodes: torch.Tensor | None = None,
        node_valid: torch.Tensor | None = None,
    ) -> PointFeatures:
        """Encode point clouds.

        Args:
            points: :math:`(B, N, 3)` points (all real; subsample clouds to a common ``N``).
            nodes: :math:`(B, N_c, 3)` given node positions (e.g. lifted image patch
                centres); default: ``num_nodes`` farthest-point-sampled points.
            node_valid: :math:`(B, N_c)` bool with ``nodes``: invalid nodes are nobody's
                neighbours and get zero features.

        Returns:
            :class:`PointFeatures`.

        Raises:
            ShapeError: a bad shape.
            ValueError: fewer points than ``num_nodes``, ``group_size`` or ``k``.
        """
        dims = check_shape(points, "points", ("B", "N", 3))
        centre = points.mean(dim=1, keepdim=True)
        if self.absolute:
            # the point's own ray (x/z, y/z) and depth: clouds come in a camera-like frame,
            # so this is the geometric counterpart of the image encoder's ray channels
            inp = torch.cat((points - centre, ray_depth(points)), dim=-1)
        else:
            inp = points.new_ones(*points.shape[:-1], 1)
        f = F.relu(self.embed(inp))
        nb = knn(points, points, self.k)
        f = f + self.fine1(f, points, points, nb)  # residual: keep each point's own feature
        f = f + self.fine2(f, points, points, nb)
        if nodes is None:
            nodes = gather(points, farthest_point_sampling(points, self.num_nodes))
        else:
            check_shape(nodes, "nodes", ("B", "Nc", 3), dims)
        if node_valid is not None:
            check_shape(node_valid, "node_valid", ("B", nodes.shape[1]), dims)
            far = (centre + 1e3).expand_as(nodes)
            nodes = torch.where(node_valid[..., None], nodes, far)
        groups = knn(nodes, points, self.group_size)
        g = self.pool(f, points, nodes, groups)
        if self.node_pos is not None:
            g = g + self.node_pos(nodes - centre)
        if node_valid is not None:
            g = g * node_valid[..., None].to(g.dtype)
        nn_nodes = knn(nodes, nodes, min(8, nodes.shape[1]))
        if node_valid is not None:  # an invalid neighbour is replaced by the node itself
            own = torch.arange(nodes.shape[1], device=nodes.device)[None, :, None]
            ok = torch.gather(node_valid, 1, nn_nodes.flatten(1)).reshape(nn_nodes.shape)
            nn_nodes = torch.where(ok, nn_nodes, own)
        g = g + self.node1(g, nodes, nodes, nn_nodes)
        if node_valid is not None:
            g = g * node_valid[..., None].to(g.dtype)
        nearest = knn(points, nodes, 1)[..., 0]
        fine = self.fine_out(torch.cat((f, gather(g, nearest)), dim=-1))
        return PointFeatures(self.coarse_out(g), fine, nodes, groups)
