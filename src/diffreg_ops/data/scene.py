"""Deterministic furnished rooms: the scenes of the synthetic data.

A scene (:func:`make_scene`) is a room (floor, four walls, ceiling) furnished with
cabinets, shelves holding books, tables, cylinders (bins, lamps, pillars) and pictures,
built as one :class:`trimesh.Trimesh`. Every surface gets its own procedural material
(drawn here, coloured by :mod:`~diffreg_ops.data._shading`); two point lights hang under
the ceiling; cameras stay in a free box in the middle of the room. The scene is a pure
function of its seed.
"""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np

from ._seeds import seed_rng
from ._shading import CHECKER, NOISE, STRIPES, Materials
from .raycast import raycast_backend

__all__ = ["SyntheticScene", "make_scene"]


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
        materials: Materials,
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
    wood = b.material(kind=STRIPES, scale=float(rng.uniform(0.02, 0.06)), contrast=0.3)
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
            book = b.material(kind=int(rng.choice([NOISE, STRIPES])), contrast=0.25)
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
    legs = b.material(kind=NOISE, contrast=0.2)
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
        kind=int(rng.choice([CHECKER, STRIPES])), contrast=float(rng.uniform(0.5, 0.9))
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

    rng = seed_rng(int(seed), 0x5CE7E)
    b = _Builder(rng)
    room = np.array([rng.uniform(4.0, 7.0), rng.uniform(3.5, 6.0), rng.uniform(2.5, 3.0)])
    W, D, H = room
    th = 0.1
    floor_kind = int(rng.choice([CHECKER, STRIPES, NOISE]))
    floor = b.material(kind=floor_kind, scale=float(rng.uniform(0.2, 0.6)), contrast=0.4)
    wall_mats = [
        b.material(
            kind=int(rng.choice([NOISE, STRIPES, NOISE])),
            contrast=0.2,
            scale=float(rng.uniform(0.1, 0.5)),
        )
        for _ in range(2)
    ]
    ceiling = b.material(kind=NOISE, color=rng.uniform(0.75, 0.95) * np.ones(3), contrast=0.1)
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
    materials = Materials(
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
