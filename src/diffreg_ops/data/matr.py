"""The 2D3D-MATR preprocessed layout of 7-Scenes and RGB-D Scenes V2: reader, writer, converter.

The layout (as 2D3D-MATR's preprocessing writes it; ``root`` is the dataset folder)::

    root/metadata/<split>.pkl            a list with one dict per pair (7-Scenes: <split>-full.pkl)
    root/data/<scene>/camera-intrinsics.txt   the 3x3 (or 4x4) pinhole matrix
    root/data/<image_file>               8-bit colour PNG
    root/data/<depth_file>               uint16 PNG in millimetres (0 or 65535: invalid)
    root/data/<cloud_file>               (N, 3) float .npy, the cloud in its own frame
    root/data/<depth_gt_file>            optional: the clean depth, as <depth_file>

Each metadata dict has ``scene_name``, ``image_file``, ``depth_file``, ``cloud_file``
(paths relative to ``root/data``), ``overlap`` and ``cloud_to_image`` (a 4x4 matrix ``T``
with ``x_cam = T[:3, :3] p + T[:3, 3]``). Our extension: ``depth_gt_file``, the clean depth
of a generator (``make-data`` with sensor noise), which supervision and metrics use in
place of the sensor's ``depth_file``; real data has none, and its one depth map serves
both (as in 2D3D-MATR). 7-Scenes' colour camera has a focal length of
525 px while its depth camera, whose intrinsics ``camera-intrinsics.txt`` holds, has 585 px;
the colour image is therefore magnified by 585/525 about its centre (keeping its size) to
line up with the depth map and the intrinsics (``image_scale``).

The metadata is a pickle, and a pickle can run any code when loaded. :func:`load_metadata`
reads it with a restricted unpickler that admits only plain containers, numbers, strings
and numpy arrays and refuses anything else (:class:`UnsafePickleError`) before it runs.
:func:`convert_metadata` writes the same metadata as JSON plus a ``.npy`` of the matrices,
which :class:`MatrDataset` prefers when present. :func:`write_matr_dataset` writes samples in
this layout (``diffreg-ops make-data`` uses it), so one loader serves real and synthetic data.
"""

from __future__ import annotations

import pickle
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..camera import pose_to_matrix
from ._io import (
    DataFormatError,
    UnsafePickleError,
    depth_to_tensor,
    image_to_tensor,
    read_depth_png,
    read_rgb_png,
    write_depth_png,
    write_rgb_png,
)
from .matr_metadata import convert_metadata, find_metadata, load_metadata
from .sample import Sample

__all__ = [
    "SEVEN_SCENES",
    "SEVEN_SCENES_IMAGE_SCALE",
    "DataFormatError",
    "MatrDataset",
    "UnsafePickleError",
    "convert_metadata",
    "find_metadata",
    "load_metadata",
    "write_matr_dataset",
]

SEVEN_SCENES = ("chess", "fire", "heads", "office", "pumpkin", "redkitchen", "stairs")
"""Scene names of 7-Scenes; ``image_scale="auto"`` magnifies their images by 585/525."""

SEVEN_SCENES_IMAGE_SCALE = 585.0 / 525.0
"""Depth-camera over colour-camera focal length of 7-Scenes' Kinect."""

# --------------------------------------------------------------------------- reading


def _read_intrinsics(path: Path) -> np.ndarray:
    if not path.is_file():
        raise FileNotFoundError(f"intrinsics file not found: {path}")
    try:
        K = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise DataFormatError(f"intrinsics file {path}: not a numeric matrix ({exc})") from exc
    if K.shape not in ((3, 3), (4, 4), (3, 4)):
        raise DataFormatError(f"intrinsics file {path}: expected a 3x3 matrix, got {K.shape}")
    K = K[:3, :3]
    if not (np.isfinite(K).all() and K[0, 0] > 0 and K[1, 1] > 0) or not np.allclose(
        K[2], [0.0, 0.0, 1.0]
    ):
        raise DataFormatError(
            f"intrinsics file {path}: not a pinhole matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]]"
        )
    return K


def _read_cloud(path: Path) -> np.ndarray:
    if not path.is_file():
        raise FileNotFoundError(f"cloud file not found: {path}")
    try:
        pts = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise DataFormatError(f"cloud file {path}: not a readable .npy ({exc})") from exc
    if pts.ndim != 2 or pts.shape[1] != 3 or not np.issubdtype(pts.dtype, np.number):
        raise DataFormatError(f"cloud file {path}: expected an (N, 3) array, got {pts.shape}")
    return pts


def _zoom_about_centre(image: torch.Tensor, scale: float) -> torch.Tensor:
    """Magnify (3, H, W) by ``scale`` about the image centre, keeping the size (bilinear).

    Output pixel ``u`` samples the input at ``c + (u - c) / scale`` with
    ``c = (W - 1) / 2`` (likewise for rows): a resize by ``scale`` followed by a centre
    crop, without the half-pixel shift an integer crop adds.
    """
    _, H, W = image.shape
    dt = image.dtype if image.dtype == torch.float64 else torch.float32
    ys = torch.linspace(-1.0, 1.0, H, dtype=dt) / scale
    xs = torch.linspace(-1.0, 1.0, W, dtype=dt) / scale
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    grid = torch.stack([gx, gy], -1)[None]
    out = torch.nn.functional.grid_sample(
        image[None].to(dt), grid, mode="bilinear", padding_mode="border", align_corners=True
    )[0]
    return out.to(image.dtype)


class MatrDataset(torch.utils.data.Dataset[Sample]):
    """A dataset over the 2D3D-MATR layout (7-Scenes, RGB-D Scenes V2, or ``make-data``).

    A sample's ``depth_gt`` is the entry's clean depth (``depth_gt_file``, written by
    ``make-data`` with sensor noise) where it has one, and otherwise ``depth`` itself: on
    real data the one depth map is both the input and the ground truth.

    Args:
        root: the dataset folder (holding ``metadata/`` and ``data/``).
        split: the split (see :func:`find_metadata`), or a metadata file's path.
        image_scale: ``"auto"`` (magnify the images of 7-Scenes scenes, see
            :data:`SEVEN_SCENES`, by :data:`SEVEN_SCENES_IMAGE_SCALE` and leave others), or
            a number applied to every image (``1.0``: none; use it for a copy whose images
            are already rescaled).
        max_points: keep at most this many points per cloud (a random subset, fixed by
            ``seed`` and the index, in the cloud's order).
        min_overlap: keep only pairs whose stated overlap is at least this.
        scene: keep only pairs of this scene.
        depth_scale: depth PNG units per metre (1000: millimetres).
        seed: seed of the point subsets.
        dtype: floating dtype of the samples.

    Raises:
        FileNotFoundError: no metadata for the split.
        UnsafePickleError: the metadata pickle holds more than plain data.
        DataFormatError: corrupt metadata.
        ValueError: bad options.

    Reading an item raises ``FileNotFoundError`` or :class:`DataFormatError` naming the
    missing or corrupt file.

    Example:
        >>> MatrDataset("/nonexistent", "train")
        Traceback (most recent call last):
        ...
        FileNotFoundError: no metadata for split 'train': tried /nonexistent/metadata/...
    """

    def __init__(
        self,
        root: str | Path,
        split: str = "train",
        *,
        image_scale: float | str = "auto",
        max_points: int | None = None,
        min_overlap: float | None = None,
        scene: str | None = None,
        depth_scale: float = 1000.0,
        seed: int = 0,
        dtype: torch.dtype = torch.float32,
    ) -> None:
        if isinstance(image_scale, str):
            if image_scale != "auto":
                raise ValueError(f"image_scale: expected 'auto' or a number, got {image_scale!r}")
        elif not (isinstance(image_scale, int | float) and image_scale > 0):
            raise ValueError(
                f"image_scale: expected 'auto' or a positive number, got {image_scale!r}"
            )
        if max_points is not None and (not isinstance(max_points, int) or max_points < 1):
            raise ValueError(f"max_points: expected an int >= 1 or None, got {max_points!r}")
        if not depth_scale > 0:
            raise ValueError(f"depth_scale: expected a positive number, got {depth_scale}")
        if not dtype.is_floating_point:
            raise ValueError(f"dtype: expected a floating dtype, got {dtype}")
        self.root = Path(root)
        self.data_dir = self.root / "data"
        split_path = Path(split)
        if split_path.suffix in (".pkl", ".json") and split_path.is_file():
            self.metadata_file = split_path
        else:
            self.metadata_file = find_metadata(self.root, split)
        entries = load_metadata(self.metadata_file)
        if scene is not None:
            entries = [e for e in entries if e["scene_name"] == scene]
        if min_overlap is not None:
            entries = [e for e in entries if e["overlap"] >= min_overlap]
        self.entries = entries
        self.image_scale = image_scale
        self.max_points = max_points
        self.depth_scale = float(depth_scale)
        self.seed = seed
        self.dtype = dtype
        self._intrinsics: dict[str, np.ndarray] = {}

    def __len__(self) -> int:
        return len(self.entries)

    def _path(self, i: int, key: str) -> Path:
        rel = self.entries[i][key]
        p = (self.data_dir / rel).resolve()
        if not p.is_relative_to(self.data_dir.resolve()):
            raise DataFormatError(
                f"metadata file {self.metadata_file}: entry {i}: {key} {rel!r} points "
                f"outside {self.data_dir}"
            )
        return p

    def intrinsics(self, scene: str) -> np.ndarray:
        """The :math:`(3, 3)` float64 intrinsics of ``scene`` (``camera-intrinsics.txt``)."""
        if scene not in self._intrinsics:
            self._intrinsics[scene] = _read_intrinsics(
                self.data_dir / scene / "camera-intrinsics.txt"
            )
        return self._intrinsics[scene]

    def _scale_for(self, scene: str) -> float:
        if self.image_scale == "auto":
            return SEVEN_SCENES_IMAGE_SCALE if scene in SEVEN_SCENES else 1.0
        return float(self.image_scale)

    def __getitem__(self, index: int) -> Sample:
        if not -len(self) <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} pairs")
        i = index % len(self)
        e = self.entries[i]
        scene = e["scene_name"]
        K = self.intrinsics(scene)
        image_path, depth_path = self._path(i, "image_file"), self._path(i, "depth_file")
        image_u8 = read_rgb_png(image_path)
        depth_raw = read_depth_png(depth_path)
        if image_u8.shape[:2] != depth_raw.shape:
            raise DataFormatError(
                f"image file {image_path} is {image_u8.shape[1]}x{image_u8.shape[0]} but depth "
                f"file {depth_path} is {depth_raw.shape[1]}x{depth_raw.shape[0]}"
            )
        depth_gt_raw = depth_raw
        if "depth_gt_file" in e:
            if not isinstance(e["depth_gt_file"], str):
                raise DataFormatError(
                    f"metadata file {self.metadata_file}: entry {i}: depth_gt_file must be a "
                    f"string, got {e['depth_gt_file']!r}"
                )
            gt_path = self._path(i, "depth_gt_file")
            depth_gt_raw = read_depth_png(gt_path)
            if depth_gt_raw.shape != depth_raw.shape:
                raise DataFormatError(
                    f"depth_gt file {gt_path} is {depth_gt_raw.shape[1]}x"
                    f"{depth_gt_raw.shape[0]} but depth file {depth_path} is "
                    f"{depth_raw.shape[1]}x{depth_raw.shape[0]}"
                )
        pts = _read_cloud(self._path(i, "cloud_file"))
        if self.max_points is not None and len(pts) > self.max_points:
            g = torch.Generator().manual_seed(int(self.seed) * 1_000_003 + i)
            keep = torch.randperm(len(pts), generator=g)[: self.max_points].sort().values
            pts = pts[keep.numpy()]
        image = image_to_tensor(image_u8, torch.float64)
        scale = self._scale_for(scene)
        if scale != 1.0:
            image = _zoom_about_centre(image, scale)
        T = e["cloud_to_image"]
        dt = self.dtype
        depth = depth_to_tensor(depth_raw, self.depth_scale, dt)
        if depth_gt_raw is not depth_raw:
            depth_gt = depth_to_tensor(depth_gt_raw, self.depth_scale, dt)
        else:
            depth_gt = depth  # real data: the one depth map serves both
        return Sample(
            image=image.to(dt),
            depth=depth,
            points=torch.from_numpy(np.ascontiguousarray(pts)).to(dt),
            K=torch.from_numpy(K).to(dt),
            R=torch.from_numpy(np.ascontiguousarray(T[:3, :3])).to(dt),
            t=torch.from_numpy(np.ascontiguousarray(T[:3, 3])).to(dt),
            overlap=float(e["overlap"]),
            scene=scene,
            name=e["image_file"],
            depth_gt=depth_gt,
        )


# --------------------------------------------------------------------------- writing


def _quantise(x: torch.Tensor, scale: float, hi: int, what: str) -> np.ndarray:
    a = x.detach().cpu().to(torch.float64).numpy() * scale
    if not np.isfinite(a).all() or a.min() < -0.5 or a.max() > hi + 0.5:
        raise ValueError(f"{what}: values outside the range the file format can hold")
    return np.round(a)


def write_matr_dataset(
    root: str | Path,
    samples: Iterable[Sample],
    split: str = "train",
    *,
    sequence: str = "seq-01",
) -> Path:
    """Write samples in the 2D3D-MATR layout, readable by :class:`MatrDataset`.

    Per sample ``k`` of a scene: ``data/<scene>/<sequence>/color_<k>.png`` (8-bit),
    ``depth_<k>.png`` (uint16 mm, the sensor's depth), ``depth_gt_<k>.png`` (the clean
    depth, written, and named by the entry's ``depth_gt_file``, only where the sample's
    ``depth_gt`` differs from its ``depth``) and ``cloud_<k>.npy`` (float32 if the points
    are float32); ``data/<scene>/camera-intrinsics.txt`` once per scene; then
    ``metadata/<split>.pkl`` (plain dicts and numpy arrays, pickle protocol 4) and its
    JSON form (:func:`convert_metadata`). Images that are multiples of 1/255 and depths that
    are multiples of 1 mm (as the synthetic generator makes them) are stored exactly, so the
    samples read back equal the samples written, except ``name``, which becomes the image
    file.

    Args:
        root: the dataset folder (created if needed).
        samples: the samples, e.g. from :func:`~diffreg_ops.data.iter_pairs`; consumed once.
        split: the split's name.
        sequence: the sequence folder inside each scene folder.

    Returns:
        The path of the metadata pickle.

    Raises:
        FileExistsError: if the split's metadata already exists under ``root``.
        ValueError: if samples of one scene have different intrinsics, a scene name is not
            a plain folder name, or values do not fit the formats (image outside [0, 1],
            depth over 65.535 m).

    Example:
        >>> import tempfile
        >>> from diffreg_ops.data import make_pairs, make_scene
        >>> root = Path(tempfile.mkdtemp())
        >>> write_matr_dataset(root, make_pairs(make_scene(0), 1, height=30, width=40)).name
        'train.pkl'
        >>> len(MatrDataset(root, "train"))
        1
    """
    root = Path(root)
    meta_dir = root / "metadata"
    for existing in (meta_dir / f"{split}.pkl", meta_dir / f"{split}.json"):
        if existing.exists():
            raise FileExistsError(f"metadata of split {split!r} already exists: {existing}")
    data_dir = root / "data"
    counts: dict[str, int] = {}
    Ks: dict[str, np.ndarray] = {}
    entries: list[dict[str, Any]] = []
    for n, s in enumerate(samples):
        scene = s.scene
        if not scene or Path(scene).name != scene or scene in (".", ".."):
            raise ValueError(f"samples[{n}].scene: {scene!r} is not a plain folder name")
        K = s.K.detach().cpu().to(torch.float64).numpy()
        if scene not in Ks:
            (data_dir / scene / sequence).mkdir(parents=True, exist_ok=True)
            np.savetxt(data_dir / scene / "camera-intrinsics.txt", K)
            Ks[scene] = K
        elif not np.array_equal(Ks[scene], K):
            raise ValueError(
                f"samples[{n}].K differs from the first intrinsics of scene {scene!r}; "
                "the layout holds one camera-intrinsics.txt per scene"
            )
        k = counts.get(scene, 0)
        counts[scene] = k + 1
        rel = f"{scene}/{sequence}"
        image = _quantise(s.image, 255.0, 255, f"samples[{n}].image").astype(np.uint8)
        depth = _quantise(s.depth, 1000.0, 65535, f"samples[{n}].depth").astype(np.uint16)
        write_rgb_png(data_dir / rel / f"color_{k:06d}.png", image.transpose(1, 2, 0))
        write_depth_png(data_dir / rel / f"depth_{k:06d}.png", depth[0])
        pts = s.points.detach().cpu().numpy()
        np.save(data_dir / rel / f"cloud_{k:06d}.npy", pts, allow_pickle=False)
        T = pose_to_matrix(s.R.detach().cpu()[None].double(), s.t.detach().cpu()[None].double())
        entry = {
            "scene_name": scene,
            "image_file": f"{rel}/color_{k:06d}.png",
            "depth_file": f"{rel}/depth_{k:06d}.png",
            "cloud_file": f"{rel}/cloud_{k:06d}.npy",
            "overlap": float(s.overlap),
            "cloud_to_image": T[0].numpy(),
        }
        if s.depth_gt is not None and not torch.equal(s.depth_gt, s.depth):
            gt = _quantise(s.depth_gt, 1000.0, 65535, f"samples[{n}].depth_gt").astype(np.uint16)
            write_depth_png(data_dir / rel / f"depth_gt_{k:06d}.png", gt[0])
            entry["depth_gt_file"] = f"{rel}/depth_gt_{k:06d}.png"
        entries.append(entry)
    meta_dir.mkdir(parents=True, exist_ok=True)
    pkl = meta_dir / f"{split}.pkl"
    pkl.write_bytes(pickle.dumps(entries, protocol=4))
    convert_metadata(pkl)
    return pkl
