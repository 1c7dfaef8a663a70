"""A thin reference model composing every layer: encoders, matching, DCT, BPnP, CSD.

See :doc:`/models`. ``diffreg-ops train CONFIG`` / ``diffreg-ops eval CONFIG CKPT`` drive
:mod:`diffreg_ops.models.train`; ``diffreg-ops demo`` uses the shipped checkpoint
(:func:`load_pretrained`).
"""

from .attention import CoarseAttention
from .coarse_pose import coarse_pnp, patch_centre_pixels, rank_by_pose
from .encoders import (
    ImageEncoder,
    ImageFeatures,
    PointEncoder,
    PointFeatures,
    farthest_point_sampling,
    knn,
)
from .evaluation import evaluate, evaluate_config
from .fine_attention import FineAttention
from .geometric import DistanceEmbedding, PixelGeometry, lift_patches, lift_pixels
from .learned_prior import (
    PixelLatents,
    PriorConfig,
    build_prior_modules,
    load_trained_prior,
    save_trained_prior,
)
from .matching import (
    Correspondences,
    PatchOverlaps,
    coarse_match,
    dual_softmax,
    fine_match,
    patch_overlaps,
    patch_pixels,
    pose_prior_logits,
    reprojection_prior_logits,
    set_features,
    subpixel_expectation,
    subpixel_loss,
    subpixel_pixels,
)
from .model import Encoding, ModelConfig, ModelOutput, ReferenceModel, Registration
from .prior import StandInDepthPrior, load_diffusers_prior
from .train import (
    CheckpointError,
    DataConfig,
    TrainConfig,
    load_checkpoint,
    load_config,
    load_pretrained,
    save_checkpoint,
    train,
)
from .train_prior import PriorTrainConfig, load_prior_config, train_prior
from .verification import VerifiedPairs, kabsch, refit_rigid, rigid_ransac, verify_patch_pairs

__all__ = [
    "CheckpointError",
    "CoarseAttention",
    "Correspondences",
    "DataConfig",
    "DistanceEmbedding",
    "Encoding",
    "FineAttention",
    "ImageEncoder",
    "ImageFeatures",
    "ModelConfig",
    "ModelOutput",
    "PatchOverlaps",
    "PixelGeometry",
    "PixelLatents",
    "PointEncoder",
    "PointFeatures",
    "PriorConfig",
    "PriorTrainConfig",
    "ReferenceModel",
    "Registration",
    "StandInDepthPrior",
    "TrainConfig",
    "VerifiedPairs",
    "build_prior_modules",
    "coarse_match",
    "coarse_pnp",
    "dual_softmax",
    "evaluate",
    "evaluate_config",
    "farthest_point_sampling",
    "fine_match",
    "kabsch",
    "knn",
    "lift_patches",
    "lift_pixels",
    "load_checkpoint",
    "load_config",
    "load_diffusers_prior",
    "load_pretrained",
    "load_prior_config",
    "load_trained_prior",
    "patch_centre_pixels",
    "patch_overlaps",
    "patch_pixels",
    "pose_prior_logits",
    "rank_by_pose",
    "refit_rigid",
    "reprojection_prior_logits",
    "rigid_ransac",
    "save_checkpoint",
    "save_trained_prior",
    "set_features",
    "subpixel_expectation",
    "subpixel_loss",
    "subpixel_pixels",
    "train",
    "train_prior",
    "verify_patch_pairs",
]
