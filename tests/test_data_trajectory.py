"""Camera paths: smooth, inside the free region, looking around; options."""

from __future__ import annotations

import pytest
import torch

from diffreg_ops import rotation_angle_between
from diffreg_ops.data import camera_trajectory, make_scene

F64 = torch.float64


def test_trajectory_is_smooth_inside_the_free_region() -> None:
    scene = make_scene(3)
    R, t = camera_trajectory(scene, 80, seed=2, step=0.05)
    assert R.shape == (80, 3, 3) and R.dtype == F64
    eye = torch.eye(3, dtype=F64).expand(80, 3, 3)
    assert torch.allclose(R @ R.transpose(1, 2), eye, atol=1e-12)
    assert torch.allclose(torch.linalg.det(R), torch.ones(80, dtype=F64))
    centres = -(R.transpose(1, 2) @ t[..., None])[..., 0]
    steps = (centres[1:] - centres[:-1]).norm(dim=1)
    # 5 cm of arc per frame: chords are at most that, and shorter only in turns
    assert steps.max() < 0.05 + 1e-9 and steps.mean() > 0.045
    lo, hi = (torch.from_numpy(x) for x in scene.free_region)
    assert ((centres >= lo - 0.05) & (centres <= hi + 0.05)).all()
    turn = rotation_angle_between(R[1:], R[:-1])
    assert turn.max() < 8.0  # degrees per frame
    assert rotation_angle_between(R[-1:], R[:1]).item() > 5.0  # it does look around


def test_trajectory_options_are_validated() -> None:
    scene = make_scene(0)
    with pytest.raises(ValueError, match="num_frames"):
        camera_trajectory(scene, 0)
