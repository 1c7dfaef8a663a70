"""Aggregating per-pair results over scenes, and the evaluation protocols.

:class:`RegistrationEvaluator` collects per-pair results, averages them per scene (RRE and
RTE over the registered pairs only, as the reference), then over scenes, and prints the
table in the layout of the paper's Table 1. :class:`EvaluationProtocol` names the
definitions an evaluation follows: ours, or 2D3D-MATR's ``eval.py`` (see
:mod:`diffreg_ops.metrics`).
"""

from __future__ import annotations

import math
import sys
from collections.abc import Sequence
from typing import Literal, NamedTuple, TextIO

import torch

from .._checks import check_choice
from .pair import InvalidDepth, RotationErrorMethod

__all__ = ["EvaluationProtocol", "RegistrationEvaluator", "SceneMetrics"]

ErrorsOver = Literal["registered", "all"]
TableFormat = Literal["text", "markdown"]
ProtocolName = Literal["diffreg", "2d3dmatr"]


class EvaluationProtocol(NamedTuple):
    """The definitions an evaluation follows: keyword options of the metric functions and
    the evaluator's aggregation.

    Pass the fields to the per-pair functions (``inlier_ratio(..., invalid_depth=p.invalid_depth,
    depth_limit=p.depth_limit)``, ``patch_inlier_ratio(..., threshold=p.pir_threshold,
    pair_indices=... if p.pir_unique_pairs else None)``, ``relative_rotation_error(...,
    method=p.rre_method)``); :class:`RegistrationEvaluator` applies ``scenes_without_errors``.
    Build one with :meth:`named`.

    Attributes:
        name: ``"diffreg"`` (ours, the default) or ``"2d3dmatr"`` (the published one).
        invalid_depth: :func:`inlier_ratio`'s ``invalid_depth``.
        depth_limit: :func:`inlier_ratio`'s ``depth_limit`` (metres, or ``None``).
        pir_threshold: :func:`patch_inlier_ratio`'s ``threshold``.
        pir_unique_pairs: whether :func:`patch_inlier_ratio` gets ``pair_indices``.
        rre_method: :func:`relative_rotation_error`'s ``method``.
        scenes_without_errors: ``"skip"``: a scene where no pair registered is left out
            of the mean RRE/RTE over scenes; ``"nan"``: that mean is NaN, as in
            ``eval.py``.
    """

    name: str
    invalid_depth: InvalidDepth
    depth_limit: float | None
    pir_threshold: float
    pir_unique_pairs: bool
    rre_method: RotationErrorMethod
    scenes_without_errors: Literal["skip", "nan"]

    @classmethod
    def named(
        cls, name: ProtocolName = "diffreg", *, depth_limit: float | None = None
    ) -> EvaluationProtocol:
        """The protocol called ``name``.

        ``"diffreg"``: our definitions (IR over the pixels with valid depth, PIR as the
        share of predictions with overlap > 0.3, exact RRE, never-registered scenes left
        out of the mean RRE/RTE with a note). ``"2d3dmatr"``: 2D3D-MATR's ``eval.py``
        (invalid or too-far depths are IR outliers, with a 6 m depth limit unless
        ``depth_limit`` says otherwise; PIR over the unique predicted pairs that are
        ground-truth pairs, overlap > 0 on both sides; clipped-trace RRE; NaN RRE/RTE
        means).

        Args:
            name: ``"diffreg"`` or ``"2d3dmatr"``.
            depth_limit: override the protocol's depth limit (metres).

        Raises:
            ValueError: an unknown ``name`` or a ``depth_limit`` that is not > 0.

        Example:
            >>> EvaluationProtocol.named("2d3dmatr").depth_limit
            6.0
        """
        check_choice(name, "protocol", ProtocolName)
        if depth_limit is not None and not depth_limit > 0:
            raise ValueError(f"depth_limit: must be > 0 or None, got {depth_limit}")
        if name == "2d3dmatr":
            limit = 6.0 if depth_limit is None else float(depth_limit)
            return cls(name, "outlier", limit, 0.0, True, "clipped_trace", "nan")
        return cls(name, "exclude", depth_limit, 0.3, False, "angle", "skip")


class SceneMetrics(NamedTuple):
    """Aggregated metrics of one scene (or the mean over scenes).

    Fractions are in ``[0, 1]``; NaN where nothing was there to average (PIR never
    given, or RRE/RTE in a scene where no pair registered).
    """

    num_pairs: int
    patch_inlier_ratio: float
    inlier_ratio: float
    feature_matching_recall: float
    registration_recall: float
    rre: float
    rte: float


def _nanmean(values: Sequence[float]) -> float:
    kept = [v for v in values if not math.isnan(v)]
    return sum(kept) / len(kept) if kept else math.nan


def _mean(values: Sequence[float]) -> float:
    return sum(values) / len(values) if values else math.nan


_Row = tuple[float, float, float, float, float]  # PIR, IR, RMSE, RRE, RTE of one pair


class RegistrationEvaluator:
    """Collects per-pair results, averages them per scene, then over scenes.

    Per scene: PIR and IR are the means over its pairs; FMR the fraction with
    IR :math:`\\ge` ``fmr_threshold``; RR the fraction with RMSE :math:`<`
    ``rmse_threshold``; RRE and RTE the means over the **registered** pairs (RMSE below
    the threshold), as the reference evaluation does (``errors_over="all"`` averages them
    over every pair with finite errors instead). Over scenes: the mean of the per-scene
    values. A scene where no pair registered has no RRE/RTE: under our protocol it is
    left out of their mean over scenes, under ``protocol="2d3dmatr"`` that mean is NaN,
    as ``eval.py`` computes it; either way :meth:`table` says so under the table. PIR is
    averaged over the scenes that were given one.

    The per-pair values are computed by the metric functions of :mod:`diffreg_ops.metrics`;
    pass them the options of :attr:`protocol` (see :class:`EvaluationProtocol`).

    Args:
        fmr_threshold: inlier-ratio threshold of FMR (0.1).
        rmse_threshold: RMSE threshold of RR in metres (0.1).
        errors_over: ``"registered"`` or ``"all"`` (not with ``protocol="2d3dmatr"``).
        protocol: ``"diffreg"`` (ours), ``"2d3dmatr"`` (the published definitions), or an
            :class:`EvaluationProtocol`.
        depth_limit: override the protocol's IR depth limit (metres; with a protocol name).

    Raises:
        ValueError: an unknown ``errors_over`` or ``protocol``, ``errors_over="all"``
            with the 2D3D-MATR protocol, or a bad ``depth_limit``.

    Example:
        >>> ev = RegistrationEvaluator()
        >>> ev.add("chess", inlier_ratio=torch.tensor([0.5, 0.05]), rmse=torch.tensor([0.02, 0.3]),
        ...        rre=torch.tensor([1.0, 20.0]), rte=torch.tensor([0.03, 0.5]))
        >>> ev.add("fire", inlier_ratio=0.4, rmse=0.05, rre=2.0, rte=0.05)
        >>> s = ev.summary()
        >>> s.num_pairs, s.registration_recall, s.rre
        (3, 0.75, 1.5)
        >>> print(ev.table())  # doctest: +NORMALIZE_WHITESPACE
        Metric     chess  fire   Mean
        Pairs          2     1      3
        PIR (%)        -     -      -
        IR (%)      27.5  40.0   33.8
        FMR (%)     50.0 100.0   75.0
        RR (%)      50.0 100.0   75.0
        RRE (deg)   1.00  2.00   1.50
        RTE (m)    0.030 0.050  0.040
        >>> ev = RegistrationEvaluator(protocol="2d3dmatr")
        >>> ev.add("chess", inlier_ratio=0.5, rmse=0.02, rre=1.0, rte=0.03)
        >>> ev.add("fire", inlier_ratio=0.05, rmse=0.3, rre=20.0, rte=0.5)
        >>> print(ev.table())  # doctest: +NORMALIZE_WHITESPACE
        Metric     chess  fire  Mean
        Pairs          1     1     2
        PIR (%)        -     -     -
        IR (%)      50.0   5.0  27.5
        FMR (%)    100.0   0.0  50.0
        RR (%)     100.0   0.0  50.0
        RRE (deg)   1.00   nan   nan
        RTE (m)    0.030   nan   nan
        RRE/RTE: nan: no pair registered in fire; eval.py's mean over scenes is then nan too
    """

    def __init__(
        self,
        *,
        fmr_threshold: float = 0.1,
        rmse_threshold: float = 0.1,
        errors_over: ErrorsOver = "registered",
        protocol: ProtocolName | EvaluationProtocol = "diffreg",
        depth_limit: float | None = None,
    ) -> None:
        check_choice(errors_over, "errors_over", ErrorsOver)
        if isinstance(protocol, EvaluationProtocol):
            if depth_limit is not None:
                raise ValueError("depth_limit: give it to EvaluationProtocol.named, not here")
            self.protocol = protocol
        else:
            self.protocol = EvaluationProtocol.named(protocol, depth_limit=depth_limit)
        if self.protocol.scenes_without_errors == "nan" and errors_over != "registered":
            raise ValueError(
                f"errors_over: the {self.protocol.name!r} protocol averages RRE/RTE over the "
                f"registered pairs; got {errors_over!r}"
            )
        self.fmr_threshold = fmr_threshold
        self.rmse_threshold = rmse_threshold
        self.errors_over = errors_over
        self._pairs: dict[str, list[_Row]] = {}

    def reset(self) -> None:
        """Forget every pair added so far."""
        self._pairs.clear()

    def add(
        self,
        scene: str | Sequence[str],
        *,
        inlier_ratio: float | torch.Tensor | Sequence[float],
        rmse: float | torch.Tensor | Sequence[float],
        rre: float | torch.Tensor | Sequence[float],
        rte: float | torch.Tensor | Sequence[float],
        patch_inlier_ratio: float | torch.Tensor | Sequence[float] | None = None,
    ) -> None:
        """Add the results of one pair or of a batch of pairs.

        Args:
            scene: the scene name of all the pairs, or a sequence of :math:`P` names.
            inlier_ratio: :math:`(P,)` per-pair IR (a float for one pair).
            rmse: :math:`(P,)` per-pair RMSE in metres (NaN/inf = failed).
            rre: :math:`(P,)` per-pair RRE in degrees.
            rte: :math:`(P,)` per-pair RTE in metres.
            patch_inlier_ratio: optional :math:`(P,)` per-pair PIR.

        Raises:
            ValueError: the values do not all have :math:`P` entries.
        """
        columns = {
            "inlier_ratio": _as_floats(inlier_ratio),
            "rmse": _as_floats(rmse),
            "rre": _as_floats(rre),
            "rte": _as_floats(rte),
        }
        n = len(columns["inlier_ratio"])
        pir = [math.nan] * n if patch_inlier_ratio is None else _as_floats(patch_inlier_ratio)
        columns["patch_inlier_ratio"] = pir
        names = [scene] * n if isinstance(scene, str) else list(scene)
        for key, col in columns.items():
            if len(col) != len(names):
                raise ValueError(
                    f"{key}: expected {len(names)} values (one per pair), got {len(col)}"
                )
        for i, name in enumerate(names):
            row = (
                pir[i],
                columns["inlier_ratio"][i],
                columns["rmse"][i],
                columns["rre"][i],
                columns["rte"][i],
            )
            self._pairs.setdefault(str(name), []).append(row)

    def scenes(self) -> list[str]:
        """The scene names, in the order they were first added."""
        return list(self._pairs)

    def _scene(self, rows: list[_Row]) -> SceneMetrics:
        pir = _nanmean([r[0] for r in rows])
        ir = [r[1] for r in rows]
        registered = [r[2] < self.rmse_threshold for r in rows]
        if self.errors_over == "registered":
            err_rows = [r for r, ok in zip(rows, registered, strict=True) if ok]
        else:
            err_rows = [r for r in rows if math.isfinite(r[3]) and math.isfinite(r[4])]
        return SceneMetrics(
            num_pairs=len(rows),
            patch_inlier_ratio=pir,
            inlier_ratio=sum(ir) / len(ir),
            feature_matching_recall=sum(v >= self.fmr_threshold for v in ir) / len(ir),
            registration_recall=sum(registered) / len(rows),
            rre=_nanmean([r[3] for r in err_rows]),
            rte=_nanmean([r[4] for r in err_rows]),
        )

    def per_scene(self) -> dict[str, SceneMetrics]:
        """Aggregated metrics of every scene."""
        return {name: self._scene(rows) for name, rows in self._pairs.items()}

    def summary(self) -> SceneMetrics:
        """The mean of the per-scene metrics (``num_pairs`` is the total).

        RRE/RTE: under the ``"2d3dmatr"`` protocol NaN when a scene has none (no pair
        registered), as ``eval.py`` computes it; otherwise the mean over the scenes that
        have them. :meth:`scenes_without_errors` names those scenes.

        Raises:
            ValueError: no pair has been added.
        """
        scenes = list(self.per_scene().values())
        if not scenes:
            raise ValueError("RegistrationEvaluator: no pair has been added")
        errors = _mean if self.protocol.scenes_without_errors == "nan" else _nanmean
        return SceneMetrics(
            num_pairs=sum(s.num_pairs for s in scenes),
            patch_inlier_ratio=_nanmean([s.patch_inlier_ratio for s in scenes]),
            inlier_ratio=_mean([s.inlier_ratio for s in scenes]),
            feature_matching_recall=_mean([s.feature_matching_recall for s in scenes]),
            registration_recall=_mean([s.registration_recall for s in scenes]),
            rre=errors([s.rre for s in scenes]),
            rte=errors([s.rte for s in scenes]),
        )

    def registration_recall_interval(
        self, confidence: float = 0.95, resamples: int = 2000, seed: int = 0
    ) -> tuple[float, float]:
        """A bootstrap interval of :meth:`summary`'s registration recall, over pairs.

        Each resample draws, within every scene, as many of its pairs as it has, with
        replacement, and takes the mean over scenes of their RR (the summary's
        definition); the interval is the central ``confidence`` share of the resamples.
        On 100 pairs at RR 75 % it is about +-8 points wide.

        Args:
            confidence: in ``(0, 1)``.
            resamples: bootstrap resamples (>= 1).
            seed: the draws' seed.

        Returns:
            ``(low, high)``, fractions in ``[0, 1]``.

        Raises:
            ValueError: no pair added, or ``confidence`` / ``resamples`` out of range.

        Example:
            >>> ev = RegistrationEvaluator()
            >>> ev.add("a", inlier_ratio=[0.2] * 4, rmse=[0.05, 0.05, 0.05, 0.5],
            ...        rre=[1.0] * 4, rte=[0.1] * 4)
            >>> low, high = ev.registration_recall_interval()
            >>> 0.0 <= low <= 0.75 <= high <= 1.0
            True
        """
        return self._bootstrap_recall(None, confidence, resamples, seed)

    def registration_recall_difference(
        self,
        other: RegistrationEvaluator,
        confidence: float = 0.95,
        resamples: int = 2000,
        seed: int = 0,
    ) -> tuple[float, float, float]:
        """This evaluator's RR minus ``other``'s on the same pairs, with a paired interval.

        For comparing two models (an ablation) on one held-out set: each resample draws
        the same pairs for both, as :meth:`registration_recall_interval` draws them, so
        the pairs that both register or both miss do not widen the interval. The
        difference is outside the noise when the interval excludes 0.

        Args:
            other: an evaluator that has seen the same scenes, with as many pairs each, in
                the same order.
            confidence: in ``(0, 1)``.
            resamples: bootstrap resamples (>= 1).
            seed: the draws' seed.

        Returns:
            ``(difference, low, high)``, fractions in ``[-1, 1]``.

        Raises:
            ValueError: no pair added, scenes or pair counts that differ from ``other``'s,
                or ``confidence`` / ``resamples`` out of range.

        Example:
            >>> a, b = RegistrationEvaluator(), RegistrationEvaluator()
            >>> a.add("s", inlier_ratio=[0.2] * 4, rmse=[0.05] * 4, rre=[1.0] * 4, rte=[0.1] * 4)
            >>> b.add("s", inlier_ratio=[0.2] * 4, rmse=[0.05, 0.5, 0.5, 0.5],
            ...       rre=[1.0] * 4, rte=[0.1] * 4)
            >>> diff, low, high = a.registration_recall_difference(b)
            >>> diff, 0.0 < low <= diff <= high
            (0.75, True)
        """
        sizes = {k: len(v) for k, v in self._pairs.items()}
        theirs = {k: len(v) for k, v in other._pairs.items()}
        if sizes != theirs:
            raise ValueError(
                "other: expected the same scenes with as many pairs each "
                f"({len(sizes)} scenes, {sum(sizes.values())} pairs here; "
                f"{len(theirs)} scenes, {sum(theirs.values())} pairs there)"
            )
        diff = self.summary().registration_recall - other.summary().registration_recall
        lo, hi = self._bootstrap_recall(other, confidence, resamples, seed)
        return diff, lo, hi

    def _bootstrap_recall(
        self,
        other: RegistrationEvaluator | None,
        confidence: float,
        resamples: int,
        seed: int,
    ) -> tuple[float, float]:
        """The central interval of RR (minus ``other``'s on the same draws), resampled
        within scenes."""
        if not 0 < confidence < 1:
            raise ValueError(f"confidence: expected in (0, 1), got {confidence!r}")
        if resamples < 1:
            raise ValueError(f"resamples: expected >= 1, got {resamples!r}")
        if not self._pairs:
            raise ValueError("RegistrationEvaluator: no pair has been added")
        gen = torch.Generator().manual_seed(seed)
        total = torch.zeros(resamples, dtype=torch.float64)
        for name, rows in self._pairs.items():
            ok = self._registered(rows)
            if other is not None:
                ok = ok - other._registered(other._pairs[name])
            draw = torch.randint(0, len(rows), (resamples, len(rows)), generator=gen)
            total += ok[draw].mean(dim=1)
        rr = total / len(self._pairs)
        tail = (1 - confidence) / 2
        q = torch.quantile(rr, torch.tensor([tail, 1 - tail], dtype=torch.float64))
        return float(q[0]), float(q[1])

    def _registered(self, rows: list[_Row]) -> torch.Tensor:
        return torch.tensor([r[2] < self.rmse_threshold for r in rows], dtype=torch.float64)

    def scenes_without_errors(self) -> list[str]:
        """The scenes with no RRE/RTE (no registered pair, or, with ``errors_over="all"``,
        no pair with finite errors)."""
        return [n for n, m in self.per_scene().items() if math.isnan(m.rre) or math.isnan(m.rte)]

    def table(self, *, fmt: TableFormat = "text") -> str:
        """The results as a table: metrics as rows; the scenes, then the mean, as columns.

        Fractions are printed in percent with one decimal, RRE in degrees with two and
        RTE in metres with three; ``-`` where there is nothing to show (PIR never given,
        RRE/RTE of a scene without registered pairs under our protocol), ``nan`` where the
        ``"2d3dmatr"`` protocol's value is NaN. When a scene has no RRE/RTE, a line under
        the table names it and says what the mean over scenes did with it.

        Args:
            fmt: ``"text"`` (aligned columns) or ``"markdown"``.

        Raises:
            ValueError: an unknown ``fmt``, or no pair has been added.
        """
        check_choice(fmt, "fmt", TableFormat)
        columns = {**self.per_scene(), "Mean": self.summary()}
        nan_shown = self.protocol.scenes_without_errors == "nan"
        specs = [
            ("Pairs", "num_pairs", "{:d}", 1.0),
            ("PIR (%)", "patch_inlier_ratio", "{:.1f}", 100.0),
            ("IR (%)", "inlier_ratio", "{:.1f}", 100.0),
            ("FMR (%)", "feature_matching_recall", "{:.1f}", 100.0),
            ("RR (%)", "registration_recall", "{:.1f}", 100.0),
            ("RRE (deg)", "rre", "{:.2f}", 1.0),
            ("RTE (m)", "rte", "{:.3f}", 1.0),
        ]
        header = ["Metric", *columns]
        body = []
        for label, field, form, scale in specs:
            cells = [label]
            missing = "nan" if nan_shown and field in ("rre", "rte") else "-"
            for m in columns.values():
                v = getattr(m, field)
                if isinstance(v, int):
                    cells.append(form.format(v))
                else:
                    cells.append(missing if math.isnan(v) else form.format(v * scale))
            body.append(cells)
        notes = self._notes()
        if fmt == "markdown":
            lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
            lines += ["| " + " | ".join(row) + " |" for row in body]
            return "\n".join(lines + (["", *notes] if notes else []))
        widths = [max(len(r[i]) for r in [header, *body]) for i in range(len(header))]

        def line(cells: list[str]) -> str:
            first = cells[0].ljust(widths[0])
            rest = [c.rjust(w) for c, w in zip(cells[1:], widths[1:], strict=True)]
            return " ".join([first, *rest])

        return "\n".join([line(r) for r in [header, *body]] + notes)

    def _notes(self) -> list[str]:
        missing = self.scenes_without_errors()
        if not missing:
            return []
        names = ", ".join(missing)
        why = "no pair registered" if self.errors_over == "registered" else "no finite errors"
        if self.protocol.scenes_without_errors == "nan":
            return [f"RRE/RTE: nan: {why} in {names}; eval.py's mean over scenes is then nan too"]
        return [f"RRE/RTE: {why} in {names}; the mean is over the other scenes"]

    def print_table(self, *, fmt: TableFormat = "text", file: TextIO | None = None) -> None:
        """Print :meth:`table` (to ``file``, default standard output)."""
        print(self.table(fmt=fmt), file=sys.stdout if file is None else file)


def _as_floats(x: float | torch.Tensor | Sequence[float]) -> list[float]:
    if isinstance(x, torch.Tensor):
        return [float(v) for v in x.detach().reshape(-1).tolist()]
    if isinstance(x, int | float):
        return [float(x)]
    return [float(v) for v in x]
