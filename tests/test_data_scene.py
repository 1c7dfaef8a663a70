"""Synthetic scenes: deterministic from the seed, consistent, inside the room; options."""

from __future__ import annotations

import numpy as np
import pytest

from diffreg_ops.data import make_scene


def test_scenes_are_deterministic_and_lie_inside_the_room() -> None:
    a, b = make_scene(5), make_scene(5)
    assert np.array_equal(a.mesh.vertices, b.mesh.vertices)
    assert np.array_equal(a.face_material, b.face_material)
    assert a.name == "synthetic-5" and make_scene(5, name="room").name == "room"
    # one material per face, every face's material exists
    assert a.face_material.shape == (len(a.mesh.faces),)
    assert 0 <= a.face_material.min() and a.face_material.max() < len(a.materials.kind)
    # everything lies within the 10 cm thick walls, floor and ceiling
    lo, hi = a.mesh.bounds
    assert (lo >= -0.1 - 1e-9).all() and (hi <= a.room_size + 0.1 + 1e-9).all()
    free = a.free_region
    assert (free[0] > 0).all() and (free[1] < a.room_size).all() and (free[0] < free[1]).all()


def test_scene_options_are_validated() -> None:
    with pytest.raises(ValueError, match="seed"):
        make_scene(1.5)  # type: ignore[arg-type]
