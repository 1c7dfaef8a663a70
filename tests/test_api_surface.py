"""The public API surface: each public module's ``__all__`` equals its checked-in list.

``public_api.txt`` lists ``diffreg_ops.__all__``; ``public_api_<module>.txt`` lists
``diffreg_ops.<module>.__all__`` for the subpackages and modules with a public surface of
their own. A removed name fails here; adding one means adding it to the list, on purpose.
"""

from __future__ import annotations

import importlib
from pathlib import Path

import pytest

import diffreg_ops

_LISTS = {
    "diffreg_ops": "public_api.txt",
    "diffreg_ops.metrics": "public_api_metrics.txt",
    "diffreg_ops.data": "public_api_data.txt",
    "diffreg_ops.models": "public_api_models.txt",
}


def _listed(filename: str) -> list[str]:
    text = (Path(__file__).parent / filename).read_text()
    return [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.startswith("#")]


@pytest.mark.parametrize("module", list(_LISTS))
def test_all_matches_checked_in_list(module: str) -> None:
    mod = importlib.import_module(module)
    assert sorted(mod.__all__) == sorted(_listed(_LISTS[module]))


@pytest.mark.parametrize("module", list(_LISTS))
def test_every_public_name_exists_and_is_documented(module: str) -> None:
    mod = importlib.import_module(module)
    for name in mod.__all__:
        obj = getattr(mod, name)
        if callable(obj):
            assert obj.__doc__, f"{module}.{name} has no docstring"


def test_version_is_a_string() -> None:
    assert isinstance(diffreg_ops.__version__, str) and diffreg_ops.__version__.count(".") >= 2
