"""Hand-held-like camera paths through a synthetic room (:func:`camera_trajectory`).

The camera sweeps along a spline through the room's free region and looks across the
room, so views span several metres of depth, as the hand-held scans of 7-Scenes do.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
import torch

from ._seeds import seed_rng

if TYPE_CHECKING:
    from .scene import SyntheticScene

__all__ = ["camera_trajectory"]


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
        scene: the scene, from :func:`~diffreg_ops.data.make_scene`.
        num_frames: number of frames ``F >= 1``.
        seed: the path's seed (paths of one scene differ by seed).
        step: distance between consecutive camera centres, in metres.

    Returns:
        ``(R, t)``: :math:`(F, 3, 3)` and :math:`(F, 3)` float64 camera-from-world poses.

    Raises:
        ValueError: if ``num_frames < 1`` or ``step <= 0``.

    Example:
        >>> from diffreg_ops.data import make_scene
        >>> R, t = camera_trajectory(make_scene(0), 10)
        >>> R.shape, t.shape
        (torch.Size([10, 3, 3]), torch.Size([10, 3]))
    """
    if isinstance(num_frames, bool) or not isinstance(num_frames, int) or num_frames < 1:
        raise ValueError(f"num_frames: expected an int >= 1, got {num_frames!r}")
    if not step > 0:
        raise ValueError(f"step: expected a positive distance, got {step}")
    rng = seed_rng(scene.seed, seed, 0x7A1)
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
