"""Procedural textures and shading of the synthetic scenes.

Every surface carries a material: a kind (checkers, stripes or smooth value noise), two
colours, a scale, a stripe direction, a lattice offset and the strength of a fine grain.
Its colour is a function of the world position (:func:`albedo`), so all views of a scene
agree, images have texture and depth has edges; it is lit by Lambert shading from the
scene's point lights with some ambient light (:func:`shade`). The scene builder
(:mod:`~diffreg_ops.data.scene`) draws the materials; the ray caster
(:mod:`~diffreg_ops.data.raycast`) colours its hits with these two functions.
"""

from __future__ import annotations

import math
from functools import cache
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

if TYPE_CHECKING:
    from .scene import SyntheticScene

__all__ = ["CHECKER", "NOISE", "STRIPES", "Materials", "albedo", "shade"]

# Material kinds of the procedural textures.
CHECKER, STRIPES, NOISE = 0, 1, 2
# Texture lookups are made this far behind the surface, so that a face lying exactly on a
# lattice plane of a checker does not flip between cells from one ray to the next.
_TEXTURE_INSET = 1e-4


class Materials(NamedTuple):
    """The materials of a scene, one row each (``M`` materials)."""

    kind: np.ndarray  # (M,) int
    color_a: np.ndarray  # (M, 3)
    color_b: np.ndarray  # (M, 3)
    scale: np.ndarray  # (M,) metres per texture cell
    direction: np.ndarray  # (M, 3) stripe direction
    offset: np.ndarray  # (M, 3) lattice offset
    grain: np.ndarray  # (M,) strength of the fine grain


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


def albedo(scene: SyntheticScene, p: np.ndarray, face: np.ndarray) -> np.ndarray:
    """Texture colour (N, 3) at surface points p (N, 3) on faces ``face`` (N,)."""
    mats = scene.materials
    m = scene.face_material[face]
    q = (p - _TEXTURE_INSET * scene.face_normals[face] + mats.offset[m]) / mats.scale[m][:, None]
    kind = mats.kind[m]
    w = np.zeros(len(p))
    sel = kind == CHECKER
    if sel.any():
        w[sel] = np.floor(q[sel]).sum(1) % 2.0
    sel = kind == STRIPES
    if sel.any():
        phase = np.sin(2.0 * math.pi * (q[sel] * mats.direction[m[sel]]).sum(1))
        w[sel] = np.clip(0.5 + 1.5 * phase, 0.0, 1.0)
    sel = kind == NOISE
    if sel.any():
        w[sel] = np.clip(1.6 * (_fbm(q[sel], m[sel]) - 0.5) + 0.5, 0.0, 1.0)
    color = mats.color_a[m] * (1.0 - w[:, None]) + mats.color_b[m] * w[:, None]
    grain = _value_noise(p * 40.0 + 0.37, m + 1000)  # fine 2.5 cm grain on every surface
    return color * (1.0 - mats.grain[m] + 2.0 * mats.grain[m] * grain)[:, None]


def shade(scene: SyntheticScene, p: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Two-sided Lambert shading (N,) from the scene's point lights, with ambient light."""
    total = np.zeros(len(p))
    for light in scene.lights:
        v = light - p
        dist2 = np.einsum("ij,ij->i", v, v)
        cos = np.abs(np.einsum("ij,ij->i", v, n)) / np.sqrt(dist2)
        total += cos / (1.0 + 0.04 * dist2)
    return 0.3 + 0.7 * total / len(scene.lights)
