"""The metadata of the 2D3D-MATR layout: find it, load it safely, convert it to JSON.

2D3D-MATR keeps a split's pairs in ``root/metadata/<split>.pkl`` (7-Scenes:
``<split>-full.pkl``): a list with one dict per pair (see :mod:`diffreg_ops.data.matr`).
A pickle can run any code when loaded, so :func:`load_metadata` reads it with a restricted
unpickler that admits only plain containers, numbers, strings and numpy arrays and refuses
anything else (:class:`~diffreg_ops.data.UnsafePickleError`) before it runs.
:func:`convert_metadata` writes the same metadata as JSON plus a ``.npy`` of the matrices,
which :class:`~diffreg_ops.data.MatrDataset` prefers when present.
"""

from __future__ import annotations

import importlib
import json
import pickle
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from ._io import DataFormatError, UnsafePickleError

__all__ = ["convert_metadata", "find_metadata", "load_metadata"]

_REQUIRED = ("scene_name", "image_file", "depth_file", "cloud_file", "overlap", "cloud_to_image")
_JSON_FORMAT = "diffreg_ops.matr-metadata"
_JSON_VERSION = 1

# --------------------------------------------------------------------------- safe pickles


def _numpy_core(sub: str) -> Any:
    try:
        return importlib.import_module(f"numpy._core.{sub}")
    except ImportError:  # numpy < 2
        return importlib.import_module(f"numpy.core.{sub}")


def _safe_globals() -> dict[tuple[str, str], Any]:
    import builtins
    import codecs

    multiarray = _numpy_core("multiarray")
    numeric = _numpy_core("numeric")
    allowed: dict[tuple[str, str], Any] = {
        ("numpy", "ndarray"): np.ndarray,
        ("numpy", "dtype"): np.dtype,
        ("_codecs", "encode"): codecs.encode,  # bytes in protocol 0-2 pickles
    }
    for core in ("numpy.core", "numpy._core"):
        allowed[(f"{core}.multiarray", "_reconstruct")] = multiarray._reconstruct
        allowed[(f"{core}.multiarray", "scalar")] = multiarray.scalar
        if hasattr(numeric, "_frombuffer"):  # protocol 5 arrays
            allowed[(f"{core}.numeric", "_frombuffer")] = numeric._frombuffer
    for mod in ("builtins", "__builtin__"):
        for name in ("set", "frozenset", "complex", "bytearray"):
            allowed[(mod, name)] = getattr(builtins, name)
    return allowed


class _RestrictedUnpickler(pickle.Unpickler):
    """Resolves only the globals plain data needs; refuses every other one."""

    def __init__(self, file: BinaryIO, path: Path) -> None:
        super().__init__(file)
        self._path = path
        self._allowed = _safe_globals()

    def find_class(self, module: str, name: str) -> Any:
        obj = self._allowed.get((module, name))
        if obj is None:
            raise UnsafePickleError(
                f"metadata file {self._path}: refused to load: the pickle asks for "
                f"'{module}.{name}', which is not a plain container, number, string or "
                "numpy array (a pickle can run code when loaded; nothing of this one ran)"
            )
        return obj

    def persistent_load(self, pid: Any) -> Any:
        raise UnsafePickleError(
            f"metadata file {self._path}: refused to load: persistent ids are not plain data"
        )


def _load_pickle(path: Path) -> Any:
    with open(path, "rb") as f:
        try:
            return _RestrictedUnpickler(f, path).load()
        except UnsafePickleError:
            raise
        except Exception as exc:  # truncated or corrupt pickles raise many types
            raise DataFormatError(
                f"metadata file {path}: not a readable pickle ({type(exc).__name__}: {exc})"
            ) from exc


# --------------------------------------------------------------------------- metadata


def find_metadata(root: str | Path, split: str) -> Path:
    """The metadata file of ``split``: ``metadata/<split>.json``, ``.pkl`` or ``-full.pkl``.

    The JSON form (:func:`convert_metadata`) is preferred when present.

    Args:
        root: the dataset folder.
        split: the split's name (``train``, ``val``, ``test``, ...).

    Returns:
        The path of the first file found.

    Raises:
        FileNotFoundError: if none exists (the message lists the files tried).

    Example:
        >>> find_metadata("/nonexistent", "test")
        Traceback (most recent call last):
        ...
        FileNotFoundError: no metadata for split 'test': tried /nonexistent/metadata/...
    """
    base = Path(root) / "metadata"
    tried = [base / f"{split}.json", base / f"{split}.pkl", base / f"{split}-full.pkl"]
    for p in tried:
        if p.is_file():
            return p
    raise FileNotFoundError(
        f"no metadata for split {split!r}: tried " + ", ".join(str(p) for p in tried)
    )


def _check_entries(entries: Any, path: Path) -> list[dict[str, Any]]:
    if not isinstance(entries, list):
        raise DataFormatError(
            f"metadata file {path}: expected a list of dicts, got {type(entries).__name__}"
        )
    for i, e in enumerate(entries):
        if not isinstance(e, dict):
            raise DataFormatError(
                f"metadata file {path}: entry {i} is a {type(e).__name__}, expected a dict"
            )
        missing = [k for k in _REQUIRED if k not in e]
        if missing:
            raise DataFormatError(f"metadata file {path}: entry {i} lacks {missing}")
        for k in ("scene_name", "image_file", "depth_file", "cloud_file"):
            if not isinstance(e[k], str):
                raise DataFormatError(
                    f"metadata file {path}: entry {i}: {k} must be a string, got {e[k]!r}"
                )
        try:
            e["overlap"] = float(e["overlap"])
            T = np.asarray(e["cloud_to_image"], dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise DataFormatError(f"metadata file {path}: entry {i}: {exc}") from exc
        if T.shape not in ((4, 4), (3, 4)) or not np.isfinite(T).all():
            raise DataFormatError(
                f"metadata file {path}: entry {i}: cloud_to_image must be a finite 4x4 "
                f"matrix, got shape {T.shape}"
            )
        e["cloud_to_image"] = T
    return entries


def load_metadata(path: str | Path) -> list[dict[str, Any]]:
    """Read a metadata file (a 2D3D-MATR pickle, or the JSON of :func:`convert_metadata`).

    Pickles are read with a restricted unpickler: only plain containers (list, tuple,
    dict, set), numbers, strings, bytes and numpy arrays / scalars / dtypes are admitted;
    any other global (a class, a function such as ``os.system``) is refused before the
    pickle can call it.

    Args:
        path: a ``.pkl`` or ``.json`` metadata file.

    Returns:
        The list of entries, each a dict with at least the keys of the layout;
        ``cloud_to_image`` as a float64 array and ``overlap`` as a float.

    Raises:
        FileNotFoundError: if the file (or the JSON's ``.npy``) is missing.
        UnsafePickleError: if the pickle asks for anything but plain data.
        DataFormatError: if the file is corrupt or its entries lack fields (the message
            names the file and the entry).

    Example:
        >>> import tempfile, pickle, numpy as np
        >>> d = Path(tempfile.mkdtemp())
        >>> entry = dict(scene_name="chess", image_file="a.png", depth_file="b.png",
        ...              cloud_file="c.npy", overlap=0.6, cloud_to_image=np.eye(4))
        >>> _ = (d / "m.pkl").write_bytes(pickle.dumps([entry]))
        >>> load_metadata(d / "m.pkl")[0]["cloud_to_image"].shape
        (4, 4)
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"metadata file not found: {p}")
    if p.suffix == ".json":
        try:
            doc = json.loads(p.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise DataFormatError(f"metadata file {p}: not valid JSON ({exc})") from exc
        if not isinstance(doc, dict) or doc.get("format") != _JSON_FORMAT:
            raise DataFormatError(f"metadata file {p}: not a {_JSON_FORMAT} document")
        entries = doc.get("entries")
        if not isinstance(entries, list):
            raise DataFormatError(f"metadata file {p}: 'entries' must be a list")
        for key, name in dict(doc.get("arrays", {})).items():
            arr_path = p.parent / str(name)
            if not arr_path.is_file():
                raise FileNotFoundError(f"array file of metadata {p} not found: {arr_path}")
            try:
                arr = np.load(arr_path, allow_pickle=False)
            except ValueError as exc:
                raise DataFormatError(f"array file {arr_path}: not a plain .npy ({exc})") from exc
            if arr.shape[:1] != (len(entries),):
                raise DataFormatError(
                    f"array file {arr_path}: expected {len(entries)} rows, got {arr.shape}"
                )
            for e, a in zip(entries, arr, strict=True):
                if isinstance(e, dict):
                    e[key] = a
        return _check_entries(entries, p)
    return _check_entries(_load_pickle(p), p)


def _to_plain(x: Any, where: str) -> Any:
    if isinstance(x, dict):
        return {str(k): _to_plain(v, f"{where}.{k}") for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_to_plain(v, where) for v in x]
    if isinstance(x, np.ndarray):
        return _to_plain(x.tolist(), where)
    if isinstance(x, np.generic):
        return x.item()
    if x is None or isinstance(x, bool | int | float | str):
        return x
    raise ValueError(f"{where}: {type(x).__name__} has no JSON form")


def convert_metadata(path: str | Path, out: str | Path | None = None) -> Path:
    """Convert a metadata pickle to the plain format: JSON plus a ``.npy`` of the matrices.

    ``<out>.json`` holds the entries (every field but ``cloud_to_image``, numpy values as
    plain numbers and lists); ``<out stem>.cloud_to_image.npy`` beside it holds the
    :math:`(M, 4, 4)` float64 matrices, loadable with ``allow_pickle=False``. The pickle
    is read with :func:`load_metadata`'s restricted unpickler.

    Args:
        path: the ``.pkl`` metadata file.
        out: the JSON file to write (default: ``path`` with the suffix ``.json``).

    Returns:
        The JSON file's path.

    Raises:
        FileNotFoundError, UnsafePickleError, DataFormatError: as :func:`load_metadata`.
        ValueError: if an entry holds a value that has no JSON form.

    Example:
        >>> import tempfile, pickle, numpy as np
        >>> d = Path(tempfile.mkdtemp())
        >>> entry = dict(scene_name="fire", image_file="a.png", depth_file="b.png",
        ...              cloud_file="c.npy", overlap=0.7, cloud_to_image=np.eye(4))
        >>> _ = (d / "test.pkl").write_bytes(pickle.dumps([entry]))
        >>> convert_metadata(d / "test.pkl").name
        'test.json'
        >>> load_metadata(d / "test.json")[0]["overlap"]
        0.7
    """
    entries = load_metadata(path)
    src = Path(path)
    dst = Path(out) if out is not None else src.with_suffix(".json")
    arr_name = f"{dst.stem}.cloud_to_image.npy"
    mats = np.zeros((len(entries), 4, 4))
    plain = []
    for i, e in enumerate(entries):
        T = e["cloud_to_image"]
        mats[i, : T.shape[0]] = T
        if T.shape[0] == 3:
            mats[i, 3, 3] = 1.0
        plain.append(
            {k: _to_plain(v, f"entry {i}: {k}") for k, v in e.items() if k != "cloud_to_image"}
        )
    dst.parent.mkdir(parents=True, exist_ok=True)
    np.save(dst.parent / arr_name, mats, allow_pickle=False)
    doc = {
        "format": _JSON_FORMAT,
        "version": _JSON_VERSION,
        "entries": plain,
        "arrays": {"cloud_to_image": arr_name},
    }
    dst.write_text(json.dumps(doc, indent=1))
    return dst
