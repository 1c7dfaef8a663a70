"""The reference model's hyper-parameters: :class:`ModelConfig` (the ``[model]`` table).

Architecture, loss weights and the inference settings in one dataclass; a checkpoint stores
it as a plain dict (:meth:`ModelConfig.to_dict`), so that a checkpoint loads with
``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import sys
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any, Literal

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

from .._checks import check_choice
from ..csd import Jacobian
from ..pnp import Hessian

__all__ = ["INFERENCE_KEYS", "ModelConfig"]


def from_table(cls: Any, values: dict[str, Any], table: str) -> Any:
    """The dataclass ``cls`` from one table of a config; unknown keys raise ValueError
    listing the valid ones."""
    names = [f.name for f in fields(cls)]
    unknown = sorted(set(values) - set(names))
    if unknown:
        raise ValueError(f"[{table}]: unknown keys {unknown}; valid: {names}")
    return cls(**values)


def read_tables(path: str | Path, tables: tuple[str, ...]) -> dict[str, dict[str, Any]]:
    """The tables of a TOML config (each ``{}`` when absent); unknown tables raise
    ValueError listing the valid ones."""
    with open(path, "rb") as f:
        raw = tomllib.load(f)
    unknown = sorted(set(raw) - set(tables))
    if unknown:
        raise ValueError(f"{path}: unknown tables {unknown}; valid: {sorted(tables)}")
    return {t: raw.get(t, {}) for t in tables}


#: The keys that only change how a trained model registers (``diffreg-ops eval`` takes
#: them from its config, the architecture and weights from the checkpoint).
INFERENCE_KEYS = (
    "use_dct",
    "coarse_prior_sigma",
    "coarse_verify",
    "verify_candidates",
    "verify_hypotheses",
    "verify_threshold",
    "fine_verify",
    "verified_pose",
    "coarse_pnp",
    "coarse_seed",
    "fine_weighted",
    "coarse_rank",
    "guided_sigma",
    "guided_fine_sigma",
    "guided_passes",
    "subpixel",
    "fine_window",
    "ransac_threshold",
    "ransac_hypotheses",
    "test_patches",
    "coarse_temperature",
)

ImageInput = Literal["rgb", "rgbd"]
CSDPrior = Literal["learned", "standin"]
GeometricEmbedding = Literal["distance", "offset"]
VerifiedPose = Literal["bpnp", "rigid"]
CoarseSeed = Literal["refine", "hypothesis"]
DCTHead = Literal["mlp", "neighbours"]


@dataclass
class ModelConfig:
    """Every hyper-parameter of :class:`ReferenceModel` (the ``[model]`` table of a config).

    Attributes:
        image_input: what the image encoder sees: ``"rgb"``, or ``"rgbd"``: also the
            image's own depth map (the pair's sensor depth, 0 = missing). With ``"rgbd"``
            the image patches are lifted to 3-D, one point encoder with relative
            coordinates only describes the lifted pixels around each image patch and the
            cloud around each node (shared weights), and the coarse attention uses the
            pose-invariant distance biases (:mod:`~diffreg_ops.models.geometric`).
        geometric_embedding: ``"rgbd"`` only: ``"distance"`` (attention biases of the
            pairwise distances, invariant to any rigid motion) or ``"offset"`` (also the
            offset vectors: invariant to translations, tolerant of small rotations).
        coarse_dim: channels of the patch features.
        fine_dim: channels of the pixel / point features.
        image_width: channels of the image encoder's first stage.
        num_nodes: point patches per cloud.
        group_size: points per point patch.
        knn: neighbours of the point encoder's fine layers.
        radius: metres, the point encoder's neighbourhood scale.
        coarse_layers: rounds of self/cross attention between the patches
            (:class:`~diffreg_ops.models.CoarseAttention`; 0: none).
        coarse_heads: attention heads.
        temperature: dual-softmax temperature (both levels).
        coarse_temperature: inference: the coarse dual softmax's temperature when it
            ranks the patch pairs (the coarse matching, the coarse PnP's candidates and
            the guided pass; 0: ``temperature``). Training always uses ``temperature``.
        train_patches: ground-truth patch pairs per sample during training.
        test_patches: predicted patch pairs per sample at inference.
        per_patch: correspondences per patch pair.
        fine_geometry: RGB-D only: add to each fine pixel's feature a description of its
            lifted point from the point features of the lifted pixels around it
            (:class:`~diffreg_ops.models.PixelGeometry`; new weights, zero at the start).
        fine_attention_layers: RGB-D only: rounds of attention inside each patch pair
            before the fine matching and the fine loss
            (:class:`~diffreg_ops.models.FineAttention`: distance-biased self-attention on
            each side, cross-attention both ways; new weights, its output zero at the
            start); 0: none. Not with ``subpixel`` / ``fine_subpixel``.
        fine_attention_heads: its heads (``fine_dim`` must be a multiple).
        fine_attention_sigma: metres per unit of its embedded distances.
        fine_window: the fine level matches a patch pair's points against the fine pixels
            of the ``fine_window x fine_window`` image patches centred on its patch (odd;
            1: the patch alone; :func:`~diffreg_ops.models.patch_pixels`). Training and
            inference.
        dct_hidden: hidden width of the DCT MLP.
        dct_head: ``"mlp"``: :class:`~diffreg_ops.DeformableCorrespondenceTuning` (the
            paper's MLP on the features, the point and the pixel's ray); ``"neighbours"``:
            :class:`~diffreg_ops.NeighbourCorrespondenceTuning` (the equivariant head: a
            learnt convex combination of the matched point's ``dct_neighbours`` nearest
            cloud points).
        dct_neighbours: ``"neighbours"`` only: the nearest cloud points that a matched
            point may move among (itself one of them).
        use_dct: apply the DCT offsets: in training (offset loss, the CSD pose path) and
            at inference (:meth:`ReferenceModel.register` can override it there).
        coarse_prior_sigma: inference: ``sigma`` of the pose prior on the coarse scores
            (:func:`~diffreg_ops.models.pose_prior_logits`, normalised-ray units), under
            the identity pose unless :meth:`ReferenceModel.register` gets ``pose_prior``;
            0: no prior.
        coarse_verify: inference, ``rgbd`` only: metres, the threshold of the geometric
            verification of the coarse matches
            (:func:`~diffreg_ops.models.verify_patch_pairs`: the patch pairs that agree
            with the rigid motion most candidates agree with, from the nodes to the lifted
            patch centres, are matched first); 0: off.
        verify_candidates: the best-scoring patch pairs that vote in the verification.
        verify_hypotheses: RANSAC hypotheses of the verification.
        verify_threshold: pixels: with the verification, PnP-RANSAC draws no hypotheses;
            BPnP refines from the verified motion on the correspondences it reprojects
            within this threshold (``pose_init`` of :func:`~diffreg_ops.pnp_ransac`).
        fine_verify: inference, with ``coarse_verify`` only: metres, the shrinking radii
            of the fine verification (:func:`~diffreg_ops.models.refit_rigid`): the
            verified motion is refit on the fine matches whose depth-lifted pixels it maps
            within each radius in turn, and BPnP refines from that motion on the matches
            within the last radius (and ``verify_threshold`` pixels); ``()``: off.
        verified_pose: inference, with ``coarse_verify``: the registered pose.
            ``"bpnp"``: BPnP's refinement from the verified motion (refit by
            ``fine_verify`` if given) on the fine matches it reprojects within
            ``verify_threshold`` pixels (and, with ``fine_verify``, that lie within its
            last radius); ``"rigid"``: that motion itself, whose inliers are the matches
            within the last radius with ``fine_verify``, else those it reprojects within
            ``verify_threshold``. BPnP on those pixels, a few pixels off, was measured to move the
            refit motion away from the truth (docs/models.rst). Without the verification
            (``coarse_verify = 0`` or ``verify=False``) the key does nothing.
        coarse_pnp: inference: pixels, the inlier threshold of PnP-RANSAC on the coarse
            matches (:func:`~diffreg_ops.models.coarse_pnp`: the ``verify_candidates``
            best patch pairs as 2-D / 3-D matches, each image patch's centre pixel to its
            node); its pose seeds the fine level's PnP-RANSAC (``pose_init``), which then
            draws no hypotheses and refines with BPnP on the fine matches it reprojects
            within ``verify_threshold``. Only 2-D / 3-D matches and the library's PnP
            layers; used when the (3-D) ``coarse_verify`` is off or switched off; 0: off.
        coarse_seed: inference, with ``coarse_pnp``: what the coarse pose is to the fine
            level's PnP-RANSAC. ``"refine"``: the pose it refines from (no hypotheses are
            drawn). ``"hypothesis"``: the hypothesis to beat; the ``ransac_hypotheses``
            minimal sets of fine matches are drawn too, scored with the same
            ``verify_threshold``, and the best one is refined (:func:`~diffreg_ops.pnp_ransac`
            with ``draw=True``), so a wrong coarse pose no longer decides the pose.
        fine_weighted: inference, wherever the fine level's PnP-RANSAC gives the pose (not
            with ``verified_pose = "rigid"``): its refinement weighs each inlier by its
            match weight (coarse x fine score, :func:`~diffreg_ops.pnp_ransac`'s
            ``weights``), not 1.
        coarse_rank: inference, with ``coarse_pnp``: pixels; the patch pairs whose node
            the coarse PnP's pose projects within this distance of the patch's centre are
            matched first (:func:`~diffreg_ops.models.rank_by_pose`, the 2-D counterpart
            of ``coarse_verify``'s ranking); 0: the best-scoring pairs.
        guided_sigma: inference: a second matching pass guided by the first pass's pose
            (wherever PnP-RANSAC gives that pose, not with a verified one): the coarse
            scores get the log-prior of that pose (:func:`~diffreg_ops.models.pose_prior_logits`,
            this ``sigma``, in units of the rays ``x/z``: a pixel is ``1 / f``), the
            fine scores ``guided_fine_sigma``'s, and PnP-RANSAC refines from the first pose
            on the new matches (``verify_threshold``), as guided matching in structure
            from motion does. Only 2-D / 3-D matches and the library's PnP layers; 0: off.
        guided_fine_sigma: inference, with ``guided_sigma``: pixels, the fine level's
            reprojection prior under the first pose
            (:func:`~diffreg_ops.models.reprojection_prior_logits`); 0: none.
        guided_passes: inference, with ``guided_sigma``: guided passes, each under the
            pose of the one before (``>= 1``).
        subpixel: inference: each fine match's pixel is the expectation of its point's
            softmax over the patch's fine pixels (:func:`~diffreg_ops.models.subpixel_expectation`)
            instead of the best fine pixel.
        fine_subpixel: training: weight of the sub-pixel loss
            (:func:`~diffreg_ops.models.subpixel_loss`: the distance, in fine pixels,
            between that expectation and the point's true projection, over the visible
            points of the ground-truth patch pairs that fall in the patch); 0: off.
        hessian: ``"exact"`` or ``"gauss_newton"``, the BPnP backward.
        ransac_threshold: pixels, RANSAC's inlier threshold at inference.
        ransac_hypotheses: RANSAC hypotheses at inference.
        train_hypotheses: RANSAC hypotheses of the training pose (the CSD path).
        train_threshold: pixels, RANSAC's inlier threshold of the training pose.
        pos_radius_3d: metres, fine circle loss.
        neg_radius_3d: metres.
        pos_radius_2d: pixels.
        neg_radius_2d: pixels.
        fine_squared: squared feature distance in the fine circle loss (2D3D-MATR's choice;
            ``False``: unsquared, the scale the default margins were chosen for).
        centre_features: centre features before normalising them: coarse features on the
            mean of their image / cloud, fine features on the mean of their patch
            (:func:`~diffreg_ops.models.set_features`), for matching and the losses.
        coarse_pos_overlap: overlap (both sides) of a positive patch pair.
        coarse_neg_overlap: overlap (both sides) below which a patch pair is negative.
        alpha: weight of the metric (coarse + fine circle) loss.
        beta: weight of the offset loss.
        gamma: weight of the CSD loss.
        delta: weight of the pose loss: the cloud's RMSE (metres; RR's test) under the
            training pose (RANSAC's inliers, then BPnP weighted by the match weights)
            against the true pose, over the samples whose BPnP converged within 0.5 m.
            Its gradient reaches the match weights and the DCT offsets through BPnP's
            implicit backward. The training pose is solved only when ``gamma`` or
            ``delta`` is above 0.
        csd_prior: the CSD term's prior: ``"learned"`` (the diffusion prior shipped in the
            package, :func:`~diffreg_ops.models.load_trained_prior`, on the image's own
            latents; needs diffusers) or ``"standin"``
            (:class:`~diffreg_ops.models.StandInDepthPrior`, a test double whose latents
            are made from the ground-truth depth). Training only.
        csd_t_range: CSD timestep range (fractions).
        csd_grad_clip: clamp of the CSD gradient entries (0: none).
        csd_jacobian: :class:`~diffreg_ops.ControlSideScoreDistillation`'s ``jacobian``:
            ``"skip"`` (score distillation: the residual is the depth map's gradient) or
            ``"full"`` (the residual back-propagated through the prior onto the depth).
    """

    image_input: str = "rgb"
    geometric_embedding: str = "distance"
    coarse_dim: int = 64
    fine_dim: int = 32
    image_width: int = 24
    num_nodes: int = 128
    group_size: int = 16
    knn: int = 16
    radius: float = 0.1
    coarse_layers: int = 2
    coarse_heads: int = 4
    temperature: float = 0.1
    coarse_temperature: float = 0.0
    train_patches: int = 32
    test_patches: int = 64
    per_patch: int = 4
    fine_window: int = 1
    fine_geometry: bool = False
    fine_attention_layers: int = 0
    fine_attention_heads: int = 4
    fine_attention_sigma: float = 0.05
    dct_hidden: int = 64
    dct_head: str = "mlp"
    dct_neighbours: int = 16
    use_dct: bool = True
    coarse_prior_sigma: float = 0.0
    coarse_verify: float = 0.0
    verify_candidates: int = 256
    verify_hypotheses: int = 1024
    verify_threshold: float = 4.0
    fine_verify: tuple[float, ...] = ()
    verified_pose: str = "bpnp"
    coarse_pnp: float = 0.0
    coarse_seed: str = "refine"
    fine_weighted: bool = False
    coarse_rank: float = 0.0
    guided_sigma: float = 0.0
    guided_fine_sigma: float = 0.0
    guided_passes: int = 1
    subpixel: bool = False
    fine_subpixel: float = 0.0
    hessian: str = "exact"
    ransac_threshold: float = 3.0
    ransac_hypotheses: int = 512
    train_hypotheses: int = 128
    train_threshold: float = 3.0
    pos_radius_3d: float = 0.05
    neg_radius_3d: float = 0.1
    pos_radius_2d: float = 2.5
    neg_radius_2d: float = 4.0
    fine_squared: bool = False
    centre_features: bool = True
    coarse_pos_overlap: float = 0.2
    coarse_neg_overlap: float = 0.05
    alpha: float = 1.0
    beta: float = 1.0
    gamma: float = 0.1
    delta: float = 0.0
    csd_prior: str = "learned"
    csd_t_range: tuple[float, float] = (0.02, 0.5)
    csd_grad_clip: float = 0.1
    csd_jacobian: str = "skip"

    def __post_init__(self) -> None:
        check_choice(self.image_input, "image_input", ImageInput)
        check_choice(self.geometric_embedding, "geometric_embedding", GeometricEmbedding)
        check_choice(self.hessian, "hessian", Hessian)
        check_choice(self.csd_jacobian, "csd_jacobian", Jacobian)
        check_choice(self.csd_prior, "csd_prior", CSDPrior)
        check_choice(self.verified_pose, "verified_pose", VerifiedPose)
        check_choice(self.coarse_seed, "coarse_seed", CoarseSeed)
        check_choice(self.dct_head, "dct_head", DCTHead)
        if self.dct_neighbours < 1:
            raise ValueError(f"dct_neighbours: expected >= 1, got {self.dct_neighbours!r}")
        if not self.coarse_prior_sigma >= 0:
            raise ValueError(f"coarse_prior_sigma: expected >= 0, got {self.coarse_prior_sigma!r}")
        if not self.coarse_verify >= 0:
            raise ValueError(f"coarse_verify: expected >= 0, got {self.coarse_verify!r}")
        if self.coarse_verify > 0 and self.image_input != "rgbd":
            raise ValueError("coarse_verify: needs image_input = 'rgbd' (lifted patch centres)")
        if not self.coarse_temperature >= 0:
            got = self.coarse_temperature
            raise ValueError(f"coarse_temperature: expected >= 0 (0: temperature), got {got!r}")
        if not self.coarse_pnp >= 0:
            raise ValueError(f"coarse_pnp: expected >= 0 pixels, got {self.coarse_pnp!r}")
        if not self.coarse_rank >= 0:
            raise ValueError(f"coarse_rank: expected >= 0 pixels, got {self.coarse_rank!r}")
        if not self.guided_sigma >= 0:
            raise ValueError(f"guided_sigma: expected >= 0, got {self.guided_sigma!r}")
        if not self.guided_fine_sigma >= 0:
            got = self.guided_fine_sigma
            raise ValueError(f"guided_fine_sigma: expected >= 0 pixels, got {got!r}")
        if self.guided_passes < 1:
            raise ValueError(f"guided_passes: expected >= 1, got {self.guided_passes!r}")
        if self.guided_fine_sigma > 0 and self.guided_sigma == 0:
            raise ValueError("guided_fine_sigma: needs guided_sigma > 0 (the guided pass)")
        if self.fine_geometry and self.image_input != "rgbd":
            raise ValueError("fine_geometry: needs image_input = 'rgbd' (lifted pixels)")
        if self.fine_attention_layers < 0:
            got = self.fine_attention_layers
            raise ValueError(f"fine_attention_layers: expected >= 0, got {got!r}")
        if self.fine_attention_layers > 0 and self.image_input != "rgbd":
            raise ValueError("fine_attention_layers: needs image_input = 'rgbd' (lifted pixels)")
        if self.fine_attention_layers > 0 and (self.subpixel or self.fine_subpixel > 0):
            raise ValueError(
                "fine_attention_layers: not with subpixel / fine_subpixel (their expectation"
                " reads the plain set features)"
            )
        if self.fine_window < 1 or self.fine_window % 2 == 0:
            raise ValueError(f"fine_window: expected an odd number >= 1, got {self.fine_window!r}")
        if not self.delta >= 0:
            raise ValueError(f"delta: expected >= 0, got {self.delta!r}")
        if not self.fine_subpixel >= 0:
            raise ValueError(f"fine_subpixel: expected >= 0, got {self.fine_subpixel!r}")
        self.fine_verify = tuple(float(r) for r in self.fine_verify)
        if not all(r > 0 for r in self.fine_verify):
            raise ValueError(f"fine_verify: expected positive radii, got {self.fine_verify!r}")
        if self.fine_verify and not self.coarse_verify > 0:
            raise ValueError("fine_verify: needs coarse_verify > 0 (it refits the verified motion)")
        self.csd_t_range = (float(self.csd_t_range[0]), float(self.csd_t_range[1]))

    @property
    def ranking_temperature(self) -> float:
        """The temperature that ranks the patch pairs at inference: ``coarse_temperature``,
        or ``temperature`` where it is 0."""
        return self.coarse_temperature or self.temperature

    def with_inference_settings(self, source: ModelConfig) -> ModelConfig:
        """This architecture, run as ``source`` runs: ``source``'s ``INFERENCE_KEYS``
        replace this config's (what ``diffreg-ops eval`` does with a checkpoint's config
        and the TOML's ``[model]``)."""
        return replace(self, **{k: getattr(source, k) for k in INFERENCE_KEYS})

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> ModelConfig:
        """A config from a mapping; unknown keys raise ValueError listing the valid ones."""
        config: ModelConfig = from_table(cls, values, "model")
        return config

    def to_dict(self) -> dict[str, Any]:
        """Plain values (checkpoint-safe)."""
        d = asdict(self)
        d["csd_t_range"] = list(self.csd_t_range)
        d["fine_verify"] = list(self.fine_verify)
        return d
