"""The image / point cloud pair that every data source returns, and its collate function.

A :class:`Sample` is one registration problem with its ground truth: an RGB image, the
depth map of the same camera, a point cloud in its own frame, the intrinsics, and the
cloud-to-camera pose ``(R, t)`` (``x_cam = R p + t``, the library's pose convention, see
:doc:`/conventions`). Synthetic pairs (:mod:`diffreg_ops.data.synthetic`) and the
2D3D-MATR layout of 7-Scenes / RGB-D Scenes V2 (:mod:`diffreg_ops.data.matr`) both produce
it, so a model sees one type whatever the source.

Clouds of different samples have different sizes; :func:`collate_samples` stacks a list of
samples into a :class:`SampleBatch`, padding the clouds with zeros and returning a mask of
the real points.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch

from .._checks import check_float, check_shape

__all__ = ["Sample", "SampleBatch", "collate_samples"]


class Sample(NamedTuple):
    """One image / point cloud pair with its ground truth.

    Attributes:
        image: :math:`(3, H, W)` RGB in ``[0, 1]``.
        depth: :math:`(1, H, W)` metric depth ``z`` in metres, ``0`` where invalid.
        points: :math:`(N, 3)` the point cloud, in the cloud's own frame (metres).
        K: :math:`(3, 3)` pinhole intrinsics of the image (and of the depth map).
        R: :math:`(3, 3)` cloud-to-camera rotation.
        t: :math:`(3,)` cloud-to-camera translation: ``x_cam = R @ p + t``.
        overlap: the fraction of cloud points that the depth map sees (see
            :func:`diffreg_ops.data.cloud_visibility`).
        scene: the scene's name.
        name: an identifier of the sample within its source (e.g. the image file).
        depth_gt: :math:`(1, H, W)` the clean depth of the same camera, the ground truth
            that supervision and metrics use while ``depth`` (the sensor's) is the model's
            input; the loaders set it (a generator's noise-free depth; on real data the
            one depth map, ``depth`` itself); ``None``: ``depth`` serves both.
    """

    image: torch.Tensor
    depth: torch.Tensor
    points: torch.Tensor
    K: torch.Tensor
    R: torch.Tensor
    t: torch.Tensor
    overlap: float
    scene: str
    name: str
    depth_gt: torch.Tensor | None = None


class SampleBatch(NamedTuple):
    """A batch of samples; clouds padded to the largest one.

    Attributes:
        image: :math:`(B, 3, H, W)`.
        depth: :math:`(B, 1, H, W)`.
        points: :math:`(B, N_{max}, 3)`, zero past each sample's own size.
        points_mask: :math:`(B, N_{max})` bool, ``True`` for real points.
        K: :math:`(B, 3, 3)`.
        R: :math:`(B, 3, 3)`.
        t: :math:`(B, 3)`.
        overlap: :math:`(B,)`.
        scene: the ``B`` scene names.
        name: the ``B`` sample names.
        depth_gt: :math:`(B, 1, H, W)` the clean depths (a sample's ``depth`` where its
            ``depth_gt`` is ``None``).
    """

    image: torch.Tensor
    depth: torch.Tensor
    points: torch.Tensor
    points_mask: torch.Tensor
    K: torch.Tensor
    R: torch.Tensor
    t: torch.Tensor
    overlap: torch.Tensor
    scene: tuple[str, ...]
    name: tuple[str, ...]
    depth_gt: torch.Tensor

    def to(
        self, device: torch.device | str | None = None, dtype: torch.dtype | None = None
    ) -> SampleBatch:
        """The batch on another device and/or floating dtype (the mask stays bool).

        Args:
            device: target device (``None``: unchanged).
            dtype: target floating dtype (``None``: unchanged).

        Returns:
            A new :class:`SampleBatch`.

        Raises:
            ValueError: if ``dtype`` is not a floating dtype.

        Example:
            >>> s = Sample(torch.zeros(3, 2, 2), torch.zeros(1, 2, 2), torch.zeros(4, 3),
            ...            torch.eye(3), torch.eye(3), torch.zeros(3), 1.0, "a", "0")
            >>> collate_samples([s]).to(dtype=torch.float64).points.dtype
            torch.float64
        """
        if dtype is not None and not dtype.is_floating_point:
            raise ValueError(f"dtype: expected a floating dtype, got {dtype}")

        def move(x: torch.Tensor) -> torch.Tensor:
            return x.to(device=device, dtype=dtype)

        return SampleBatch(
            image=move(self.image),
            depth=move(self.depth),
            points=move(self.points),
            points_mask=self.points_mask.to(device=device),
            K=move(self.K),
            R=move(self.R),
            t=move(self.t),
            overlap=move(self.overlap),
            scene=self.scene,
            name=self.name,
            depth_gt=move(self.depth_gt),
        )


def _check_sample(s: object, i: int, ref: Sample | None) -> Sample:
    if not isinstance(s, Sample):
        raise ValueError(f"samples[{i}]: expected a Sample, got {type(s).__name__}")
    dims: dict[str, int] = {}
    if ref is not None:
        dims = {"H": ref.image.shape[1], "W": ref.image.shape[2]}
    check_shape(s.image, f"samples[{i}].image", (3, "H", "W"), dims)
    check_shape(s.depth, f"samples[{i}].depth", (1, "H", "W"), dims)
    if s.depth_gt is not None:
        check_shape(s.depth_gt, f"samples[{i}].depth_gt", (1, "H", "W"), dims)
    check_shape(s.points, f"samples[{i}].points", ("N", 3), dims)
    check_shape(s.K, f"samples[{i}].K", (3, 3))
    check_shape(s.R, f"samples[{i}].R", (3, 3))
    check_shape(s.t, f"samples[{i}].t", (3,))
    for field in ("image", "depth", "points", "K", "R", "t", "depth_gt"):
        x = getattr(s, field)
        if x is None:  # depth_gt: depth serves both
            continue
        check_float(x, f"samples[{i}].{field}")
        if ref is not None and (x.dtype != ref.image.dtype or x.device != ref.image.device):
            raise ValueError(
                f"samples[{i}].{field}: dtype/device {x.dtype}/{x.device} differs from "
                f"samples[0].image's {ref.image.dtype}/{ref.image.device}"
            )
    return s


def collate_samples(samples: Sequence[Sample], pad_value: float = 0.0) -> SampleBatch:
    """Stack samples into a batch, padding clouds of different sizes.

    Use it as ``torch.utils.data.DataLoader(..., collate_fn=collate_samples)``.

    Args:
        samples: ``B >= 1`` samples whose images have one size ``(H, W)`` and whose
            tensors share one dtype and device; clouds :math:`(N_b, 3)` may differ in size.
        pad_value: the coordinate value written into padded point slots.

    Returns:
        A :class:`SampleBatch` with ``points`` :math:`(B, N_{max}, 3)` and
        ``points_mask`` :math:`(B, N_{max})`.

    Raises:
        ValueError: if ``samples`` is empty, an element is not a :class:`Sample`, or
            dtypes/devices differ.
        ShapeError: if a tensor has the wrong shape or image sizes differ.

    Example:
        >>> def s(n):
        ...     return Sample(torch.rand(3, 4, 5), torch.rand(1, 4, 5), torch.rand(n, 3),
        ...                   torch.eye(3), torch.eye(3), torch.zeros(3), 0.8, "room", str(n))
        >>> batch = collate_samples([s(7), s(3)])
        >>> batch.points.shape, batch.points_mask.sum(1).tolist()
        (torch.Size([2, 7, 3]), [7, 3])
    """
    if len(samples) == 0:
        raise ValueError("samples: expected at least one Sample, got an empty sequence")
    first = _check_sample(samples[0], 0, None)
    checked = [first] + [_check_sample(s, i, first) for i, s in enumerate(samples[1:], 1)]
    B = len(checked)
    n_max = max(s.points.shape[0] for s in checked)
    ref = first.image
    points = torch.full((B, n_max, 3), float(pad_value), dtype=ref.dtype, device=ref.device)
    mask = torch.zeros(B, n_max, dtype=torch.bool, device=ref.device)
    for b, s in enumerate(checked):  # a copy per sample: sizes differ, no batched op exists
        n = s.points.shape[0]
        points[b, :n] = s.points
        mask[b, :n] = True
    return SampleBatch(
        image=torch.stack([s.image for s in checked]),
        depth=torch.stack([s.depth for s in checked]),
        points=points,
        points_mask=mask,
        K=torch.stack([s.K for s in checked]),
        R=torch.stack([s.R for s in checked]),
        t=torch.stack([s.t for s in checked]),
        overlap=torch.tensor(
            [float(s.overlap) for s in checked], dtype=ref.dtype, device=ref.device
        ),
        scene=tuple(s.scene for s in checked),
        name=tuple(s.name for s in checked),
        depth_gt=torch.stack([s.depth if s.depth_gt is None else s.depth_gt for s in checked]),
    )
