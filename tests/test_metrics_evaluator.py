"""Tests for diffreg_ops.metrics.evaluator: RegistrationEvaluator and EvaluationProtocol."""

from __future__ import annotations

import io
import math
import pickle

import numpy as np
import pytest
import torch

from diffreg_ops import metrics


def test_evaluator_per_scene_then_over_scenes() -> None:
    ev = metrics.RegistrationEvaluator()
    # scene A: 4 pairs, 3 registered; scene B: 2 pairs, 1 registered; scene C: none
    ev.add(
        "A",
        inlier_ratio=torch.tensor([0.5, 0.2, 0.05, 0.3]),
        rmse=torch.tensor([0.01, 0.05, 0.5, 0.09]),
        rre=torch.tensor([1.0, 2.0, 90.0, 3.0]),
        rte=torch.tensor([0.01, 0.02, 1.0, 0.03]),
        patch_inlier_ratio=torch.tensor([0.6, 0.4, 0.1, 0.5]),
    )
    ev.add(
        ["B", "B", "C"],
        inlier_ratio=[0.4, 0.0, 0.02],
        rmse=[0.02, math.nan, 0.3],
        rre=[4.0, math.nan, 50.0],
        rte=[0.04, math.nan, 0.6],
    )
    per = ev.per_scene()
    assert list(per) == ["A", "B", "C"]
    a = per["A"]
    assert a.num_pairs == 4
    assert a.inlier_ratio == pytest.approx(1.05 / 4)
    assert a.feature_matching_recall == pytest.approx(3 / 4)
    assert a.registration_recall == pytest.approx(3 / 4)
    assert a.rre == pytest.approx(2.0) and a.rte == pytest.approx(0.02)
    assert a.patch_inlier_ratio == pytest.approx(0.4)
    b = per["B"]
    assert (b.registration_recall, b.rre, b.rte) == (0.5, 4.0, pytest.approx(0.04))
    assert math.isnan(b.patch_inlier_ratio)
    c = per["C"]
    assert c.registration_recall == 0.0 and math.isnan(c.rre)
    s = ev.summary()
    assert s.num_pairs == 7
    assert s.registration_recall == pytest.approx((0.75 + 0.5 + 0.0) / 3)
    assert s.feature_matching_recall == pytest.approx((0.75 + 0.5 + 0.0) / 3)
    assert s.rre == pytest.approx((2.0 + 4.0) / 2)  # scene C has no registered pair
    assert s.patch_inlier_ratio == pytest.approx(0.4)
    ev_all = metrics.RegistrationEvaluator(errors_over="all")
    ev_all.add("A", inlier_ratio=[0.5, 0.2], rmse=[0.01, 0.5], rre=[1.0, 9.0], rte=[0.1, 0.3])
    assert ev_all.summary().rre == pytest.approx(5.0)


def test_evaluator_table_layout() -> None:
    ev = metrics.RegistrationEvaluator()
    ev.add("chess", inlier_ratio=0.5, rmse=0.01, rre=1.0, rte=0.01)
    ev.add("fire", inlier_ratio=0.1, rmse=0.5, rre=20.0, rte=0.5)
    text = ev.table()
    lines = text.splitlines()
    assert lines[0].split() == ["Metric", "chess", "fire", "Mean"]
    assert [ln.split("  ")[0].strip() for ln in lines[1:8]] == [
        "Pairs",
        "PIR (%)",
        "IR (%)",
        "FMR (%)",
        "RR (%)",
        "RRE (deg)",
        "RTE (m)",
    ]
    assert lines[4].split()[-3:] == ["100.0", "100.0", "100.0"]  # FMR: IR 0.1 counts
    assert lines[5].split()[-3:] == ["100.0", "0.0", "50.0"]
    assert lines[6].split()[-3:] == ["1.00", "-", "1.00"]
    # the scene left out of the mean RRE/RTE is named under the table
    assert lines[8:] == ["RRE/RTE: no pair registered in fire; the mean is over the other scenes"]
    md = ev.table(fmt="markdown")
    assert md.splitlines()[0] == "| Metric | chess | fire | Mean |"
    buf = io.StringIO()
    ev.print_table(file=buf)
    assert buf.getvalue().strip() == text
    with pytest.raises(ValueError, match="'text', 'markdown'"):
        ev.table(fmt="html")  # type: ignore[arg-type]


def test_evaluator_errors() -> None:
    ev = metrics.RegistrationEvaluator()
    with pytest.raises(ValueError, match="no pair"):
        ev.summary()
    with pytest.raises(ValueError, match="rmse: expected 2 values"):
        ev.add(["a", "b"], inlier_ratio=[0.1, 0.2], rmse=[0.1], rre=[1.0, 2.0], rte=[0.1, 0.2])
    with pytest.raises(ValueError, match="errors_over"):
        metrics.RegistrationEvaluator(errors_over="some")  # type: ignore[arg-type]
    ev.add("a", inlier_ratio=0.1, rmse=0.1, rre=1.0, rte=0.1)
    ev.reset()
    assert ev.scenes() == []


# --- the published aggregation (2D3D-MATR eval.py), restated from its docs ----------------
#
# Per scene eval.py averages RRE/RTE over the registered pairs (np.mean of nothing is NaN)
# and then averages the scenes plainly.


def _protocol_pairs(seed: int) -> list[dict[str, object]]:
    """Pairs of three scenes; the third never registers."""
    rng = np.random.default_rng(seed)
    pairs = []
    for scene, n, fail in (("chess", 5, 0.3), ("fire", 4, 0.5), ("heads", 3, 1.0)):
        for _ in range(n):
            ok = rng.random() >= fail
            rre = rng.uniform(0.5, 3.0) if ok else rng.uniform(20, 90)
            pairs.append(
                {
                    "scene": scene,
                    "ir": rng.uniform(0.0, 0.4),
                    "rmse": rng.uniform(0.01, 0.09) if ok else rng.uniform(0.2, 1.0),
                    "rre": rre,
                    "rte": rre / 50,
                    "pir": rng.uniform(0.0, 1.0),
                }
            )
    return pairs


def _published_aggregate(pairs: list[dict[str, object]]) -> dict[str, float]:
    """eval.py's aggregation: per scene, then the plain mean over scenes."""
    per: dict[str, dict[str, list[float]]] = {}
    for p in pairs:
        d = per.setdefault(
            str(p["scene"]), {k: [] for k in ("pir", "ir", "fmr", "rr", "rre", "rte")}
        )
        d["pir"].append(float(p["pir"]))  # type: ignore[arg-type]
        d["ir"].append(float(p["ir"]))  # type: ignore[arg-type]
        d["fmr"].append(float(float(p["ir"]) >= 0.1))  # type: ignore[arg-type]
        rr = float(float(p["rmse"]) < 0.1)  # type: ignore[arg-type]
        d["rr"].append(rr)
        if rr > 0:
            d["rre"].append(float(p["rre"]))  # type: ignore[arg-type]
            d["rte"].append(float(p["rte"]))  # type: ignore[arg-type]

    def mean(v: list[float]) -> float:
        return sum(v) / len(v) if v else math.nan  # np.mean([]) is nan

    keys = ("pir", "ir", "fmr", "rr", "rre", "rte")
    scenes = [{k: mean(d[k]) for k in keys} for d in per.values()]
    return {k: mean([s[k] for s in scenes]) for k in keys}


def test_evaluator_published_aggregation_and_a_scene_that_never_registers() -> None:
    pairs = _protocol_pairs(0)
    ref = _published_aggregate(pairs)
    assert math.isnan(ref["rre"]) and math.isnan(ref["rte"])  # heads never registers
    ev = metrics.RegistrationEvaluator(protocol="2d3dmatr")
    ours = metrics.RegistrationEvaluator()
    for e in (ev, ours):
        for p in pairs:
            e.add(
                str(p["scene"]),
                inlier_ratio=float(p["ir"]),  # type: ignore[arg-type]
                rmse=float(p["rmse"]),  # type: ignore[arg-type]
                rre=float(p["rre"]),  # type: ignore[arg-type]
                rte=float(p["rte"]),  # type: ignore[arg-type]
                patch_inlier_ratio=float(p["pir"]),  # type: ignore[arg-type]
            )
    s = ev.summary()
    assert s.num_pairs == 12
    for field, key in (
        ("patch_inlier_ratio", "pir"),
        ("inlier_ratio", "ir"),
        ("feature_matching_recall", "fmr"),
        ("registration_recall", "rr"),
    ):
        assert getattr(s, field) == pytest.approx(ref[key], rel=1e-12)
    assert math.isnan(s.rre) and math.isnan(s.rte)
    assert ev.scenes_without_errors() == ["heads"]
    lines = ev.table().splitlines()
    assert lines[6].split()[-2:] == ["nan", "nan"] and lines[7].split()[-2:] == ["nan", "nan"]
    assert lines[-1] == (
        "RRE/RTE: nan: no pair registered in heads; eval.py's mean over scenes is then nan too"
    )
    assert ev.table(fmt="markdown").splitlines()[-1] == lines[-1]
    # ours: the same except RRE/RTE, averaged over the two scenes that have them, and said
    so = ours.summary()
    assert so.registration_recall == s.registration_recall
    per = ev.per_scene()
    assert so.rre == pytest.approx((per["chess"].rre + per["fire"].rre) / 2)
    assert ours.table().splitlines()[-1] == (
        "RRE/RTE: no pair registered in heads; the mean is over the other scenes"
    )
    assert "nan" not in ours.table()


def test_evaluation_protocols_and_errors() -> None:
    d = metrics.EvaluationProtocol.named()
    assert (d.name, d.invalid_depth, d.depth_limit, d.pir_threshold) == (
        "diffreg",
        "exclude",
        None,
        0.3,
    )
    assert (d.pir_unique_pairs, d.rre_method, d.scenes_without_errors) == (False, "angle", "skip")
    p = metrics.EvaluationProtocol.named("2d3dmatr")
    assert (p.invalid_depth, p.depth_limit, p.rre_method) == ("outlier", 6.0, "clipped_trace")
    assert (
        metrics.RegistrationEvaluator(protocol="2d3dmatr", depth_limit=4.0).protocol.depth_limit
        == 4.0
    )
    assert metrics.RegistrationEvaluator(protocol=p).protocol is p
    with pytest.raises(ValueError, match="protocol: expected one of 'diffreg', '2d3dmatr'"):
        metrics.RegistrationEvaluator(protocol="geotransformer")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="errors_over"):
        metrics.RegistrationEvaluator(protocol="2d3dmatr", errors_over="all")
    with pytest.raises(ValueError, match="depth_limit"):
        metrics.EvaluationProtocol.named("2d3dmatr", depth_limit=0.0)
    with pytest.raises(ValueError, match="depth_limit"):
        metrics.RegistrationEvaluator(protocol=p, depth_limit=5.0)


def test_registration_recall_interval_brackets_the_recall_and_narrows_with_pairs() -> None:
    def evaluator(n: int) -> metrics.RegistrationEvaluator:
        ev = metrics.RegistrationEvaluator()
        for scene in ("a", "b"):  # 3 of 4 pairs register in each scene
            rmse = [0.05, 0.05, 0.05, 0.5] * (n // 8)
            ev.add(
                scene,
                inlier_ratio=[0.2] * len(rmse),
                rmse=rmse,
                rre=[1.0] * len(rmse),
                rte=[0.1] * len(rmse),
            )
        return ev

    small, large = evaluator(40), evaluator(800)
    lo_s, hi_s = small.registration_recall_interval()
    lo_l, hi_l = large.registration_recall_interval()
    assert lo_s < 0.75 < hi_s and lo_l < 0.75 < hi_l
    assert hi_l - lo_l < (hi_s - lo_s) / 2  # the width falls as 1/sqrt(pairs)
    # the binomial standard error: 1.96 sqrt(p (1 - p) / n) on each side
    assert abs((hi_l - lo_l) / 2 - 1.96 * (0.75 * 0.25 / 800) ** 0.5) < 0.01
    # one scene where every pair registers has no spread there
    ev = metrics.RegistrationEvaluator()
    ev.add("c", inlier_ratio=[0.2] * 3, rmse=[0.01] * 3, rre=[1.0] * 3, rte=[0.1] * 3)
    assert ev.registration_recall_interval() == (1.0, 1.0)
    with pytest.raises(ValueError, match="confidence"):
        ev.registration_recall_interval(confidence=1.0)
    with pytest.raises(ValueError, match="no pair"):
        metrics.RegistrationEvaluator().registration_recall_interval()


def _registered_as(ok: list[bool], scenes: int = 2) -> metrics.RegistrationEvaluator:
    ev = metrics.RegistrationEvaluator()
    for k in range(scenes):
        rmse = [0.05 if o else 0.5 for o in ok]
        n = len(rmse)
        ev.add(f"s{k}", inlier_ratio=[0.2] * n, rmse=rmse, rre=[1.0] * n, rte=[0.1] * n)
    return ev


def test_registration_recall_difference_is_paired() -> None:
    # 400 pairs a scene; b misses 20 of the 300 that a registers, and registers nothing else
    a = _registered_as([True] * 300 + [False] * 100)
    b = _registered_as([True] * 280 + [False] * 120)
    diff, lo, hi = a.registration_recall_difference(b)
    assert diff == pytest.approx(0.05)
    assert 0 < lo < 0.05 < hi
    # the paired standard error: sqrt(q (1 - q) / n), q = 20 / 400 the share that differ
    assert abs((hi - lo) / 2 - 1.96 * (0.05 * 0.95 / 800) ** 0.5) < 0.005
    # the unpaired intervals overlap: they cannot tell the two apart
    assert b.registration_recall_interval()[1] > a.registration_recall_interval()[0]
    # antisymmetric, and zero against itself
    d2, lo2, hi2 = b.registration_recall_difference(a)
    assert d2 == pytest.approx(-diff) and lo2 == pytest.approx(-hi) and hi2 == pytest.approx(-lo)
    assert a.registration_recall_difference(a) == (0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="other: expected the same scenes"):
        a.registration_recall_difference(_registered_as([True] * 400, scenes=1))
    with pytest.raises(ValueError, match="confidence"):
        a.registration_recall_difference(b, confidence=0.0)


def test_evaluator_survives_pickling() -> None:
    # tools/ablation.py --cache keeps evaluators on disk and pairs them with later ones
    a = _registered_as([True] * 300 + [False] * 100)
    b = pickle.loads(pickle.dumps(a))
    assert b.summary() == a.summary()
    assert b.scenes() == a.scenes()
    assert b.registration_recall_interval() == a.registration_recall_interval()
    assert a.registration_recall_difference(b) == (0.0, 0.0, 0.0)
    assert b.protocol == a.protocol and b.errors_over == a.errors_over
