"""Synthetic image-cloud pairs, made as 2D3D-MATR preprocesses 7-Scenes / RGB-D Scenes V2.

For the pairs of one scene (:func:`make_pairs`, :func:`iter_pairs`) the camera moves along
a smooth hand-held-like path inside the room (:mod:`~diffreg_ops.data.scene`,
:mod:`~diffreg_ops.data.trajectory`); a cloud is fused from ``cloud_frames`` consecutive
depth frames (:mod:`~diffreg_ops.data.raycast`) and voxel-downsampled (2.5 cm,
:mod:`~diffreg_ops.data.clouds`); the image is another frame of the same path, at most
``max_gap`` frames away; a pair is kept only if the fraction of cloud points the image's
depth map sees (:func:`~diffreg_ops.data.image_cloud_overlap`) is at least ``min_overlap``
(50 %). :class:`SyntheticPairs` is a dataset of the pairs of many scenes.

Everything is a pure function of the seeds: the same seeds give the same pairs, bit for bit.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any, Literal

import numpy as np
import torch

from .._checks import check_choice, check_image_size
from ..camera import transform_points
from ._io import depth_to_tensor, image_to_tensor
from ._seeds import scene_seed, seed_rng
from .clouds import fuse_depth_frames, image_cloud_overlap
from .raycast import (
    SensorNoise,
    as_f64,
    check_noise,
    default_intrinsics,
    raycast_backend,
    render_arrays,
)
from .sample import Sample
from .scene import SyntheticScene, make_scene
from .trajectory import camera_trajectory

__all__ = ["SyntheticPairs", "iter_pairs", "make_pairs"]

CloudFrame = Literal["camera", "world"]


def _check_pair_options(
    num_pairs: int,
    cloud_frames: int,
    max_gap: int,
    min_overlap: float,
    voxel_size: float,
    cloud_frame: str,
) -> None:
    for name, v, low in (
        ("num_pairs", num_pairs, 0),
        ("cloud_frames", cloud_frames, 1),
        ("max_gap", max_gap, 1),
    ):
        if isinstance(v, bool) or not isinstance(v, int) or v < low:
            raise ValueError(f"{name}: expected an int >= {low}, got {v!r}")
    if not 0.0 <= min_overlap <= 1.0:
        raise ValueError(f"min_overlap: expected a fraction in [0, 1], got {min_overlap}")
    if not voxel_size > 0:
        raise ValueError(f"voxel_size: expected a positive size, got {voxel_size}")
    check_choice(cloud_frame, "cloud_frame", CloudFrame)


def iter_pairs(
    scene: SyntheticScene,
    num_pairs: int,
    *,
    height: int = 120,
    width: int = 160,
    K: torch.Tensor | None = None,
    seed: int = 0,
    cloud_frames: int = 5,
    max_gap: int = 12,
    step: float = 0.05,
    min_overlap: float = 0.5,
    voxel_size: float = 0.025,
    noise: SensorNoise | None = None,
    cloud_frame: str = "camera",
    backend: str = "auto",
    max_tries: int = 40,
    dtype: torch.dtype = torch.float32,
) -> Iterator[Sample]:
    """Image-cloud pairs of one scene, one at a time, as the 2D3D-MATR preprocessing makes them.

    A camera path of ``cloud_frames + 2 max_gap + 6 num_pairs`` frames is laid through the
    room (:func:`camera_trajectory`). For each pair, a window of ``cloud_frames``
    consecutive frames is fused into a cloud (:func:`fuse_depth_frames`, voxel
    ``voxel_size``) and a query frame at most ``max_gap`` frames before or after the
    window (never one of its frames) gives the image and its depth map; the pair is kept if
    its overlap (:func:`image_cloud_overlap` with tolerance ``voxel_size``) is at least
    ``min_overlap``. The overlap is the clean geometry's: that of the cloud fused from the
    clean depth frames against the query's clean depth (without ``noise``, exactly the
    returned values), so the sensor model never changes which pairs are drawn: a noisy set
    holds the pairs of the clean set of the same seed and size. (The noisy cloud's own overlap
    falls with the noise, and more at higher resolution: its points spread into more voxels
    around the surface.) Frames are rendered once and shared between pairs. The sensor's
    errors (``noise``: depth noise, dropped pixels, holes) affect the fused clouds as well as
    the query depth ``depth``, the model's input; ``depth_gt`` is the query frame's clean
    depth, the ground truth.

    Args:
        scene: the scene.
        num_pairs: number of pairs.
        height: image rows ``H`` (tested from 60 to 480).
        width: image columns ``W`` (tested from 80 to 640).
        K: :math:`(3, 3)` intrinsics (default :func:`default_intrinsics`).
        seed: seed of the camera path, the pair choice and the noise.
        cloud_frames: frames fused into each cloud.
        max_gap: largest distance, in frames, between the window and the query frame.
        step: camera travel between frames, in metres.
        min_overlap: the overlap a pair must reach.
        voxel_size: voxel size of the clouds and tolerance of the overlap, in metres.
        noise: optional :class:`SensorNoise`.
        cloud_frame: ``"camera"``: the cloud is expressed in the frame of the first
            camera of its window (a fragment, as 7-Scenes); ``"world"``: in the room's frame.
        backend: one of :data:`RAYCAST_BACKENDS`.
        max_tries: candidate (window, query) draws per pair before giving up.
        dtype: floating dtype of the samples.

    Yields:
        ``num_pairs`` :class:`~diffreg_ops.data.Sample` s (image :math:`(3, H, W)`, depth
        and depth_gt :math:`(1, H, W)` (one tensor when ``noise`` leaves the depth
        alone), points :math:`(N, 3)` in the cloud frame, ``(R, t)`` the cloud-to-camera
        pose), each as soon as it is built.

    Raises:
        ValueError: bad options (when iteration starts).
        RuntimeError: if a pair with the required overlap is not found in ``max_tries``.

    Example:
        >>> from diffreg_ops.data import make_scene
        >>> gen = iter_pairs(make_scene(0), 2, height=30, width=40)
        >>> next(gen).depth.shape
        torch.Size([1, 30, 40])
    """
    check_image_size((height, width), "(height, width)", min_size=2)
    _check_pair_options(num_pairs, cloud_frames, max_gap, min_overlap, voxel_size, cloud_frame)
    if isinstance(max_tries, bool) or not isinstance(max_tries, int) or max_tries < 1:
        raise ValueError(f"max_tries: expected an int >= 1, got {max_tries!r}")
    noise = check_noise(noise)
    raycast_backend(backend)
    f64 = torch.float64
    K64 = default_intrinsics(height, width) if K is None else as_f64(K, "K", (3, 3))
    T = cloud_frames + 2 * max_gap + 6 * max(num_pairs, 1)
    R_all, t_all = camera_trajectory(scene, T, seed=seed, step=step)
    rng = seed_rng(scene.seed, seed, 0xA1)
    depths: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # (sensor, clean) millimetres
    images: dict[int, np.ndarray] = {}
    clouds: dict[tuple[int, bool], torch.Tensor] = {}

    def depths_of(i: int) -> tuple[np.ndarray, np.ndarray]:
        if i not in depths:
            _, sensor, clean = render_arrays(
                scene, K64, R_all[i], t_all[i], height, width, noise, (scene.seed, seed, 2, i),
                backend, color=False,
            )  # fmt: skip
            depths[i] = (sensor, clean)
        return depths[i]

    def image_of(i: int) -> np.ndarray:
        if i not in images:
            image, sensor, clean = render_arrays(
                scene, K64, R_all[i], t_all[i], height, width, noise, (scene.seed, seed, 2, i),
                backend,
            )  # fmt: skip
            depths[i] = (sensor, clean)
            if image is None:  # not reached: colour was asked for
                raise RuntimeError("no image was rendered")
            images[i] = image
        return images[i]

    def cloud(j: int, clean: bool = False) -> torch.Tensor:
        """The cloud fused from frames j .. j + cloud_frames - 1 (their sensor depth, or
        their clean depth), in the world frame."""
        idx = range(j, j + cloud_frames)
        if clean and all(depths_of(i)[0] is depths_of(i)[1] for i in idx):
            clean = False  # no sensor errors: the same cloud
        if (j, clean) not in clouds:
            depth = torch.stack(
                [depth_to_tensor(depths_of(i)[1 if clean else 0], dtype=f64) for i in idx]
            )
            clouds[j, clean] = fuse_depth_frames(
                depth, K64, R_all[j : j + cloud_frames], t_all[j : j + cloud_frames], voxel_size
            )
        return clouds[j, clean]

    used: set[tuple[int, int]] = set()
    for p in range(num_pairs):
        for _ in range(max_tries):
            j = int(rng.integers(0, T - cloud_frames + 1))
            before = np.arange(max(0, j - max_gap), j)
            after = np.arange(j + cloud_frames, min(T, j + cloud_frames + max_gap))
            candidates = np.concatenate([before, after])
            q = int(rng.choice(candidates))
            if (j, q) in used:
                continue
            used.add((j, q))
            world, world_clean = cloud(j), cloud(j, clean=True)
            if cloud_frame == "camera":  # the cloud in the frame of its first camera
                pts = transform_points(world[None], R_all[j][None], t_all[j][None])[0]
                pts_clean = (
                    pts
                    if world_clean is world
                    else transform_points(world_clean[None], R_all[j][None], t_all[j][None])[0]
                )
                R_gt = R_all[q] @ R_all[j].T
                t_gt = t_all[q] - R_gt @ t_all[j]
            else:
                pts, pts_clean, R_gt, t_gt = world, world_clean, R_all[q], t_all[q]
            image = image_of(q)
            depth_mm, clean_mm = depths_of(q)
            out = [
                x.to(dtype) for x in (depth_to_tensor(clean_mm, dtype=f64), pts, K64, R_gt, t_gt)
            ]
            # the overlap of exactly the values returned (the clean depth: the ground truth,
            # and without noise the cloud), so that it can be recomputed
            depth_o, _, K_o, R_o, t_o = (x.to(f64)[None] for x in out)
            pts_o = pts_clean.to(dtype).to(f64)[None]
            overlap = float(image_cloud_overlap(pts_o, depth_o, K_o, R_o, t_o, voxel_size)[0])
            if overlap >= min_overlap and len(pts) > 0:
                depth_gt = out[0]
                if clean_mm is not depth_mm:
                    depth = depth_to_tensor(depth_mm, dtype=f64).to(dtype)
                else:
                    depth = depth_gt
                yield Sample(
                    image=image_to_tensor(image, dtype),
                    depth=depth,
                    points=out[1],
                    K=out[2],
                    R=out[3],
                    t=out[4],
                    overlap=overlap,
                    scene=scene.name,
                    name=f"{scene.name}/frame-{q:06d}/cloud-{j:06d}",
                    depth_gt=depth_gt,
                )
                break
        else:
            raise RuntimeError(
                f"scene {scene.name!r}: found only {p} of {num_pairs} pairs with overlap >= "
                f"{min_overlap} in {max_tries} tries for pair {p}; lower min_overlap or max_gap"
            )


def make_pairs(scene: SyntheticScene, num_pairs: int, **options: Any) -> list[Sample]:
    """Image-cloud pairs of one scene, as a list: ``list(iter_pairs(scene, num_pairs,
    **options))`` (:func:`iter_pairs` says what each option does).

    Args:
        scene: the scene.
        num_pairs: number of pairs.
        **options: the keyword options of :func:`iter_pairs` (``height``, ``width``, ``K``,
            ``seed``, ``cloud_frames``, ``max_gap``, ``step``, ``min_overlap``,
            ``voxel_size``, ``noise``, ``cloud_frame``, ``backend``, ``max_tries``,
            ``dtype``).

    Returns:
        ``num_pairs`` :class:`~diffreg_ops.data.Sample` s with ``points`` in the cloud frame
        and ``(R, t)`` the cloud-to-camera pose.

    Raises:
        TypeError: an unknown option.
        ValueError: bad options.
        RuntimeError: if a pair with the required overlap is not found in ``max_tries``.

    Example:
        >>> from diffreg_ops.data import make_scene
        >>> pairs = make_pairs(make_scene(0), 2, height=30, width=40)
        >>> len(pairs), pairs[0].image.shape, pairs[0].points.shape[1]
        (2, torch.Size([3, 30, 40]), 3)
    """
    return list(iter_pairs(scene, num_pairs, **options))


# The keyword options of make_pairs that SyntheticPairs and SyntheticStream pass through.
PAIR_OPTIONS = (
    "height",
    "width",
    "K",
    "cloud_frames",
    "max_gap",
    "step",
    "min_overlap",
    "voxel_size",
    "noise",
    "cloud_frame",
    "backend",
    "max_tries",
    "dtype",
)


class SyntheticPairs(torch.utils.data.Dataset[Sample]):
    """A map-style dataset of synthetic pairs: ``num_scenes`` scenes x ``pairs_per_scene``.

    Item ``k`` is pair ``k % pairs_per_scene`` of scene ``k // pairs_per_scene``; a scene's
    pairs are generated together on first access (:func:`make_pairs`) and the last scene
    is kept, so sequential access renders each frame once. Scene ``s`` is
    ``make_scene(seed', name=f"synthetic-{s:04d}")`` with ``seed'`` derived from
    ``(seed, s)``. The same arguments give the same items, bit for bit.

    Args:
        num_scenes: number of scenes.
        pairs_per_scene: pairs per scene.
        seed: the dataset's seed.
        **options: keyword options of :func:`make_pairs` (``height``, ``width``,
            ``min_overlap``, ``noise``, ...).

    Raises:
        ValueError: bad counts or options.

    Example:
        >>> ds = SyntheticPairs(2, 1, height=30, width=40)
        >>> len(ds), ds[1].scene
        (2, 'synthetic-0001')
    """

    def __init__(
        self, num_scenes: int, pairs_per_scene: int, seed: int = 0, **options: Any
    ) -> None:
        for name, v in (("num_scenes", num_scenes), ("pairs_per_scene", pairs_per_scene)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name}: expected an int >= 1, got {v!r}")
        unknown = sorted(set(options) - set(PAIR_OPTIONS))
        if unknown:
            raise ValueError(f"options: unknown {unknown}; valid: {list(PAIR_OPTIONS)}")
        self.num_scenes = num_scenes
        self.pairs_per_scene = pairs_per_scene
        self.seed = seed
        self.options = options
        self._cached: tuple[int, list[Sample]] | None = None

    def __len__(self) -> int:
        return self.num_scenes * self.pairs_per_scene

    def scene(self, index: int) -> SyntheticScene:
        """Scene ``index`` of the dataset."""
        return make_scene(scene_seed(self.seed, index), name=f"synthetic-{index:04d}")

    def __getitem__(self, k: int) -> Sample:
        if not -len(self) <= k < len(self):
            raise IndexError(f"index {k} out of range for {len(self)} pairs")
        s, p = divmod(k % len(self), self.pairs_per_scene)
        if self._cached is None or self._cached[0] != s:
            pairs = make_pairs(self.scene(s), self.pairs_per_scene, seed=self.seed, **self.options)
            self._cached = (s, pairs)
        return self._cached[1][p]
