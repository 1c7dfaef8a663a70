"""The command line, the README's two commands and .ci/run agree."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from diffreg_ops.cli import main
from diffreg_ops.models.train import shipped_data_config

ROOT = Path(__file__).resolve().parents[1]


def test_demo_runs_and_reports(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    import diffreg_ops.demo as demo

    drawn = []
    original = demo.demo_figure

    def spy(*args, **kwargs):  # type: ignore[no-untyped-def]
        drawn.append(original(*args, **kwargs))
        return drawn[-1]

    monkeypatch.setattr(demo, "demo_figure", spy)
    png = tmp_path / "demo.png"
    assert main(["demo", "--batch", "1", "--out", str(png)]) == 0
    out = capsys.readouterr().out
    assert "diffreg_ops demo" in out and "time:" in out
    # the defaults are the shipped config's: the size and density its checkpoint runs at
    shipped = shipped_data_config()
    size, points = f"{shipped.height}x{shipped.width}", f"{shipped.num_points} points per cloud"
    assert size in out.splitlines()[0] and points in out.splitlines()[0]
    assert "model input: RGB" in out.splitlines()[1]  # the first lines say what it sees
    for name in ("IR ", "FMR ", "RR ", "RRE ", "RTE "):
        assert name in out
    from PIL import Image

    (figure,) = drawn
    panel = shipped.width * demo.figure_scale(shipped.width)
    with Image.open(png) as im:  # image | cloud | cloud under the predicted pose, labelled
        assert im.size[::-1] == figure.image.shape[:2] and im.size[0] == 3 * panel
    texts = [t.text for t in figure.texts]
    # the figure says what the model saw and the pair's RMSE, as the report prints them
    assert "The model saw RGB-D" in texts[0]
    rmse = re.search(r"pair 0: RMSE (\d+\.\d) cm", out)
    assert rmse is not None and texts[1].startswith(f"pair 0: RMSE {rmse.group(1)} cm")
    assert texts[2:5] == list(demo.PANEL_TITLES)


def test_demo_figure_titles_every_panel_and_has_a_legend() -> None:
    import numpy as np

    from diffreg_ops.demo import PANEL_TITLES, demo_figure

    rng = np.random.default_rng(0)
    rows = [rng.integers(0, 256, (90, 3 * 400, 3), dtype=np.uint8) for _ in range(2)]
    fig = demo_figure(rows, ["pair 0: RMSE 3.0 cm", "pair 1: RMSE 25.0 cm"], "input: RGB")
    texts = {t.text: t.box for t in fig.texts}
    assert fig.texts[0].text == "input: RGB" and fig.image.shape[1] == 1200
    # the rows are pasted unchanged; each under its caption and a title over each panel
    height = fig.image.shape[0]
    starts = [
        next(y for y in range(height) if (fig.image[y : y + 90] == row).all()) for row in rows
    ]
    above = texts["input: RGB"][3]  # the bottom of what comes before
    for r, caption in enumerate(("pair 0: RMSE 3.0 cm", "pair 1: RMSE 25.0 cm")):
        assert above <= texts[caption][1] and texts[caption][3] <= starts[r]
        titles = [t for t in fig.texts if t.text in PANEL_TITLES][3 * r : 3 * r + 3]
        assert [t.text for t in titles] == list(PANEL_TITLES)
        for k, t in enumerate(titles):
            left, top, right, bottom = t.box
            assert 400 * k <= left < right <= 400 * (k + 1)  # inside its panel's columns
            assert texts[caption][3] <= top < bottom <= starts[r]  # between caption and panel
            assert (fig.image[top:bottom, left:right] < 128).any()  # and drawn there
        above = starts[r] + 90
    legend = [t for t in fig.texts if t.text.startswith(("green:", "red:"))]
    assert len(legend) == 2 and all(t.box[1] >= above for t in legend)
    assert any("depth" in t.text for t in fig.texts[-3:])
    with pytest.raises(ValueError, match="captions"):
        demo_figure(rows, ["one caption"], "input")
    with pytest.raises(ValueError, match="rows"):
        demo_figure([], [], "input")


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


def test_the_shipped_demo_registers_both_pairs_on_the_learnt_path(tmp_path: Path) -> None:
    from diffreg_ops.demo import run_demo
    from diffreg_ops.models import load_pretrained

    cfg = load_pretrained().config
    assert cfg.coarse_verify == 0 and not cfg.fine_verify  # no 3-D fit gives the pose
    res = run_demo(out=tmp_path / "demo.png")  # the defaults: what `diffreg-ops demo` runs
    assert res["rr"] == 1.0 and res["converged"] == 1.0
    # the figure's correspondences (the pose's inliers) are right more often than the
    # matches at large (37 % against an IR of 21 % on the shipped checkpoint)
    assert res["inliers_correct"] > max(0.3, res["ir"])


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
