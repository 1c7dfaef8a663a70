"""Deterministic synthetic indoor scenes: RGB-D frames, fused clouds and image-cloud pairs.

A scene (:func:`make_scene`) is a room (floor, four walls, ceiling) furnished with
cabinets, shelves holding books, tables, cylinders (bins, lamps, pillars) and pictures,
built as one :class:`trimesh.Trimesh`. Every surface carries a procedural colour texture
(checkers, stripes or value noise, with a fine grain on top) that is a function of the
world position, so all views of a scene agree, images have texture and depth has edges.

Frames are rendered by ray casting one ray per pixel centre (:func:`render_rgbd`):
through Intel Embree (the ``embreex`` package) when it is installed, otherwise through
trimesh's own triangle intersector (which needs ``rtree`` and is 100-200x slower). The
first hit's triangle comes from the backend; the depth is then computed exactly in float64
as the ray-plane intersection ``z`` of that triangle, so both backends give the same depth
wherever they hit the same triangle. Colour is the texture times Lambert shading from two
ceiling lights. Images are quantised to 8 bits and depth to millimetres, as a sensor and
the on-disk layout (:mod:`diffreg_ops.data.matr`) do, so a sample written and read back is
bit for bit the same.

Pairs (:func:`make_pairs`, :class:`SyntheticPairs`) follow the 7-Scenes / RGB-D Scenes V2
preprocessing of 2D3D-MATR: the camera moves along a smooth hand-held-like path inside the
room; a cloud is fused from ``cloud_frames`` consecutive depth frames and voxel-downsampled
(2.5 cm); the image is another frame of the same path, at most ``max_gap`` frames away; a
pair is kept only if the fraction of cloud points the image's depth map sees
(:func:`image_cloud_overlap`) is at least ``min_overlap`` (50 %). Sensor noise
(:class:`SensorNoise`): depth noise growing with the square of the depth, dropped pixels,
image noise.

Everything is a pure function of the seeds: the same seeds give the same pairs, bit for bit.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator
from functools import cache, lru_cache
from typing import Any, Literal, NamedTuple, get_args

import numpy as np
import torch

from .._checks import check_bool_mask, check_choice, check_float, check_image_size, check_shape
from ..camera import backproject_pixels, pixel_rays, project_points, transform_points
from ._io import depth_to_tensor, image_to_tensor
from .sample import Sample

__all__ = [
    "RAYCAST_BACKENDS",
    "RGBDFrame",
    "SensorNoise",
    "SyntheticPairs",
    "SyntheticScene",
    "camera_trajectory",
    "cloud_visibility",
    "default_intrinsics",
    "fuse_depth_frames",
    "image_cloud_overlap",
    "iter_pairs",
    "make_pairs",
    "make_scene",
    "raycast_backend",
    "render_rgbd",
    "voxel_downsample",
]

RaycastBackend = Literal["auto", "embree", "triangle"]
RAYCAST_BACKENDS = get_args(RaycastBackend)
"""Valid ``backend`` options: ``"embree"`` (embreex), ``"triangle"`` (trimesh's own
intersector, needs rtree), ``"auto"`` (embree when installed, else triangle)."""

CloudFrame = Literal["camera", "world"]

# Material kinds of the procedural textures.
_CHECKER, _STRIPES, _NOISE = 0, 1, 2
# Depth below this (metres) is treated as no return, as a sensor's near limit.
_MIN_DEPTH = 0.05
# Texture lookups are made this far behind the surface, so that a face lying exactly on a
# lattice plane of a checker does not flip between cells from one ray to the next.
_TEXTURE_INSET = 1e-4


class SensorNoise(NamedTuple):
    """Sensor noise applied to rendered frames (all zero: a perfect sensor).

    Attributes:
        depth_std: standard deviation of the depth noise at 1 m, in metres; it grows as
            ``depth_std * z**2`` (the axial noise of structured-light sensors).
        drop_rate: probability that a pixel's depth is dropped (set to 0, invalid).
        image_std: standard deviation of additive Gaussian noise on the image in ``[0, 1]``.
    """

    depth_std: float = 0.0
    drop_rate: float = 0.0
    image_std: float = 0.0


class RGBDFrame(NamedTuple):
    """A rendered frame.

    Attributes:
        image: :math:`(3, H, W)` RGB in ``[0, 1]`` (multiples of 1/255).
        depth: :math:`(1, H, W)` depth ``z`` in metres (multiples of 1 mm), 0 where invalid.
    """

    image: torch.Tensor
    depth: torch.Tensor


class _Materials(NamedTuple):
    kind: np.ndarray  # (M,) int
    color_a: np.ndarray  # (M, 3)
    color_b: np.ndarray  # (M, 3)
    scale: np.ndarray  # (M,) metres per texture cell
    direction: np.ndarray  # (M, 3) stripe direction
    offset: np.ndarray  # (M, 3) lattice offset
    grain: np.ndarray  # (M,) strength of the fine grain


class SyntheticScene:
    """A furnished room: its mesh, per-face materials, lights and the free camera region.

    Build it with :func:`make_scene`. Attributes are read-only by convention.

    Attributes:
        name: the scene's name.
        seed: the seed it was built from.
        mesh: the :class:`trimesh.Trimesh` of the whole room.
        room_size: :math:`(3,)` the room's extent ``(x, y, z)`` in metres; the room spans
            ``[0, room_size]``.
        free_region: :math:`(2, 3)` min and max corner of the box where cameras may be.
        lights: :math:`(L, 3)` point-light positions.
    """

    def __init__(
        self,
        name: str,
        seed: int,
        mesh: Any,
        face_material: np.ndarray,
        materials: _Materials,
        room_size: np.ndarray,
        free_region: np.ndarray,
        lights: np.ndarray,
    ) -> None:
        self.name = name
        self.seed = seed
        self.mesh = mesh
        self.face_material = face_material
        self.materials = materials
        self.room_size = room_size
        self.free_region = free_region
        self.lights = lights
        self.face_normals = np.asarray(mesh.face_normals, dtype=np.float64)
        self.face_origins = np.asarray(mesh.triangles[:, 0], dtype=np.float64)
        self._intersectors: dict[str, Any] = {}

    def __repr__(self) -> str:
        return (
            f"SyntheticScene(name={self.name!r}, seed={self.seed}, "
            f"faces={len(self.mesh.faces)}, room_size={self.room_size.round(2).tolist()})"
        )

    def intersector(self, backend: str = "auto") -> Any:
        """The trimesh ray intersector for ``backend`` (built once per scene)."""
        name = raycast_backend(backend)
        if name not in self._intersectors:
            if name == "embree":
                from trimesh.ray import ray_pyembree as module
            else:
                from trimesh.ray import ray_triangle as module  # type: ignore[no-redef]
            self._intersectors[name] = module.RayMeshIntersector(self.mesh)
        return self._intersectors[name]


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


def _seed_rng(*keys: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(k) & 0xFFFFFFFF for k in keys]))


# --------------------------------------------------------------------------- scene building


class _Builder:
    """Accumulates primitives with their materials."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.meshes: list[Any] = []
        self.face_material: list[np.ndarray] = []
        self.mats: list[tuple[int, np.ndarray, np.ndarray, float, np.ndarray, np.ndarray, float]]
        self.mats = []
        self.boxes: list[np.ndarray] = []  # (2, 3) AABBs of placed furniture

    def material(
        self,
        kind: int | None = None,
        color: np.ndarray | None = None,
        scale: float | None = None,
        contrast: float | None = None,
        grain: float | None = None,
    ) -> int:
        rng = self.rng
        k = int(rng.integers(0, 3)) if kind is None else kind
        a = rng.uniform(0.15, 0.95, 3) if color is None else np.asarray(color, dtype=np.float64)
        c = rng.uniform(0.35, 0.8) if contrast is None else contrast
        if rng.random() < 0.5:
            b = a * (1.0 - c)  # darker shade of the same hue
        else:
            b = np.clip(a * (1.0 - c) + c * rng.uniform(0.1, 0.95, 3), 0.0, 1.0)  # 2nd colour
        s = float(rng.uniform(0.06, 0.4)) if scale is None else scale
        d = rng.normal(size=3)
        if rng.random() < 0.7:  # mostly horizontal or vertical stripes
            d = np.eye(3)[int(rng.integers(0, 3))] + 0.15 * d
        d = d / np.linalg.norm(d)
        off = rng.uniform(0.0, 10.0, 3)
        g = float(rng.uniform(0.05, 0.2)) if grain is None else grain
        self.mats.append((k, a, b, s, d, off, g))
        return len(self.mats) - 1

    def add(self, mesh: Any, material: int) -> None:
        self.meshes.append(mesh)
        self.face_material.append(np.full(len(mesh.faces), material, dtype=np.int64))

    def box(self, lo: np.ndarray, hi: np.ndarray, material: int) -> None:
        import trimesh

        self.add(trimesh.creation.box(bounds=np.stack([lo, hi])), material)

    def cylinder(self, center_xy: np.ndarray, radius: float, z0: float, z1: float, m: int) -> None:
        import trimesh

        T = np.eye(4)
        T[:3, 3] = [center_xy[0], center_xy[1], 0.5 * (z0 + z1)]
        self.add(
            trimesh.creation.cylinder(radius=radius, height=z1 - z0, sections=24, transform=T), m
        )

    def free(self, lo: np.ndarray, hi: np.ndarray, gap: float = 0.05) -> bool:
        for b in self.boxes:
            if np.all(lo < b[1] + gap) and np.all(hi > b[0] - gap):
                return False
        return True


def _wall_frame(wall: int, room: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Origin on the wall, along-wall axis, into-room axis (all in the floor plane), length."""
    W, D = room[0], room[1]
    if wall == 0:
        return np.array([0.0, 0.0, 0.0]), np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), W
    if wall == 1:
        return np.array([W, D, 0.0]), np.array([-1.0, 0, 0]), np.array([0, -1.0, 0]), W
    if wall == 2:
        return np.array([0.0, D, 0.0]), np.array([0, -1.0, 0]), np.array([1.0, 0, 0]), D
    return np.array([W, 0.0, 0.0]), np.array([0, 1.0, 0]), np.array([-1.0, 0, 0]), D


def _local_box(
    origin: np.ndarray,
    along: np.ndarray,
    inward: np.ndarray,
    s: tuple[float, float],
    d: tuple[float, float],
    z: tuple[float, float],
) -> tuple[np.ndarray, np.ndarray]:
    """AABB of a box given in wall coordinates (along-wall s, into-room d, height z)."""
    corners = [
        origin + along * si + inward * di + np.array([0.0, 0.0, zi])
        for si in s
        for di in d
        for zi in z
    ]
    c = np.stack(corners)
    return c.min(0), c.max(0)


def _add_cabinet(b: _Builder, wall: int, room: np.ndarray) -> bool:
    rng = b.rng
    o, al, inw, length = _wall_frame(wall, room)
    w, dep, h = rng.uniform(0.5, 1.5), rng.uniform(0.3, 0.65), rng.uniform(0.5, 2.1)
    if length < w + 0.3:
        return False
    s0 = rng.uniform(0.1, length - w - 0.1)
    lo, hi = _local_box(o, al, inw, (s0, s0 + w), (0.03, 0.03 + dep), (0.0, h))
    if not b.free(lo, hi):
        return False
    b.box(lo, hi, b.material())
    # a drawer/door line or a top slab with another texture gives more edges
    top_lo, top_hi = _local_box(
        o, al, inw, (s0 - 0.02, s0 + w + 0.02), (0.03, 0.05 + dep), (h, h + 0.03)
    )
    b.box(top_lo, top_hi, b.material())
    b.boxes.append(np.stack([np.minimum(lo, top_lo), np.maximum(hi, top_hi)]))
    return True


def _add_shelf(b: _Builder, wall: int, room: np.ndarray) -> bool:
    rng = b.rng
    o, al, inw, length = _wall_frame(wall, room)
    w, dep, h = rng.uniform(0.6, 1.4), rng.uniform(0.25, 0.4), rng.uniform(1.0, 2.2)
    if length < w + 0.3:
        return False
    s0 = rng.uniform(0.1, length - w - 0.1)
    d0, d1 = 0.03, 0.03 + dep
    lo, hi = _local_box(o, al, inw, (s0, s0 + w), (d0, d1), (0.0, h))
    if not b.free(lo, hi):
        return False
    wood = b.material(kind=_STRIPES, scale=float(rng.uniform(0.02, 0.06)), contrast=0.3)
    th = 0.025
    for s_a, s_b in ((s0, s0 + th), (s0 + w - th, s0 + w)):  # side panels
        b.box(*_local_box(o, al, inw, (s_a, s_b), (d0, d1), (0.0, h)), wood)
    b.box(*_local_box(o, al, inw, (s0 + th, s0 + w - th), (d0, d0 + 0.01), (0.0, h)), b.material())
    n_planks = int(rng.integers(3, 6))
    levels = np.linspace(0.0, h - th, n_planks)
    for z in levels:
        b.box(*_local_box(o, al, inw, (s0 + th, s0 + w - th), (d0, d1), (z, z + th)), wood)
    for z, z1 in itertools.pairwise(levels):  # books on every plank but the top
        s = s0 + th + 0.01
        while s < s0 + w - th - 0.06 and rng.random() < 0.9:
            bw = rng.uniform(0.02, 0.06)
            bh = min(rng.uniform(0.5, 0.95) * (z1 - z - th), z1 - z - th - 0.01)
            bd = rng.uniform(0.6, 0.95) * dep
            book = b.material(kind=int(rng.choice([_NOISE, _STRIPES])), contrast=0.25)
            b.box(
                *_local_box(o, al, inw, (s, s + bw), (d1 - bd, d1 - 0.005), (z + th, z + th + bh)),
                book,
            )
            s += bw + rng.uniform(0.0, 0.03)
    b.boxes.append(np.stack([lo, hi]))
    return True


def _add_wall_cylinder(b: _Builder, wall: int, room: np.ndarray) -> bool:
    rng = b.rng
    o, al, inw, length = _wall_frame(wall, room)
    r, h = rng.uniform(0.08, 0.3), rng.uniform(0.3, 2.3)
    s = rng.uniform(r + 0.1, length - r - 0.1)
    c = o + al * s + inw * (0.05 + r)
    lo = np.array([c[0] - r, c[1] - r, 0.0])
    hi = np.array([c[0] + r, c[1] + r, h])
    if not b.free(lo, hi):
        return False
    b.cylinder(c[:2], r, 0.0, h, b.material())
    if rng.random() < 0.5:  # a lamp shade / lid
        b.cylinder(c[:2], r * 1.4, h, h + 0.05, b.material())
        hi = hi + np.array([0.4 * r, 0.4 * r, 0.05])
        lo = lo - np.array([0.4 * r, 0.4 * r, 0.0])
    b.boxes.append(np.stack([lo, hi]))
    return True


def _add_table(b: _Builder, room: np.ndarray) -> bool:
    rng = b.rng
    w, dep, h = rng.uniform(0.8, 1.6), rng.uniform(0.6, 1.0), rng.uniform(0.65, 0.85)
    cx, cy = (
        rng.uniform(0.5 + w / 2, room[0] - 0.5 - w / 2),
        rng.uniform(0.5 + dep / 2, room[1] - 0.5 - dep / 2),
    )
    lo = np.array([cx - w / 2, cy - dep / 2, 0.0])
    hi = np.array([cx + w / 2, cy + dep / 2, h])
    if not b.free(lo, hi):
        return False
    top = b.material()
    legs = b.material(kind=_NOISE, contrast=0.2)
    b.box(np.array([lo[0], lo[1], h - 0.04]), hi, top)
    leg = 0.05
    for x in (lo[0] + 0.03, hi[0] - 0.03 - leg):
        for y in (lo[1] + 0.03, hi[1] - 0.03 - leg):
            b.box(np.array([x, y, 0.0]), np.array([x + leg, y + leg, h - 0.04]), legs)
    n_items = int(rng.integers(0, 4))
    for _ in range(n_items):  # boxes and cans on the table
        sx, sy, sz = rng.uniform(0.08, 0.3), rng.uniform(0.08, 0.3), rng.uniform(0.05, 0.25)
        x, y = (
            rng.uniform(lo[0] + 0.05, hi[0] - 0.05 - sx),
            rng.uniform(lo[1] + 0.05, hi[1] - 0.05 - sy),
        )
        if rng.random() < 0.5:
            b.box(np.array([x, y, h]), np.array([x + sx, y + sy, h + sz]), b.material())
        else:
            b.cylinder(np.array([x + sx / 2, y + sy / 2]), min(sx, sy) / 2, h, h + sz, b.material())
    b.boxes.append(np.stack([lo, hi + np.array([0.0, 0.0, 0.3])]))
    return True


def _add_low_box(b: _Builder, room: np.ndarray) -> bool:
    rng = b.rng
    sx, sy, sz = rng.uniform(0.3, 0.9), rng.uniform(0.3, 0.9), rng.uniform(0.2, 0.8)
    x, y = rng.uniform(0.3, room[0] - 0.3 - sx), rng.uniform(0.3, room[1] - 0.3 - sy)
    lo, hi = np.array([x, y, 0.0]), np.array([x + sx, y + sy, sz])
    if not b.free(lo, hi):
        return False
    b.box(lo, hi, b.material())
    b.boxes.append(np.stack([lo, hi]))
    return True


def _add_picture(b: _Builder, wall: int, room: np.ndarray) -> bool:
    rng = b.rng
    o, al, inw, length = _wall_frame(wall, room)
    w, h = rng.uniform(0.4, 1.2), rng.uniform(0.3, 0.9)
    if length < w + 0.3:
        return False
    s0 = rng.uniform(0.1, length - w - 0.1)
    z0 = rng.uniform(0.9, max(room[2] - h - 0.2, 0.95))
    mat = b.material(
        kind=int(rng.choice([_CHECKER, _STRIPES])), contrast=float(rng.uniform(0.5, 0.9))
    )
    b.box(*_local_box(o, al, inw, (s0, s0 + w), (0.0, 0.02), (z0, z0 + h)), mat)
    return True


def make_scene(seed: int = 0, name: str | None = None) -> SyntheticScene:
    """Build a furnished room, deterministically from ``seed``.

    The room is 4-7 m by 3.5-6 m by 2.5-3 m; along the walls stand cabinets, shelves with
    books and cylinders, pictures hang on the walls, and tables (with items on them) and
    low boxes stand in the room. Every surface has its own procedural texture.

    Args:
        seed: the scene's seed (any int).
        name: the scene's name (default ``"synthetic-<seed>"``).

    Returns:
        A :class:`SyntheticScene`.

    Raises:
        ValueError: if ``seed`` is not an int.

    Example:
        >>> scene = make_scene(3)
        >>> scene.name, scene.mesh.faces.shape[1]
        ('synthetic-3', 3)
    """
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer):
        raise ValueError(f"seed: expected an int, got {type(seed).__name__}")
    import trimesh

    rng = _seed_rng(int(seed), 0x5CE7E)
    b = _Builder(rng)
    room = np.array([rng.uniform(4.0, 7.0), rng.uniform(3.5, 6.0), rng.uniform(2.5, 3.0)])
    W, D, H = room
    th = 0.1
    floor_kind = int(rng.choice([_CHECKER, _STRIPES, _NOISE]))
    floor = b.material(kind=floor_kind, scale=float(rng.uniform(0.2, 0.6)), contrast=0.4)
    wall_mats = [
        b.material(
            kind=int(rng.choice([_NOISE, _STRIPES, _NOISE])),
            contrast=0.2,
            scale=float(rng.uniform(0.1, 0.5)),
        )
        for _ in range(2)
    ]
    ceiling = b.material(kind=_NOISE, color=rng.uniform(0.75, 0.95) * np.ones(3), contrast=0.1)
    b.box(np.array([-th, -th, -th]), np.array([W + th, D + th, 0.0]), floor)
    b.box(np.array([-th, -th, H]), np.array([W + th, D + th, H + th]), ceiling)
    b.box(np.array([-th, -th, 0.0]), np.array([W + th, 0.0, H]), wall_mats[0])
    b.box(np.array([-th, D, 0.0]), np.array([W + th, D + th, H]), wall_mats[0])
    b.box(np.array([-th, 0.0, 0.0]), np.array([0.0, D, H]), wall_mats[1])
    b.box(np.array([W, 0.0, 0.0]), np.array([W + th, D, H]), wall_mats[1])

    placers = (_add_cabinet, _add_shelf, _add_wall_cylinder)
    n_wall = int(rng.integers(4, 9))
    for _ in range(n_wall):
        for _attempt in range(10):
            kind = int(rng.integers(0, len(placers)))
            if placers[kind](b, int(rng.integers(0, 4)), room):
                break
    for _ in range(int(rng.integers(1, 3))):
        for _attempt in range(10):
            if _add_table(b, room):
                break
    for _ in range(int(rng.integers(0, 3))):
        for _attempt in range(10):
            if _add_low_box(b, room):
                break
    for _ in range(int(rng.integers(2, 5))):
        _add_picture(b, int(rng.integers(0, 4)), room)

    mesh = trimesh.util.concatenate(b.meshes)
    k, a, bb, s, d, off, g = zip(*b.mats, strict=True)
    materials = _Materials(
        kind=np.array(k, dtype=np.int64),
        color_a=np.stack(a),
        color_b=np.stack(bb),
        scale=np.array(s, dtype=np.float64),
        direction=np.stack(d),
        offset=np.stack(off),
        grain=np.array(g, dtype=np.float64),
    )
    margin = 1.2
    free_region = np.array([[margin, margin, 1.2], [W - margin, D - margin, min(1.7, H - 0.5)]])
    lights = np.array(
        [[rng.uniform(0.25, 0.75) * W, rng.uniform(0.25, 0.75) * D, H - 0.2] for _ in range(2)]
    )
    return SyntheticScene(
        name=name if name is not None else f"synthetic-{seed}",
        seed=int(seed),
        mesh=mesh,
        face_material=np.concatenate(b.face_material),
        materials=materials,
        room_size=room,
        free_region=free_region,
        lights=lights,
    )


# --------------------------------------------------------------------------- textures


_NOISE_BITS = 7  # a 128^3 lattice of random values, wrapped around


@cache
def _noise_table() -> np.ndarray:
    n = 1 << _NOISE_BITS
    return np.random.default_rng(0x7E57).random(n**3)


def _value_noise(q: np.ndarray, salt: np.ndarray) -> np.ndarray:
    """Smooth 3-D value noise in [0, 1] at points q (N, 3) (lattice spacing 1).

    Trilinear interpolation (with smoothstep weights) of random values on the integer
    lattice; ``salt`` (N,) shifts the lattice per material so that surfaces differ.
    """
    table = _noise_table()
    mask = (1 << _NOISE_BITS) - 1
    i = np.floor(q)
    f = q - i
    w = f * f * (3.0 - 2.0 * f)
    i = i.astype(np.int64)
    salt = salt.astype(np.int64)
    ix = [(i[:, 0] + 37 * salt + dx) & mask for dx in (0, 1)]
    iy = [(i[:, 1] + 59 * salt + dy) & mask for dy in (0, 1)]
    iz = [(i[:, 2] + 83 * salt + dz) & mask for dz in (0, 1)]
    out = np.zeros(len(q))
    for dx in (0, 1):
        wx = w[:, 0] if dx else 1.0 - w[:, 0]
        for dy in (0, 1):
            wxy = wx * (w[:, 1] if dy else 1.0 - w[:, 1])
            base = (ix[dx] << _NOISE_BITS | iy[dy]) << _NOISE_BITS
            for dz in (0, 1):
                wz = w[:, 2] if dz else 1.0 - w[:, 2]
                out += wxy * wz * table[base | iz[dz]]
    return out


def _fbm(q: np.ndarray, salt: np.ndarray, octaves: int = 3) -> np.ndarray:
    total, amp, norm = np.zeros(len(q)), 1.0, 0.0
    for o in range(octaves):
        total += amp * _value_noise(q * (2.0**o), salt + o)
        norm += amp
        amp *= 0.5
    return total / norm


def _albedo(scene: SyntheticScene, p: np.ndarray, face: np.ndarray) -> np.ndarray:
    """Texture colour (N, 3) at surface points p (N, 3) on faces ``face`` (N,)."""
    mats = scene.materials
    m = scene.face_material[face]
    q = (p - _TEXTURE_INSET * scene.face_normals[face] + mats.offset[m]) / mats.scale[m][:, None]
    kind = mats.kind[m]
    w = np.zeros(len(p))
    sel = kind == _CHECKER
    if sel.any():
        w[sel] = np.floor(q[sel]).sum(1) % 2.0
    sel = kind == _STRIPES
    if sel.any():
        phase = np.sin(2.0 * math.pi * (q[sel] * mats.direction[m[sel]]).sum(1))
        w[sel] = np.clip(0.5 + 1.5 * phase, 0.0, 1.0)
    sel = kind == _NOISE
    if sel.any():
        w[sel] = np.clip(1.6 * (_fbm(q[sel], m[sel]) - 0.5) + 0.5, 0.0, 1.0)
    color = mats.color_a[m] * (1.0 - w[:, None]) + mats.color_b[m] * w[:, None]
    grain = _value_noise(p * 40.0 + 0.37, m + 1000)  # fine 2.5 cm grain on every surface
    return color * (1.0 - mats.grain[m] + 2.0 * mats.grain[m] * grain)[:, None]


def _shade(scene: SyntheticScene, p: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Two-sided Lambert shading (N,) from the scene's point lights, with ambient light."""
    total = np.zeros(len(p))
    for light in scene.lights:
        v = light - p
        dist2 = np.einsum("ij,ij->i", v, v)
        cos = np.abs(np.einsum("ij,ij->i", v, n)) / np.sqrt(dist2)
        total += cos / (1.0 + 0.04 * dist2)
    return 0.3 + 0.7 * total / len(scene.lights)


# --------------------------------------------------------------------------- rendering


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


def _check_noise(noise: SensorNoise | None) -> SensorNoise:
    if noise is None:
        return SensorNoise()
    if not isinstance(noise, SensorNoise):
        raise ValueError(f"noise: expected a SensorNoise or None, got {type(noise).__name__}")
    if not (noise.depth_std >= 0.0 and noise.image_std >= 0.0):
        raise ValueError(f"noise: depth_std and image_std must be >= 0, got {noise}")
    if not 0.0 <= noise.drop_rate < 1.0:
        raise ValueError(f"noise.drop_rate: expected a value in [0, 1), got {noise.drop_rate}")
    return noise


def _as_f64(x: torch.Tensor, name: str, shape: tuple[int, ...]) -> torch.Tensor:
    check_shape(x, name, shape)
    check_float(x, name)
    return x.detach().cpu().to(torch.float64)


@lru_cache(maxsize=8)
def _camera_rays(K: tuple[float, ...], height: int, width: int) -> np.ndarray:
    """Camera-frame rays ``K^-1 (u, v, 1)`` through every pixel centre, row-major (N, 3)."""
    uv = _pixel_grid(height, width, torch.float64, torch.device("cpu"))
    Kt = torch.tensor(K, dtype=torch.float64).reshape(3, 3)
    rays = pixel_rays(uv[None], Kt)[0].numpy()
    rays.setflags(write=False)
    return rays


def _render_np(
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
) -> tuple[np.ndarray | None, np.ndarray]:
    """Render one frame: (H, W, 3) uint8 image (None without ``color``) and (H, W) uint16
    depth in millimetres. The depth does not depend on ``color`` (separate noise streams)."""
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
    hit_depth = depth  # noise-free, for the colour

    depth_rng = _seed_rng(*noise_seed, 0)
    if noise.depth_std > 0:
        z_noise = noise.depth_std * depth**2 * depth_rng.normal(size=N)
        depth = np.where(depth > 0, depth + z_noise, 0.0)
        depth = np.where(depth > _MIN_DEPTH, depth, 0.0)
    if noise.drop_rate > 0:
        depth = np.where(depth_rng.random(N) < noise.drop_rate, 0.0, depth)
    depth_mm = np.clip(np.round(depth * 1000.0), 0, 65535).astype(np.uint16).reshape(height, width)
    if not color:
        return None, depth_mm

    rgb = np.zeros((N, 3))
    if good.all():
        p = c + hit_depth[:, None] * d
        rgb = _albedo(scene, p, face) * _shade(scene, p, n)[:, None]
    elif good.any():
        idx = np.flatnonzero(good)
        p = c + hit_depth[idx, None] * d[idx]
        rgb[idx] = _albedo(scene, p, face[idx]) * _shade(scene, p, n[idx])[:, None]
    if noise.image_std > 0:
        rgb = rgb + noise.image_std * _seed_rng(*noise_seed, 1).normal(size=rgb.shape)
    image = np.round(np.clip(rgb, 0.0, 1.0) * 255.0).astype(np.uint8).reshape(height, width, 3)
    return image, depth_mm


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
        scene: the scene, from :func:`make_scene`.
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
        >>> scene = make_scene(0)
        >>> R, t = camera_trajectory(scene, 1)
        >>> frame = render_rgbd(scene, default_intrinsics(30, 40), R[0], t[0], 30, 40)
        >>> frame.image.shape, frame.depth.shape
        (torch.Size([3, 30, 40]), torch.Size([1, 30, 40]))
    """
    check_image_size((height, width), "(height, width)", min_size=2)
    noise = _check_noise(noise)
    raycast_backend(backend)
    K64, R64, t64 = _as_f64(K, "K", (3, 3)), _as_f64(R, "R", (3, 3)), _as_f64(t, "t", (3,))
    image, depth_mm = _render_np(
        scene, K64, R64, t64, int(height), int(width), noise, (scene.seed, noise_seed, 1), backend
    )
    if image is None:  # not reached: colour was asked for
        raise RuntimeError("render_rgbd: no image was rendered")
    return RGBDFrame(image_to_tensor(image, dtype), depth_to_tensor(depth_mm, dtype=dtype))


# --------------------------------------------------------------------------- trajectories


def _catmull_rom(points: np.ndarray, samples_per_segment: int = 64) -> np.ndarray:
    """A dense Catmull-Rom curve through ``points`` (P, 3)."""
    P = np.concatenate([points[:1], points, points[-1:]])
    s = np.linspace(0.0, 1.0, samples_per_segment, endpoint=False)[:, None]
    out = []
    for i in range(1, len(P) - 2):
        p0, p1, p2, p3 = P[i - 1], P[i], P[i + 1], P[i + 2]
        out.append(
            0.5
            * (
                2 * p1
                + (-p0 + p2) * s
                + (2 * p0 - 5 * p1 + 4 * p2 - p3) * s**2
                + (-p0 + 3 * p1 - 3 * p2 + p3) * s**3
            )
        )
    out.append(P[-2][None])
    return np.concatenate(out)


def _smooth_keys(keys: np.ndarray, num: int, every: int) -> np.ndarray:
    """Cosine-interpolate key values placed every ``every`` frames to ``num`` frames."""
    f = np.arange(num) / every
    i = np.minimum(np.floor(f).astype(np.int64), len(keys) - 2)
    a = f - i
    w = 0.5 - 0.5 * np.cos(math.pi * a)
    return keys[i] * (1.0 - w) + keys[i + 1] * w


def camera_trajectory(
    scene: SyntheticScene, num_frames: int, *, seed: int = 0, step: float = 0.05
) -> tuple[torch.Tensor, torch.Tensor]:
    """A smooth, hand-held-like camera path inside the room's free region.

    Positions follow a Catmull-Rom spline through random waypoints (height 1.2-1.7 m),
    sampled every ``step`` metres of arc length. Every 25 frames the camera is re-aimed at a
    random point across the room (at least 2 m away when possible, turning by at most about
    60 degrees); yaw and pitch are interpolated smoothly between these keys, with a few
    degrees of roll.

    Args:
        scene: the scene.
        num_frames: number of frames ``F >= 1``.
        seed: the path's seed (paths of one scene differ by seed).
        step: distance between consecutive camera centres, in metres.

    Returns:
        ``(R, t)``: :math:`(F, 3, 3)` and :math:`(F, 3)` float64 camera-from-world poses.

    Raises:
        ValueError: if ``num_frames < 1`` or ``step <= 0``.

    Example:
        >>> R, t = camera_trajectory(make_scene(0), 10)
        >>> R.shape, t.shape
        (torch.Size([10, 3, 3]), torch.Size([10, 3]))
    """
    if isinstance(num_frames, bool) or not isinstance(num_frames, int) or num_frames < 1:
        raise ValueError(f"num_frames: expected an int >= 1, got {num_frames!r}")
    if not step > 0:
        raise ValueError(f"step: expected a positive distance, got {step}")
    rng = _seed_rng(scene.seed, seed, 0x7A1)
    lo, hi = scene.free_region
    length_needed = step * (num_frames - 1)
    way = [np.asarray(rng.uniform(lo, hi))]
    min_hop = 0.4 * float(np.linalg.norm(hi[:2] - lo[:2]))
    while True:
        for _ in range(20):  # prefer waypoints far apart: long sweeps, not jitter
            nxt = np.asarray(rng.uniform(lo, hi))
            if np.linalg.norm(nxt[:2] - way[-1][:2]) >= min_hop:
                break
        way.append(nxt)
        if len(way) >= 3:
            curve = _catmull_rom(np.stack(way))
            seg = np.linalg.norm(np.diff(curve, axis=0), axis=1)
            arc = np.concatenate([[0.0], np.cumsum(seg)])
            if arc[-1] >= length_needed:
                break
    s = np.arange(num_frames) * step
    centers = np.stack([np.interp(s, arc, curve[:, k]) for k in range(3)], 1)

    # Look at targets across the room, re-aimed every `every` frames: views then span
    # several metres of depth, as hand-held scans do, instead of facing the nearest wall.
    every = 25
    n_keys = num_frames // every + 2
    room = scene.room_size
    yaw_keys, pitch_keys = np.zeros(n_keys), np.zeros(n_keys)
    for k in range(n_keys):
        c = centers[min(k * every, num_frames - 1)]
        best, best_score = (0.0, 0.0), -np.inf
        for _ in range(30):
            target = rng.uniform([0.2, 0.2, 0.2], [room[0] - 0.2, room[1] - 0.2, 1.4])
            v = target - c
            dist = float(np.hypot(v[0], v[1]))
            yaw_k = math.atan2(v[1], v[0])
            turn = 0.0 if k == 0 else abs(math.remainder(yaw_k - yaw_keys[k - 1], 2 * math.pi))
            score = min(dist, 2.5) - 2.0 * max(turn - 1.0, 0.0)
            if score > best_score:
                best, best_score = (yaw_k, math.atan2(v[2], dist)), score
            if dist >= 2.0 and turn <= 1.0:
                break
        yaw_k, pitch_k = best
        prev = yaw_keys[k - 1] if k else yaw_k
        yaw_keys[k] = prev + math.remainder(yaw_k - prev, 2 * math.pi)  # unwrapped
        pitch_keys[k] = min(max(pitch_k, -0.6), 0.1)
    yaw = _smooth_keys(yaw_keys, num_frames, every)
    pitch = _smooth_keys(pitch_keys, num_frames, every)
    roll = _smooth_keys(rng.uniform(-0.08, 0.08, n_keys), num_frames, every)

    fwd = np.stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)], 1)
    up = np.array([0.0, 0.0, 1.0])
    right = np.cross(fwd, up)
    right /= np.linalg.norm(right, axis=1, keepdims=True)
    down = np.cross(fwd, right)
    cr, sr = np.cos(roll)[:, None], np.sin(roll)[:, None]
    x_axis = cr * right + sr * down
    y_axis = -sr * right + cr * down
    R = np.stack([x_axis, y_axis, fwd], 1)  # rows: camera axes in world coordinates
    t = -np.einsum("fij,fj->fi", R, centers)
    return torch.from_numpy(R), torch.from_numpy(t)


# --------------------------------------------------------------------------- clouds


def voxel_downsample(points: torch.Tensor, voxel_size: float) -> torch.Tensor:
    """Replace the points in each cubic voxel by their centroid.

    Voxels are the cells of the grid ``floor(p / voxel_size)``; the result is ordered by
    voxel index (deterministic).

    Args:
        points: :math:`(N, 3)` points.
        voxel_size: edge length of the voxels (> 0).

    Returns:
        :math:`(M, 3)` centroids, ``M <= N``, same dtype and device.

    Raises:
        ShapeError: if ``points`` is not :math:`(N, 3)`.
        ValueError: if ``points`` is not floating point or ``voxel_size <= 0``.

    Example:
        >>> voxel_downsample(torch.tensor([[0.0, 0, 0], [0.01, 0, 0], [0.1, 0, 0]]), 0.025)
        tensor([[0.0050, 0.0000, 0.0000],
                [0.1000, 0.0000, 0.0000]])
    """
    check_shape(points, "points", ("N", 3))
    check_float(points, "points")
    if not voxel_size > 0:
        raise ValueError(f"voxel_size: expected a positive size, got {voxel_size}")
    if points.shape[0] == 0:
        return points.clone()
    cells = torch.floor(points / voxel_size).to(torch.int64)
    cells = cells - cells.min(0).values
    extent = cells.max(0).values + 1
    key = (cells[:, 0] * extent[1] + cells[:, 1]) * extent[2] + cells[:, 2]
    _, inverse, counts = torch.unique(key, sorted=True, return_inverse=True, return_counts=True)
    sums = torch.zeros(counts.shape[0], 3, dtype=points.dtype, device=points.device)
    sums.index_add_(0, inverse, points)
    return sums / counts[:, None].to(points.dtype)


def _pixel_grid(height: int, width: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    v, u = torch.meshgrid(
        torch.arange(height, dtype=dtype, device=device),
        torch.arange(width, dtype=dtype, device=device),
        indexing="ij",
    )
    return torch.stack([u, v], -1).reshape(-1, 2)


def fuse_depth_frames(
    depth: torch.Tensor,
    K: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    voxel_size: float = 0.025,
) -> torch.Tensor:
    """Back-project depth frames into one world-frame cloud and voxel-downsample it.

    Args:
        depth: :math:`(F, 1, H, W)` depth maps in metres (0 = invalid).
        K: :math:`(F, 3, 3)` or :math:`(3, 3)` intrinsics.
        R: :math:`(F, 3, 3)` camera-from-world rotations of the frames.
        t: :math:`(F, 3)` camera-from-world translations.
        voxel_size: voxel edge of the downsampling, in metres (2.5 cm as 2D3D-MATR).

    Returns:
        :math:`(M, 3)` world points.

    Raises:
        ShapeError: wrong shapes.
        ValueError: non-float or mismatched dtypes/devices, ``voxel_size <= 0``.

    Example:
        >>> K = default_intrinsics(4, 4)
        >>> pts = fuse_depth_frames(torch.ones(2, 1, 4, 4, dtype=torch.float64), K,
        ...                         torch.eye(3, dtype=torch.float64).expand(2, 3, 3),
        ...                         torch.zeros(2, 3, dtype=torch.float64))
        >>> pts.shape[1]
        3
    """
    dims: dict[str, int] = {}
    check_shape(depth, "depth", ("F", 1, "H", "W"), dims)
    check_float(depth, "depth")
    check_shape(R, "R", ("F", 3, 3), dims)
    check_shape(t, "t", ("F", 3), dims)
    F, _, H, W = depth.shape
    uv = _pixel_grid(H, W, depth.dtype, depth.device).expand(F, H * W, 2)
    pts = backproject_pixels(uv, depth.reshape(F, H * W), K, R, t)
    valid = depth.reshape(F, H * W) > 0
    return voxel_downsample(pts[valid], voxel_size)


def cloud_visibility(
    points: torch.Tensor,
    depth: torch.Tensor,
    K: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    tolerance: float = 0.025,
) -> torch.Tensor:
    """Which cloud points the depth map sees.

    A point is visible when, under the pose, it lies in front of the camera, its nearest
    pixel centre is in the image, and its depth ``z`` agrees within ``tolerance`` with the
    depth map there: with one of the four valid pixels around its projection, or with the
    depth interpolated bilinearly in ``1 / depth`` between them (exact on planes, so that
    grazing surfaces, whose depth changes by more than ``tolerance`` within half a pixel,
    count as seen).

    Args:
        points: :math:`(B, N, 3)` cloud points (cloud frame).
        depth: :math:`(B, 1, H, W)` depth maps (metres, 0 = invalid).
        K: :math:`(B, 3, 3)` or :math:`(3, 3)` intrinsics.
        R: :math:`(B, 3, 3)` cloud-to-camera rotations.
        t: :math:`(B, 3)` cloud-to-camera translations.
        tolerance: depth agreement in metres (default: the 2.5 cm voxel size).

    Returns:
        :math:`(B, N)` bool.

    Raises:
        ShapeError: wrong shapes or mismatched batch sizes.
        ValueError: non-float or mismatched dtypes/devices, ``tolerance < 0``.

    Example:
        >>> K = default_intrinsics(4, 4)
        >>> pts = torch.tensor([[[0.0, 0.0, 1.0], [0.0, 0.0, 2.0]]], dtype=torch.float64)
        >>> cloud_visibility(pts, torch.ones(1, 1, 4, 4, dtype=torch.float64), K,
        ...                  torch.eye(3, dtype=torch.float64)[None],
        ...                  torch.zeros(1, 3, dtype=torch.float64))
        tensor([[ True, False]])
    """
    dims: dict[str, int] = {}
    check_shape(points, "points", ("B", "N", 3), dims)
    check_shape(depth, "depth", ("B", 1, "H", "W"), dims)
    check_float(points, "points")
    if not tolerance >= 0:
        raise ValueError(f"tolerance: expected a non-negative distance, got {tolerance}")
    if depth.dtype != points.dtype or depth.device != points.device:
        raise ValueError(
            f"depth: dtype/device {depth.dtype}/{depth.device} does not match the points' "
            f"{points.dtype}/{points.device}"
        )
    B = points.shape[0]
    H, W = depth.shape[-2:]
    uv, z = project_points(points, K, R, t)
    uv = torch.nan_to_num(uv, nan=-2.0, posinf=-2.0, neginf=-2.0)  # points at z = 0
    nearest = torch.round(uv)
    inside = (
        (z > 0)
        & (nearest[..., 0] >= 0)
        & (nearest[..., 0] <= W - 1)
        & (nearest[..., 1] >= 0)
        & (nearest[..., 1] <= H - 1)
    )
    # the four pixel centres around the projection (clamped at the border)
    u0 = torch.floor(uv[..., 0]).clamp(0, max(W - 2, 0))
    v0 = torch.floor(uv[..., 1]).clamp(0, max(H - 2, 0))
    fu = (uv[..., 0] - u0).clamp(0, 1)
    fv = (uv[..., 1] - v0).clamp(0, 1)
    flat_depth = depth.reshape(B, H * W)
    u1, v1 = (u0 + 1).clamp(max=W - 1), (v0 + 1).clamp(max=H - 1)
    corners = [(u0, v0, (1 - fu) * (1 - fv)), (u1, v0, fu * (1 - fv))]
    corners += [(u0, v1, (1 - fu) * fv), (u1, v1, fu * fv)]
    near_any = torch.zeros_like(inside)
    all_valid = torch.ones_like(inside)
    inv_depth = torch.zeros_like(z)
    for uc, vc, w in corners:
        d = torch.gather(flat_depth, 1, (vc * W + uc).to(torch.int64))
        valid = d > 0
        near_any |= valid & ((z - d).abs() <= tolerance)
        all_valid &= valid
        inv_depth = inv_depth + w * torch.where(valid, 1.0 / torch.where(valid, d, 1.0), 0.0)
    # 1/z is affine in the pixel coordinates on a plane: its bilinear interpolation is exact
    # there, where nearest-pixel depth is off by half a pixel's depth change (grazing views)
    interp = 1.0 / torch.where(all_valid, inv_depth, 1.0)
    interp_ok = all_valid & ((z - interp).abs() <= tolerance)
    return inside & (near_any | interp_ok)


def image_cloud_overlap(
    points: torch.Tensor,
    depth: torch.Tensor,
    K: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    tolerance: float = 0.025,
    points_mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """The fraction of cloud points that the depth map sees (:func:`cloud_visibility`).

    Args:
        points: :math:`(B, N, 3)` cloud points.
        depth: :math:`(B, 1, H, W)` depth maps.
        K: :math:`(B, 3, 3)` or :math:`(3, 3)` intrinsics.
        R: :math:`(B, 3, 3)` cloud-to-camera rotations.
        t: :math:`(B, 3)` cloud-to-camera translations.
        tolerance: depth agreement in metres.
        points_mask: optional :math:`(B, N)` bool, ``True`` for real points (padding of
            :func:`~diffreg_ops.data.collate_samples`).

    Returns:
        :math:`(B,)` overlaps in ``[0, 1]``; 0 for a sample without points.

    Raises:
        ShapeError: wrong shapes.
        ValueError: bad dtypes/devices or ``tolerance``.

    Example:
        >>> K = default_intrinsics(4, 4)
        >>> pts = torch.tensor([[[0.0, 0.0, 1.0], [0.0, 0.0, 2.0]]], dtype=torch.float64)
        >>> image_cloud_overlap(pts, torch.ones(1, 1, 4, 4, dtype=torch.float64), K,
        ...                     torch.eye(3, dtype=torch.float64)[None],
        ...                     torch.zeros(1, 3, dtype=torch.float64))
        tensor([0.5000], dtype=torch.float64)
    """
    vis = cloud_visibility(points, depth, K, R, t, tolerance)
    if points_mask is None:
        mask = torch.ones_like(vis)
    else:
        check_bool_mask(points_mask, "points_mask", tuple(vis.shape))
        mask = points_mask
    count = mask.sum(1)
    seen = (vis & mask).sum(1)
    return seen.to(points.dtype) / count.clamp(min=1).to(points.dtype)


# --------------------------------------------------------------------------- pairs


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
    """Generate image-cloud pairs of one scene, one at a time (see :func:`make_pairs`).

    Args:
        scene: the scene.
        num_pairs: number of pairs.
        height: as in :func:`make_pairs`.
        width: as in :func:`make_pairs`.
        K: as in :func:`make_pairs`.
        seed: as in :func:`make_pairs`.
        cloud_frames: as in :func:`make_pairs`.
        max_gap: as in :func:`make_pairs`.
        step: as in :func:`make_pairs`.
        min_overlap: as in :func:`make_pairs`.
        voxel_size: as in :func:`make_pairs`.
        noise: as in :func:`make_pairs`.
        cloud_frame: as in :func:`make_pairs`.
        backend: as in :func:`make_pairs`.
        max_tries: as in :func:`make_pairs`.
        dtype: as in :func:`make_pairs`.

    Yields:
        :class:`~diffreg_ops.data.Sample` s (image :math:`(3, H, W)`, depth
        :math:`(1, H, W)`, points :math:`(N, 3)`), each as soon as it is built; the
        sequence equals :func:`make_pairs`'s list.

    Raises:
        ValueError: bad options (when iteration starts).
        RuntimeError: if a pair with the required overlap is not found in ``max_tries``.

    Example:
        >>> gen = iter_pairs(make_scene(0), 2, height=30, width=40)
        >>> next(gen).depth.shape
        torch.Size([1, 30, 40])
    """
    check_image_size((height, width), "(height, width)", min_size=2)
    _check_pair_options(num_pairs, cloud_frames, max_gap, min_overlap, voxel_size, cloud_frame)
    if isinstance(max_tries, bool) or not isinstance(max_tries, int) or max_tries < 1:
        raise ValueError(f"max_tries: expected an int >= 1, got {max_tries!r}")
    noise = _check_noise(noise)
    raycast_backend(backend)
    f64 = torch.float64
    K64 = default_intrinsics(height, width) if K is None else _as_f64(K, "K", (3, 3))
    T = cloud_frames + 2 * max_gap + 6 * max(num_pairs, 1)
    R_all, t_all = camera_trajectory(scene, T, seed=seed, step=step)
    rng = _seed_rng(scene.seed, seed, 0xA1)
    depths: dict[int, np.ndarray] = {}
    images: dict[int, np.ndarray] = {}
    clouds: dict[int, torch.Tensor] = {}

    def depth_of(i: int) -> np.ndarray:
        if i not in depths:
            _, depths[i] = _render_np(
                scene, K64, R_all[i], t_all[i], height, width, noise, (scene.seed, seed, 2, i),
                backend, color=False,
            )  # fmt: skip
        return depths[i]

    def image_of(i: int) -> np.ndarray:
        if i not in images:
            image, depths[i] = _render_np(
                scene, K64, R_all[i], t_all[i], height, width, noise, (scene.seed, seed, 2, i),
                backend,
            )  # fmt: skip
            if image is None:  # not reached: colour was asked for
                raise RuntimeError("no image was rendered")
            images[i] = image
        return images[i]

    def cloud(j: int) -> torch.Tensor:
        """The cloud fused from frames j .. j + cloud_frames - 1, in the world frame."""
        if j not in clouds:
            idx = range(j, j + cloud_frames)
            depth = torch.stack([depth_to_tensor(depth_of(i), dtype=f64) for i in idx])
            clouds[j] = fuse_depth_frames(
                depth, K64, R_all[j : j + cloud_frames], t_all[j : j + cloud_frames], voxel_size
            )
        return clouds[j]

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
            world = cloud(j)
            if cloud_frame == "camera":  # the cloud in the frame of its first camera
                pts = transform_points(world[None], R_all[j][None], t_all[j][None])[0]
                R_gt = R_all[q] @ R_all[j].T
                t_gt = t_all[q] - R_gt @ t_all[j]
            else:
                pts, R_gt, t_gt = world, R_all[q], t_all[q]
            image, depth_mm = image_of(q), depth_of(q)
            out = [
                x.to(dtype) for x in (depth_to_tensor(depth_mm, dtype=f64), pts, K64, R_gt, t_gt)
            ]
            # the overlap of exactly the values returned, so that it can be recomputed
            depth_o, pts_o, K_o, R_o, t_o = (x.to(f64)[None] for x in out)
            overlap = float(image_cloud_overlap(pts_o, depth_o, K_o, R_o, t_o, voxel_size)[0])
            if overlap >= min_overlap and len(pts) > 0:
                yield Sample(
                    image=image_to_tensor(image, dtype),
                    depth=out[0],
                    points=out[1],
                    K=out[2],
                    R=out[3],
                    t=out[4],
                    overlap=overlap,
                    scene=scene.name,
                    name=f"{scene.name}/frame-{q:06d}/cloud-{j:06d}",
                )
                break
        else:
            raise RuntimeError(
                f"scene {scene.name!r}: found only {p} of {num_pairs} pairs with overlap >= "
                f"{min_overlap} in {max_tries} tries for pair {p}; lower min_overlap or max_gap"
            )


def make_pairs(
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
) -> list[Sample]:
    """Image-cloud pairs of one scene, as the 2D3D-MATR preprocessing makes them.

    A camera path of ``cloud_frames + 2 max_gap + 6 num_pairs`` frames is laid through the
    room (:func:`camera_trajectory`). For each pair, a window of ``cloud_frames``
    consecutive frames is fused into a cloud (:func:`fuse_depth_frames`, voxel
    ``voxel_size``) and a query frame at most ``max_gap`` frames before or after the
    window (never one of its frames) gives the image and its depth map; the pair is kept if
    its overlap (:func:`image_cloud_overlap` with tolerance ``voxel_size``, computed on the
    returned float values) is at least ``min_overlap``. Frames are rendered once and shared
    between pairs. Depth noise and dropped pixels affect the fused clouds as well as the
    query depth.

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

    Returns:
        ``num_pairs`` :class:`~diffreg_ops.data.Sample` s with ``points`` in the cloud frame
        and ``(R, t)`` the cloud-to-camera pose.

    Raises:
        ValueError: bad options.
        RuntimeError: if a pair with the required overlap is not found in ``max_tries``.

    Example:
        >>> pairs = make_pairs(make_scene(0), 2, height=30, width=40)
        >>> len(pairs), pairs[0].image.shape, pairs[0].points.shape[1]
        (2, torch.Size([3, 30, 40]), 3)
    """
    return list(
        iter_pairs(
            scene,
            num_pairs,
            height=height,
            width=width,
            K=K,
            seed=seed,
            cloud_frames=cloud_frames,
            max_gap=max_gap,
            step=step,
            min_overlap=min_overlap,
            voxel_size=voxel_size,
            noise=noise,
            cloud_frame=cloud_frame,
            backend=backend,
            max_tries=max_tries,
            dtype=dtype,
        )
    )


_PAIR_OPTIONS = (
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


def _scene_seed(seed: int, index: int) -> int:
    return int(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, index, 0x5EED]).generate_state(1)[0])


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
        unknown = sorted(set(options) - set(_PAIR_OPTIONS))
        if unknown:
            raise ValueError(f"options: unknown {unknown}; valid: {list(_PAIR_OPTIONS)}")
        self.num_scenes = num_scenes
        self.pairs_per_scene = pairs_per_scene
        self.seed = seed
        self.options = options
        self._cached: tuple[int, list[Sample]] | None = None

    def __len__(self) -> int:
        return self.num_scenes * self.pairs_per_scene

    def scene(self, index: int) -> SyntheticScene:
        """Scene ``index`` of the dataset."""
        return make_scene(_scene_seed(self.seed, index), name=f"synthetic-{index:04d}")

    def __getitem__(self, k: int) -> Sample:
        if not -len(self) <= k < len(self):
            raise IndexError(f"index {k} out of range for {len(self)} pairs")
        s, p = divmod(k % len(self), self.pairs_per_scene)
        if self._cached is None or self._cached[0] != s:
            pairs = make_pairs(self.scene(s), self.pairs_per_scene, seed=self.seed, **self.options)
            self._cached = (s, pairs)
        return self._cached[1][p]
