"""The command line, the README's two commands and .ci/run agree."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from diffreg_ops.cli import main

ROOT = Path(__file__).resolve().parents[1]


def test_demo_runs_and_reports(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    png = tmp_path / "demo.png"
    assert main(["demo", "--batch", "1", "--out", str(png)]) == 0
    out = capsys.readouterr().out
    assert "diffreg_ops demo" in out and "time:" in out
    assert "model input: RGB" in out.splitlines()[1]  # the first lines say what it sees
    for name in ("IR ", "FMR ", "RR ", "RRE ", "RTE "):
        assert name in out
    from PIL import Image

    with Image.open(png) as im:  # image | cloud | cloud under the predicted pose
        assert im.size == (3 * 160 * 3, 120 * 3)


def test_demo_returns_the_metrics_it_printed(capsys: pytest.CaptureFixture[str]) -> None:
    from diffreg_ops.demo import run_demo

    res = run_demo(batch=1, seed=1, out=None)
    assert set(res) == {"ir", "fmr", "rr", "rre_deg", "rte_m", "converged", "seconds"}
    assert 0.0 <= res["ir"] <= 1.0 and res["rr"] in (0.0, 1.0) and res["seconds"] > 0
    out = capsys.readouterr().out
    assert f"IR  (inlier ratio, 5 cm):        {100 * res['ir']:.1f} %" in out
    assert f"FMR (IR >= 10 %):                {100 * res['fmr']:.1f} %" in out
    assert f"RR  (RMSE < 10 cm):              {100 * res['rr']:.1f} %" in out
    assert f"RRE (registered pairs):          {res['rre_deg']:.2f} deg" in out
    assert f"RTE (registered pairs):          {100 * res['rte_m']:.1f} cm" in out


def test_the_shipped_demo_registers_both_pairs_with_mostly_correct_inliers(
    tmp_path: Path,
) -> None:
    from diffreg_ops.demo import run_demo

    res = run_demo(out=tmp_path / "demo.png")  # the defaults: what `diffreg-ops demo` runs
    assert res["rr"] == 1.0 and res["converged"] == 1.0
    assert res["inliers_correct"] > 0.5  # the figure's correspondences: mostly green


def test_bench_without_benchmarks_folder_fails_clearly(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["bench", "--dir", str(tmp_path)]) == 2
    assert "no benchmarks/bm_*.py" in capsys.readouterr().err


def _readme_commands() -> list[str]:
    head = (ROOT / "README.md").read_text().splitlines()[:25]
    return [ln.strip() for ln in head if ln.strip().startswith("pip install")]


def test_readme_starts_with_install_and_run_commands() -> None:
    cmds = _readme_commands()
    assert any("diffreg-ops demo" in c for c in cmds)
    assert any("pytest" in c for c in cmds)


def test_ci_runs_exactly_the_readme_test_command() -> None:
    test_cmd = next(c for c in _readme_commands() if "pytest" in c)
    ci = (ROOT / ".ci" / "run").read_text()
    assert test_cmd in ci
    assert not re.search(r"\|\|\s*true", ci)
