"""Ray casting of the synthetic scenes: RGB-D frames of a pinhole camera.

Frames are rendered by ray casting one ray per pixel centre (:func:`render_rgbd`):
through Intel Embree (the ``embreex`` package) when it is installed, otherwise through
trimesh's own triangle intersector (which needs ``rtree`` and is 100-200x slower); see
:func:`raycast_backend`. The first hit's triangle comes from the backend; the depth is
then computed exactly in float64 as the ray-plane intersection ``z`` of that triangle, so
both backends give the same depth wherever they hit the same triangle. Colour is the
texture times Lambert shading from two ceiling lights (:mod:`~diffreg_ops.data._shading`).
Images are quantised to 8 bits and depth to millimetres, as a sensor and the on-disk layout
(:mod:`diffreg_ops.data.matr`) do, so a sample written and read back is bit for bit the
same. Sensor noise (:class:`SensorNoise`): depth noise growing with the square of the
depth, dropped pixels, holes in blobs, at depth edges and in the projector's shadow
(:mod:`~diffreg_ops.data._sensor`), image noise; the random parts are drawn from streams
seeded by the caller. The renderer also returns the clean depth, the ground
truth that the pairs keep beside the sensor's.

``render_arrays``, ``check_noise`` and ``as_f64`` are not exported: they are the frame
renderer and the checks that the pairs (:mod:`~diffreg_ops.data.synthetic`) share; the
pairs need the raw uint8 / uint16 arrays and noise streams of their own.
"""

from __future__ import annotations

from functools import cache, lru_cache
from typing import TYPE_CHECKING, Literal, NamedTuple, get_args

import numpy as np
import torch

from .._checks import check_choice, check_float, check_image_size, check_shape
from ..camera import pixel_rays
from ._io import depth_to_tensor, image_to_tensor
from ._seeds import seed_rng
from ._sensor import blob_holes, edge_holes, shadow_holes
from ._shading import albedo, shade

if TYPE_CHECKING:
    from .scene import SyntheticScene

__all__ = [
    "RAYCAST_BACKENDS",
    "RGBDFrame",
    "SensorNoise",
    "default_intrinsics",
    "raycast_backend",
    "render_rgbd",
]


RaycastBackend = Literal["auto", "embree", "triangle"]
RAYCAST_BACKENDS = get_args(RaycastBackend)
"""Valid ``backend`` options: ``"embree"`` (embreex), ``"triangle"`` (trimesh's own
intersector, needs rtree), ``"auto"`` (embree when installed, else triangle)."""


class SensorNoise(NamedTuple):
    """The depth sensor's errors, applied to rendered frames (the defaults: a perfect sensor).

    A Kinect-like structured-light sensor (7-Scenes' camera) is modelled in five parts of
    the depth, each off by default. The holes (blobs, edges, shadow) are computed from the
    clean geometry and the blobs drawn from a stream of their own, so switching them on
    leaves the depth noise and the isolated drops as they were
    (:mod:`~diffreg_ops.data._sensor` explains each):

    Attributes:
        depth_std: standard deviation of the axial depth noise at 1 m, in metres; it grows
            as ``depth_std * z**2`` (structured light measures disparity, so its error in
            ``z`` grows with the square of the distance; Kinect v1: about 0.0015-0.0025).
        drop_rate: probability that a pixel's depth is dropped (set to 0, invalid),
            independently for every pixel.
        image_std: standard deviation of additive Gaussian noise on the image in ``[0, 1]``.
        hole_blobs: expected fraction of pixels lost in blob-shaped holes (a smooth random
            field thresholded), in ``[0, 1)``.
        blob_size: the blobs' scale: the standard deviation of the field's Gaussian filter
            as a fraction of the image width (0.03: about 5 px at 160, 19 px at 640).
        edge_holes: pixels lost on each side of a depth edge (0: none; 1: the pixels
            adjacent to the jump).
        edge_jump: relative depth difference of two 4-neighbours that makes an edge
            (``|z1 - z2| > edge_jump * min(z1, z2)``).
        shadow_baseline: distance in metres from the camera to a projector on its right
            (``+x``); pixels the projector cannot see are lost, a band left of every
            foreground object ``fx b (1/z_near - 1/z_far)`` pixels wide (0: no projector
            shadow; Kinect v1's baseline is 0.075).
    """

    depth_std: float = 0.0
    drop_rate: float = 0.0
    image_std: float = 0.0
    hole_blobs: float = 0.0
    blob_size: float = 0.03
    edge_holes: int = 0
    edge_jump: float = 0.05
    shadow_baseline: float = 0.0

    @property
    def changes_depth(self) -> bool:
        """Whether the sensor's depth differs from the clean depth (some depth error is on)."""
        return (
            self.depth_std > 0
            or self.drop_rate > 0
            or self.hole_blobs > 0
            or self.edge_holes > 0
            or self.shadow_baseline > 0
        )


class RGBDFrame(NamedTuple):
    """A rendered frame.

    Attributes:
        image: :math:`(3, H, W)` RGB in ``[0, 1]`` (multiples of 1/255).
        depth: :math:`(1, H, W)` depth ``z`` in metres (multiples of 1 mm), 0 where invalid.
    """

    image: torch.Tensor
    depth: torch.Tensor


# Depth below this (metres) is treated as no return, as a sensor's near limit.
_MIN_DEPTH = 0.05


@cache
def _has_module(name: str) -> bool:
    import importlib.util

    return importlib.util.find_spec(name) is not None


def raycast_backend(backend: str = "auto") -> str:
    """Resolve a ray-casting backend option to the one that will run.

    Args:
        backend: one of :data:`RAYCAST_BACKENDS`.

    Returns:
        ``"embree"`` or ``"triangle"``.

    Raises:
        ValueError: unknown option.
        ImportError: the backend's package is not installed.

    Example:
        >>> raycast_backend("auto") in ("embree", "triangle")
        True
    """
    check_choice(backend, "backend", RaycastBackend)
    if backend == "auto":
        backend = "embree" if _has_module("embreex") else "triangle"
    if backend == "embree" and not _has_module("embreex"):
        raise ImportError(
            "backend='embree' needs the embreex package (pip install embreex); "
            "backend='triangle' works without it, about 20x slower"
        )
    if backend == "triangle" and not _has_module("rtree"):
        raise ImportError("backend='triangle' (trimesh's ray intersector) needs rtree")
    return backend


def default_intrinsics(height: int, width: int, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """7-Scenes-like pinhole intrinsics for an image of ``height x width`` pixels.

    ``fx = 585 W / 640``, ``fy = 585 H / 480`` (the Kinect depth camera of 7-Scenes at
    640x480), principal point at the image centre ``((W - 1) / 2, (H - 1) / 2)``.

    Args:
        height: image rows ``H``.
        width: image columns ``W``.
        dtype: floating dtype of the result.

    Returns:
        :math:`(3, 3)` intrinsics.

    Raises:
        ValueError: if a size is not a positive int.

    Example:
        >>> default_intrinsics(480, 640)[0].tolist()
        [585.0, 0.0, 319.5]
    """
    check_image_size((height, width), "(height, width)", min_size=2)
    return torch.tensor(
        [
            [585.0 * width / 640.0, 0.0, (width - 1) / 2.0],
            [0.0, 585.0 * height / 480.0, (height - 1) / 2.0],
            [0.0, 0.0, 1.0],
        ],
        dtype=dtype,
    )


def check_noise(noise: SensorNoise | None) -> SensorNoise:
    """``noise`` checked (``None``: a perfect sensor); ValueError naming the bad field as
    ``noise.<field>``."""
    if noise is None:
        return SensorNoise()
    if not isinstance(noise, SensorNoise):
        raise ValueError(f"noise: expected a SensorNoise or None, got {type(noise).__name__}")
    for field in ("depth_std", "image_std", "shadow_baseline"):
        if not getattr(noise, field) >= 0.0:
            raise ValueError(f"noise.{field}: expected >= 0, got {getattr(noise, field)}")
    for field in ("drop_rate", "hole_blobs"):
        if not 0.0 <= getattr(noise, field) < 1.0:
            raise ValueError(
                f"noise.{field}: expected a value in [0, 1), got {getattr(noise, field)}"
            )
    for field in ("blob_size", "edge_jump"):
        if not getattr(noise, field) > 0.0:
            raise ValueError(f"noise.{field}: expected > 0, got {getattr(noise, field)}")
    e = noise.edge_holes
    if isinstance(e, bool) or not isinstance(e, int | np.integer) or e < 0:
        raise ValueError(f"noise.edge_holes: expected an int >= 0, got {e!r}")
    return noise


def as_f64(x: torch.Tensor, name: str, shape: tuple[int, ...]) -> torch.Tensor:
    """``x`` checked against ``shape`` and floating point, as a float64 CPU tensor."""
    check_shape(x, name, shape)
    check_float(x, name)
    return x.detach().cpu().to(torch.float64)


@lru_cache(maxsize=8)
def _camera_rays(K: tuple[float, ...], height: int, width: int) -> np.ndarray:
    """Camera-frame rays ``K^-1 (u, v, 1)`` through every pixel centre, row-major (N, 3)."""
    v, u = torch.meshgrid(
        torch.arange(height, dtype=torch.float64),
        torch.arange(width, dtype=torch.float64),
        indexing="ij",
    )
    uv = torch.stack([u, v], -1).reshape(-1, 2)
    Kt = torch.tensor(K, dtype=torch.float64).reshape(3, 3)
    rays = pixel_rays(uv[None], Kt)[0].numpy()
    rays.setflags(write=False)
    return rays


def render_arrays(
    scene: SyntheticScene,
    K: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    height: int,
    width: int,
    noise: SensorNoise,
    noise_seed: tuple[int, ...],
    backend: str,
    color: bool = True,
) -> tuple[np.ndarray | None, np.ndarray, np.ndarray]:
    """Render one frame: (H, W, 3) uint8 image (None without ``color``), (H, W) uint16
    sensor depth and (H, W) uint16 clean depth, in millimetres (the clean depth is the
    sensor depth's very array when ``noise`` leaves the depth alone). The depths do not
    depend on ``color`` (separate noise streams)."""
    rays_cam = _camera_rays(tuple(K.reshape(-1).tolist()), height, width)  # (N, 3), z = 1
    Rn, tn = R.numpy(), t.numpy()
    d = rays_cam @ Rn  # world directions R^T d_cam, unnormalised
    c = -(Rn.T @ tn)  # camera centre in the world
    N = d.shape[0]
    origins = np.ascontiguousarray(np.broadcast_to(c, (N, 3)))
    face = np.asarray(scene.intersector(backend).intersects_first(origins, d), dtype=np.int64)
    f = np.maximum(face, 0)
    n = scene.face_normals[f]
    denom = np.einsum("ij,ij->i", n, d)
    num = np.einsum("ij,ij->i", n, scene.face_origins[f] - c)
    ok = (face >= 0) & (np.abs(denom) > 1e-12)
    # d has z = 1 in the camera frame, so the ray parameter of the hit is its depth z
    depth = np.divide(num, denom, out=np.zeros(N), where=ok)
    good = ok & (depth > _MIN_DEPTH)
    depth[~good] = 0.0
    hit_depth = depth  # noise-free, for the colour and the clean depth

    depth_rng = seed_rng(*noise_seed, 0)
    if noise.depth_std > 0:
        z_noise = noise.depth_std * depth**2 * depth_rng.normal(size=N)
        depth = np.where(depth > 0, depth + z_noise, 0.0)
        depth = np.where(depth > _MIN_DEPTH, depth, 0.0)
    if noise.drop_rate > 0:
        depth = np.where(depth_rng.random(N) < noise.drop_rate, 0.0, depth)
    if noise.hole_blobs > 0 or noise.edge_holes > 0 or noise.shadow_baseline > 0:
        clean = hit_depth.reshape(height, width)
        sigma = noise.blob_size * width
        holes = blob_holes(clean.shape, noise.hole_blobs, sigma, seed_rng(*noise_seed, 2))
        holes |= edge_holes(clean, noise.edge_holes, noise.edge_jump)
        holes |= shadow_holes(clean, float(K[0, 0]), noise.shadow_baseline)
        depth = np.where(holes.reshape(-1), 0.0, depth)
    depth_mm = _to_mm(depth, height, width)
    clean_mm = _to_mm(hit_depth, height, width) if noise.changes_depth else depth_mm
    if not color:
        return None, depth_mm, clean_mm

    rgb = np.zeros((N, 3))
    if good.all():
        p = c + hit_depth[:, None] * d
        rgb = albedo(scene, p, face) * shade(scene, p, n)[:, None]
    elif good.any():
        idx = np.flatnonzero(good)
        p = c + hit_depth[idx, None] * d[idx]
        rgb[idx] = albedo(scene, p, face[idx]) * shade(scene, p, n[idx])[:, None]
    if noise.image_std > 0:
        rgb = rgb + noise.image_std * seed_rng(*noise_seed, 1).normal(size=rgb.shape)
    image = np.round(np.clip(rgb, 0.0, 1.0) * 255.0).astype(np.uint8).reshape(height, width, 3)
    return image, depth_mm, clean_mm


def _to_mm(depth: np.ndarray, height: int, width: int) -> np.ndarray:
    """(N,) depth in metres as the (H, W) uint16 millimetres a sensor and the files hold."""
    return np.clip(np.round(depth * 1000.0), 0, 65535).astype(np.uint16).reshape(height, width)


def render_rgbd(
    scene: SyntheticScene,
    K: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    height: int,
    width: int,
    *,
    noise: SensorNoise | None = None,
    noise_seed: int = 0,
    backend: str = "auto",
    dtype: torch.dtype = torch.float32,
) -> RGBDFrame:
    """Ray-cast an RGB image and a metric depth map of a scene.

    One ray per pixel centre ``(u, v)`` (integer coordinates, the library's pixel
    convention) through ``K``; ``depth`` is the camera-frame ``z`` of the first hit.

    Args:
        scene: the scene, from :func:`~diffreg_ops.data.make_scene`.
        K: :math:`(3, 3)` intrinsics.
        R: :math:`(3, 3)` camera-from-world rotation.
        t: :math:`(3,)` camera-from-world translation.
        height: image rows ``H``.
        width: image columns ``W``.
        noise: optional :class:`SensorNoise`.
        noise_seed: seed of the noise (the same seed gives the same noise).
        backend: one of :data:`RAYCAST_BACKENDS`.
        dtype: floating dtype of the returned tensors.

    Returns:
        An :class:`RGBDFrame` with ``image`` :math:`(3, H, W)` and ``depth``
        :math:`(1, H, W)` (on the CPU).

    Raises:
        ShapeError: wrong shapes of ``K``, ``R``, ``t``.
        ValueError: bad sizes, noise or backend option.
        ImportError: the backend's package is missing.

    Example:
        >>> from diffreg_ops.data import camera_trajectory, make_scene
        >>> scene = make_scene(0)
        >>> R, t = camera_trajectory(scene, 1)
        >>> frame = render_rgbd(scene, default_intrinsics(30, 40), R[0], t[0], 30, 40)
        >>> frame.image.shape, frame.depth.shape
        (torch.Size([3, 30, 40]), torch.Size([1, 30, 40]))
    """
    check_image_size((height, width), "(height, width)", min_size=2)
    noise = check_noise(noise)
    raycast_backend(backend)
    K64, R64, t64 = as_f64(K, "K", (3, 3)), as_f64(R, "R", (3, 3)), as_f64(t, "t", (3,))
    image, depth_mm, _ = render_arrays(
        scene, K64, R64, t64, int(height), int(width), noise, (scene.seed, noise_seed, 1), backend
    )
    if image is None:  # not reached: colour was asked for
        raise RuntimeError("render_rgbd: no image was rendered")
    return RGBDFrame(image_to_tensor(image, dtype), depth_to_tensor(depth_mm, dtype=dtype))
