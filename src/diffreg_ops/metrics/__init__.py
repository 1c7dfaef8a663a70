r"""Registration metrics of image-to-point-cloud registration, as the reference code computes them.

Per image/cloud pair:

* **IR** (:func:`inlier_ratio`): fraction of the predicted correspondences (point
  :math:`p`, pixel :math:`(u, v)` with depth :math:`z`) with
  :math:`\|R_{gt} p + t_{gt} - z K^{-1}(u, v, 1)^\top\| < 5` cm. Pixels without a valid
  depth (:math:`\le 0` or not finite) are excluded from both counts (the published
  ``eval.py`` back-projects them to the camera centre: outliers, unless the point lies
  within 5 cm of the camera centre).
* **FMR** (:func:`feature_matching_recall`): fraction of pairs with IR :math:`\ge` 10 %.
* **PIR** (:func:`patch_inlier_ratio`): fraction of the predicted patch pairs whose
  overlap is :math:`>` 0.3.
* **RMSE** (:func:`registration_rmse`) over the whole input cloud,
  :math:`\sqrt{\mathrm{mean}\,\|T_{gt} p - T_{est} p\|^2}`, and **RR**
  (:func:`registration_recall`): fraction of pairs with RMSE :math:`<` 10 cm.
* **RRE** (:func:`relative_rotation_error`, degrees) and **RTE**
  (:func:`relative_translation_error`, metres).

:class:`RegistrationEvaluator` collects per-pair results, averages them per scene (RRE and
RTE over the registered pairs only, as the reference), then over scenes, and prints the
table in the layout of the paper's Table 1 (metrics as rows, scenes as columns, then the
mean).

The definitions above are ours. ``RegistrationEvaluator(protocol="2d3dmatr")`` and the
keyword options it lists in :class:`EvaluationProtocol` reproduce the published ones
(2D3D-MATR's ``eval.py`` on its ``vision3d`` library, whose numbers the papers' tables
report): pixels without valid depth, or deeper than the dataset's depth limit, count as
outliers in IR; PIR is the share of the *unique* predicted patch pairs that are
ground-truth pairs (overlap :math:`> 0` on both sides); RRE is the arccos of the clipped
trace; RRE/RTE of a scene where no pair registered are NaN, and so is their mean over
scenes (reported with a note, never averaged away).

* :mod:`~diffreg_ops.metrics.pair`: the per-pair metric functions.
* :mod:`~diffreg_ops.metrics.evaluator`: :class:`RegistrationEvaluator`,
  :class:`SceneMetrics` and :class:`EvaluationProtocol`.
"""

from .evaluator import EvaluationProtocol, RegistrationEvaluator, SceneMetrics
from .pair import (
    feature_matching_recall,
    inlier_ratio,
    patch_inlier_ratio,
    registration_recall,
    registration_rmse,
    relative_rotation_error,
    relative_translation_error,
)

__all__ = [
    "EvaluationProtocol",
    "RegistrationEvaluator",
    "SceneMetrics",
    "feature_matching_recall",
    "inlier_ratio",
    "patch_inlier_ratio",
    "registration_recall",
    "registration_rmse",
    "relative_rotation_error",
    "relative_translation_error",
]
