"""Data for image-to-point-cloud registration: synthetic scenes and the 2D3D-MATR layout.

* :mod:`~diffreg_ops.data.sample`: the :class:`Sample` every source returns and
  :func:`collate_samples` (pads clouds, with a mask).
* :mod:`~diffreg_ops.data.scene`: deterministic furnished rooms (trimesh meshes with
  procedural textures, :mod:`~diffreg_ops.data._shading`).
* :mod:`~diffreg_ops.data.raycast`: RGB-D frames ray-cast through a pinhole camera
  (Embree when installed, trimesh's own intersector otherwise), with sensor noise.
* :mod:`~diffreg_ops.data.trajectory`: hand-held-like camera paths through a room.
* :mod:`~diffreg_ops.data.clouds`: clouds fused from depth frames, voxel downsampling, and
  which cloud points a depth map sees (any source, not only synthetic).
* :mod:`~diffreg_ops.data.synthetic`: overlap-filtered image-cloud pairs of the synthetic
  rooms, as 2D3D-MATR makes them, and :class:`SyntheticPairs`.
* :mod:`~diffreg_ops.data.stream`: :class:`SyntheticStream`, an endless stream of pairs of
  new scenes (training without repeats, generated in DataLoader workers).
* :mod:`~diffreg_ops.data.matr`: :class:`MatrDataset` over the preprocessed 7-Scenes /
  RGB-D Scenes V2 layout of 2D3D-MATR (safe metadata loading), its writer and converter.
* :mod:`~diffreg_ops.data.preview`: a picture of a sample (``diffreg-ops show-sample``).

trimesh and Pillow are imported on first use, so importing this package is cheap.
"""

from ._io import DataFormatError, UnsafePickleError
from .clouds import cloud_visibility, fuse_depth_frames, image_cloud_overlap, voxel_downsample
from .matr import (
    SEVEN_SCENES,
    SEVEN_SCENES_IMAGE_SCALE,
    MatrDataset,
    convert_metadata,
    find_metadata,
    load_metadata,
    write_matr_dataset,
)
from .preview import depth_colormap, sample_preview, save_preview
from .raycast import (
    RAYCAST_BACKENDS,
    RGBDFrame,
    SensorNoise,
    default_intrinsics,
    raycast_backend,
    render_rgbd,
)
from .sample import Sample, SampleBatch, collate_samples
from .scene import SyntheticScene, make_scene
from .stream import SyntheticStream, subsample_points
from .synthetic import SyntheticPairs, iter_pairs, make_pairs
from .trajectory import camera_trajectory

__all__ = [
    "RAYCAST_BACKENDS",
    "SEVEN_SCENES",
    "SEVEN_SCENES_IMAGE_SCALE",
    "DataFormatError",
    "MatrDataset",
    "RGBDFrame",
    "Sample",
    "SampleBatch",
    "SensorNoise",
    "SyntheticPairs",
    "SyntheticScene",
    "SyntheticStream",
    "UnsafePickleError",
    "camera_trajectory",
    "cloud_visibility",
    "collate_samples",
    "convert_metadata",
    "default_intrinsics",
    "depth_colormap",
    "find_metadata",
    "fuse_depth_frames",
    "image_cloud_overlap",
    "iter_pairs",
    "load_metadata",
    "make_pairs",
    "make_scene",
    "raycast_backend",
    "render_rgbd",
    "sample_preview",
    "save_preview",
    "subsample_points",
    "voxel_downsample",
    "write_matr_dataset",
]
