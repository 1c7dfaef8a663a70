"""Reading checkpoint files so that a damaged one gives one clear error; the log on resume.

Used by the trainers (resume), :func:`~diffreg_ops.models.load_checkpoint` and
:func:`~diffreg_ops.models.load_trained_prior`. A truncated or corrupt file otherwise
surfaces as whatever the reader happened to trip over (torch's zip reader, an
``EOFError``, a ``KeyError`` from the unpickler, a safetensors header error), none of which
names the file; :class:`CheckpointError` does, and subclasses :class:`ValueError`, so the
CLI's ``except ValueError`` turns it into one line and exit status 2.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import torch

__all__ = ["CheckpointError", "load_weights", "read_checkpoint", "truncate_log"]


class CheckpointError(ValueError):
    """A file is not a readable checkpoint: truncated, corrupt, or of another kind.

    Subclasses :class:`ValueError`. The message starts with the file's path.
    """


def read_checkpoint(
    path: str | Path,
    map_location: str | torch.device = "cpu",
    keys: Iterable[str] = (),
) -> dict[str, Any]:
    """``torch.load(path, weights_only=True)`` of a dict that holds ``keys``.

    Args:
        path: the file.
        map_location: where to load the tensors.
        keys: entries the checkpoint must have.

    Returns:
        The loaded dict.

    Raises:
        FileNotFoundError: no such file.
        CheckpointError: the file cannot be read by ``torch.load`` (truncated, corrupt,
            not written by ``torch.save``), or it is not a dict holding ``keys``.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint: no such file {path}")
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except OSError:
        raise  # permissions and the like: their own message is the clear one
    except Exception as exc:  # the readers raise RuntimeError, EOFError, KeyError, ...
        raise CheckpointError(
            f"{path}: not a readable checkpoint (truncated, corrupt, or not written by "
            f"torch.save; {path.stat().st_size} bytes)"
        ) from exc
    missing = [k for k in keys if not isinstance(state, dict) or k not in state]
    if missing:
        raise CheckpointError(
            f"{path}: not a readable checkpoint of this kind (no {', '.join(missing)})"
        )
    return state


def load_weights(module: torch.nn.Module, weights: Any, path: str | Path, what: str) -> None:
    """``module.load_state_dict(weights)``, a mismatch reported as a :class:`CheckpointError`.

    Args:
        module: the module to fill.
        weights: its state dict, from the checkpoint.
        path: the checkpoint (for the message).
        what: what the weights should match (for the message).

    Raises:
        CheckpointError: the weights do not fit ``module``.
    """
    try:
        module.load_state_dict(weights)
    except (RuntimeError, TypeError, AttributeError) as exc:
        lines = str(exc).strip().splitlines()  # torch's first line only says "Error(s) in"
        detail = (lines[1] if len(lines) > 1 else lines[0] if lines else "").strip()
        if len(detail) > 160:
            detail = detail[:157] + "..."
        raise CheckpointError(f"{path}: its weights do not match {what} ({detail})") from exc


def truncate_log(path: str | Path, step: int) -> int:
    """Cut a ``log.jsonl`` back to the lines of steps ``<= step`` (the checkpoint's).

    A run killed after its last checkpoint has logged steps that the resumed run repeats;
    without this they would appear twice. Lines that are not JSON objects with a ``step``
    (a line cut off by the kill) go too.

    Args:
        path: the log; a missing file is left missing.
        step: the step training resumes from (0: the log is emptied).

    Returns:
        The number of lines removed.
    """
    path = Path(path)
    if not path.is_file():
        return 0
    lines = path.read_text().splitlines(keepends=True)
    keep = [ln for ln in lines if _logged_step(ln) <= step]
    if len(keep) != len(lines):
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text("".join(ln if ln.endswith("\n") else ln + "\n" for ln in keep))
        os.replace(tmp, path)
    return len(lines) - len(keep)


def _logged_step(line: str) -> float:
    """The ``step`` of a log line; infinity for a line without one (it is dropped)."""
    try:
        entry = json.loads(line)
    except ValueError:
        return math.inf
    step = entry.get("step") if isinstance(entry, dict) else None
    return step if isinstance(step, int) else math.inf
