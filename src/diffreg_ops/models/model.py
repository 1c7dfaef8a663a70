"""The thin reference model: every layer of the library composed into an I2P registration net.

Training (:meth:`ReferenceModel.forward`): image and point encoders -> coarse circle loss on
patch pairs -> fine circle loss inside the ground-truth patch pairs -> fine matching ->
:class:`~diffreg_ops.DeformableCorrespondenceTuning` offsets (offset loss) ->
:func:`~diffreg_ops.pnp_ransac` (no gradient; the initial pose and the inliers) ->
weighted :func:`~diffreg_ops.bpnp` (exact implicit gradients) ->
:func:`~diffreg_ops.render_depth` (``project_depth`` + ``densify_depth``, warp gradient) ->
:class:`~diffreg_ops.ControlSideScoreDistillation`. The loss is
``alpha (L_coarse + L_fine) + beta L_offset + gamma L_CSD`` (+ ``delta L_pose``: the
cloud's RMSE under the BPnP pose, opt-in), each term averaged per sample and then over the
batch (so data-parallel training over ``P`` processes matches one process
with a ``P`` times larger batch).

Inference (:meth:`ReferenceModel.register`): coarse-to-fine matching, optional DCT offsets,
:func:`~diffreg_ops.pnp_ransac` with its :func:`~diffreg_ops.bpnp` refinement. The prior is
never touched.
"""

from __future__ import annotations

import warnings
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from .._checks import check_shape
from ..camera import backproject_pixels, project_points
from ..csd import ControlSideScoreDistillation
from ..dct import DeformableCorrespondenceTuning, NeighbourCorrespondenceTuning
from ..losses import coarse_circle_loss, fine_circle_loss, offset_loss
from ..metrics import registration_rmse
from ..pnp import bpnp
from ..ransac import pnp_ransac
from ..render import render_depth
from ._geometry import fine_grid, gather, image_rays, ray_depth
from .attention import CoarseAttention
from .coarse_pose import coarse_pnp, rank_by_pose
from .config import ModelConfig
from .encoders import ImageEncoder, PointEncoder, knn
from .fine_attention import FineAttention
from .geometric import PixelGeometry, lift_patches, lift_pixels
from .learned_prior import load_trained_prior
from .matching import (
    Correspondences,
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
from .prior import StandInDepthPrior
from .verification import refit_rigid, verify_patch_pairs

__all__ = ["Encoding", "ModelConfig", "ModelOutput", "ReferenceModel", "Registration"]


class ModelOutput(NamedTuple):
    """Training losses of one batch (each a scalar; ``loss`` is the weighted total).

    Attributes:
        loss: ``alpha (coarse + fine) + beta offset + gamma csd + delta pose
            + fine_subpixel subpixel``.
        coarse: coarse circle loss.
        fine: fine circle loss.
        offset: offset loss.
        csd: CSD surrogate divided by the batch size (0 when ``gamma = 0``).
        pose_converged: fraction of samples whose training BPnP converged.
        subpixel: sub-pixel loss in fine pixels
            (:func:`~diffreg_ops.models.subpixel_loss`; 0 when ``fine_subpixel = 0``).
        pose: pose loss, metres: the cloud's RMSE under the training BPnP pose against
            the true pose (0 when ``delta = 0``).
    """

    loss: torch.Tensor
    coarse: torch.Tensor
    fine: torch.Tensor
    offset: torch.Tensor
    csd: torch.Tensor
    pose_converged: torch.Tensor
    subpixel: torch.Tensor
    pose: torch.Tensor


class Registration(NamedTuple):
    """The result of :meth:`ReferenceModel.register`.

    Attributes:
        R: :math:`(B, 3, 3)` predicted rotation.
        t: :math:`(B, 3)` predicted translation.
        points_3d: :math:`(B, M, 3)` corresponding points (after the DCT offsets if used).
        pixels: :math:`(B, M, 2)` corresponding pixels.
        weight: :math:`(B, M)` correspondence scores.
        inliers: :math:`(B, M)` RANSAC inliers.
        converged: :math:`(B,)` bool.
        patch_idx: :math:`(B, K)` matched image patches.
        node_idx: :math:`(B, K)` matched point patches.
        groups: :math:`(B, N_c, G)` the points of every node's patch (``node_idx`` indexes
            its second dimension).
    """

    R: torch.Tensor
    t: torch.Tensor
    points_3d: torch.Tensor
    pixels: torch.Tensor
    weight: torch.Tensor
    inliers: torch.Tensor
    converged: torch.Tensor
    patch_idx: torch.Tensor
    node_idx: torch.Tensor
    groups: torch.Tensor


class Encoding(NamedTuple):
    """What the encoders make of a batch: the input of the matching (:meth:`ReferenceModel.encode`).

    ``P = H W / 64`` image patches (8 x 8 pixels, row-major), ``N_c`` point nodes,
    ``H_f W_f`` fine pixels (every 2 pixels).

    Attributes:
        coarse_2d: :math:`(B, P, C)` L2-normalised patch features (after the attention).
        coarse_3d: :math:`(B, N_c, C)` L2-normalised node features.
        fine_2d: :math:`(B, H_f W_f, C_f)` fine pixel features (not normalised).
        fine_3d: :math:`(B, N, C_f)` point features (not normalised).
        groups: :math:`(B, N_c, G)` int64, the points of each node's patch.
        nodes: :math:`(B, N_c, 3)` node positions (cloud frame).
        patch_rays: :math:`(B, P, 2)` normalised rays of the patch centres.
        patch_valid: :math:`(B, P)` bool, patches with depth; ``None`` for RGB input.
        centres: :math:`(B, P, 3)` camera-frame patch centres lifted with the depth;
            ``None`` for RGB input.
        fine_shape: ``(H_f, W_f)``.
        grid: :math:`(H_f W_f, 2)` pixel coordinates of the fine pixels.
        fine_lifted: :math:`(B, H_f W_f, 3)` the fine pixels lifted with the image's depth
            (camera frame; ``fine_attention_layers`` only, else ``None``).
        fine_valid: :math:`(B, H_f W_f)` bool, fine pixels with depth (the same).
        points: :math:`(B, N, 3)` the cloud (the same).
    """

    coarse_2d: torch.Tensor
    coarse_3d: torch.Tensor
    fine_2d: torch.Tensor
    fine_3d: torch.Tensor
    groups: torch.Tensor
    nodes: torch.Tensor
    patch_rays: torch.Tensor
    patch_valid: torch.Tensor | None
    centres: torch.Tensor | None
    fine_shape: tuple[int, int]
    grid: torch.Tensor
    fine_lifted: torch.Tensor | None = None
    fine_valid: torch.Tensor | None = None
    points: torch.Tensor | None = None


@torch.compiler.disable
def _image_features(
    encoder: ImageEncoder, image: torch.Tensor, K: torch.Tensor, depth: torch.Tensor | None
) -> Any:
    """The image encoder, kept out of a compiled caller's graph (one graph break).

    Compiled by inductor in one graph with the rest of the training step, the encoder's
    parameter gradient came out wrong (48 % of its norm, torch 2.13, CPU, float64), while the
    encoder compiled alone, fed the step's own incoming gradients, is exact, and so is the
    step compiled with the encoder left eager (docs/compile.rst, "The reference model").
    """
    return encoder(image, K, depth)


def _per_sample_mean(values: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Mean over the valid entries of each sample (0 without any), then over samples."""
    v = valid.to(values.dtype)
    per = (values * v).flatten(1).sum(1) / v.flatten(1).sum(1).clamp_min(1.0)
    return per.mean()


# a sample whose training pose is this far (RMSE, metres) from the truth is a RANSAC failure:
# BPnP's local gradient there says nothing about the matches, so the pose loss skips it
_POSE_LOSS_CUTOFF = 0.5


def _pose_loss(
    points: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    R_gt: torch.Tensor,
    t_gt: torch.Tensor,
    ok: torch.Tensor,
) -> torch.Tensor:
    """:func:`~diffreg_ops.metrics.registration_rmse` (metres, RR's test) of the cloud
    ``points`` (B, N, 3) under ``(R, t)``, averaged over the samples where ``ok`` and below
    ``_POSE_LOSS_CUTOFF``; 0 without any."""
    rmse = registration_rmse(points, R, t, R_gt, t_gt)
    counted = ok & (rmse.detach() < _POSE_LOSS_CUTOFF)  # (False where NaN)
    return torch.where(counted, rmse, 0.0).sum() / counted.sum().clamp_min(1)


class ReferenceModel(nn.Module):
    """A small Diff2I2P-style image-to-point-cloud registration network.

    Args:
        config: a :class:`ModelConfig` (default: its defaults).
        prior: the CSD noise predictor and its ``alphas_cumprod``; ``None``: the one
            ``config.csd_prior`` names, loaded when the CSD term first runs: the learned
            prior shipped in the package (:func:`~diffreg_ops.models.load_trained_prior`,
            needs diffusers) with the image's own latents, or the analytic
            :class:`~diffreg_ops.models.StandInDepthPrior` (a test double: ground-truth
            depth in CSD's clothes).
        latent_fn: ``latent_fn(image, depth_gt) -> latents`` of a given ``prior``.

    Raises:
        ValueError: a bad config.

    Example:
        >>> cfg = ModelConfig(coarse_dim=16, fine_dim=8, image_width=8, num_nodes=16,
        ...                   group_size=8, knn=8, test_patches=8, ransac_hypotheses=32)
        >>> model = ReferenceModel(cfg).eval()
        >>> K = torch.tensor([[60.0, 0, 31.5], [0, 60, 23.5], [0, 0, 1]]).expand(1, 3, 3)
        >>> pts = torch.rand(1, 256, 3) * torch.tensor([2.0, 1.5, 0.5]) + torch.tensor([-1, -.7, 2])
        >>> reg = model.register(torch.rand(1, 3, 48, 64), pts, K)
        >>> reg.R.shape, reg.points_3d.shape
        (torch.Size([1, 3, 3]), torch.Size([1, 32, 3]))
    """

    def __init__(
        self,
        config: ModelConfig | None = None,
        prior: tuple[Any, torch.Tensor] | None = None,
        latent_fn: Any = None,
    ) -> None:
        super().__init__()
        cfg = config or ModelConfig()
        self.config = cfg
        rgbd = cfg.image_input == "rgbd"
        self.image_encoder = ImageEncoder(
            cfg.coarse_dim, cfg.fine_dim, cfg.image_width, depth_input=rgbd
        )
        self.point_encoder = PointEncoder(
            cfg.coarse_dim,
            cfg.fine_dim,
            cfg.num_nodes,
            cfg.group_size,
            cfg.knn,
            cfg.radius,
            absolute=not rgbd,
        )
        self.coarse_attention = CoarseAttention(
            cfg.coarse_dim,
            cfg.coarse_layers,
            cfg.coarse_heads,
            geometric=rgbd,
            offsets=cfg.geometric_embedding == "offset",
        )
        self.dct: DeformableCorrespondenceTuning | NeighbourCorrespondenceTuning
        if cfg.dct_head == "neighbours":
            self.dct = NeighbourCorrespondenceTuning(
                cfg.fine_dim, cfg.dct_hidden, radius=cfg.radius
            )
        else:
            self.dct = DeformableCorrespondenceTuning(cfg.fine_dim, cfg.fine_dim, cfg.dct_hidden)
        self.pixel_geometry = (
            PixelGeometry(cfg.fine_dim, cfg.radius, gain=10.0) if cfg.fine_geometry else None
        )
        self.fine_attention = (
            FineAttention(
                cfg.fine_dim,
                cfg.fine_attention_layers,
                cfg.fine_attention_heads,
                cfg.fine_attention_sigma,
            )
            if cfg.fine_attention_layers > 0
            else None
        )
        if prior is not None and latent_fn is None:
            raise ValueError("latent_fn: required with a custom prior")
        self._prior, self._latent_fn = prior, latent_fn
        # built on first use (training only), not a submodule: the prior's weights are never
        # trained nor saved with the model, and inference never needs diffusers
        self._csd: list[ControlSideScoreDistillation] = []

    def _csd_op(self, device: torch.device) -> ControlSideScoreDistillation:
        """The CSD module: the given prior, or the one ``config.csd_prior`` names."""
        if not self._csd:
            cfg = self.config
            if self._prior is not None:
                noise_predictor, alphas = self._prior
            elif cfg.csd_prior == "learned":
                noise_predictor, to_latents, alphas = load_trained_prior(device=device)
                self._latent_fn = lambda image, depth: to_latents(image)
            else:
                standin = StandInDepthPrior()
                noise_predictor, alphas = standin, standin.alphas_cumprod
                self._latent_fn = lambda image, depth: standin.encode_depth(depth)
            self._csd.append(
                ControlSideScoreDistillation(
                    noise_predictor,
                    alphas,
                    t_range=cfg.csd_t_range,
                    grad_clip=cfg.csd_grad_clip if cfg.csd_grad_clip > 0 else None,
                    jacobian=cfg.csd_jacobian,
                ).to(device)
            )
        return self._csd[0]

    # -- shared -------------------------------------------------------------------------
    def encode(
        self,
        image: torch.Tensor,
        points: torch.Tensor,
        K: torch.Tensor,
        depth: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> Encoding:
        """Run both encoders and the coarse attention (what training and inference share).

        Args:
            image: :math:`(B, 3, H, W)` RGB in ``[0, 1]``, ``H`` and ``W`` multiples of 8.
            points: :math:`(B, N, 3)` clouds.
            K: :math:`(B, 3, 3)` intrinsics.
            depth: :math:`(B, 1, H, W)` the image's depth (0 where missing); required with
                ``image_input = "rgbd"``, ignored otherwise.
            generator: the draws of the lifted pixels (``rgbd``).

        Returns:
            :class:`Encoding`.

        Raises:
            ValueError: ``depth`` missing for an ``rgbd`` model.
        """
        rgbd = self.config.image_input == "rgbd"
        if rgbd and depth is None:
            raise ValueError("depth: required by a model with image_input = 'rgbd'")
        img = _image_features(self.image_encoder, image, K, depth)
        pts = self.point_encoder(points)
        hf, wf = img.fine.shape[-2:]
        c2, c3 = img.coarse.flatten(2).transpose(1, 2), pts.coarse
        patch_rays = image_rays(
            image.shape[-2], image.shape[-1], K, image, ImageEncoder.patch
        ).flatten(1, 2)
        fine_2d = img.fine.flatten(2).transpose(1, 2)
        patch_valid = centres = None
        if rgbd:
            assert depth is not None
            centres, patch_valid = lift_patches(depth, K, ImageEncoder.patch)
            lifted = lift_pixels(
                depth, K, points.shape[1], stride=ImageEncoder.stride, generator=generator
            )
            # the same point encoder describes the lifted pixels around each patch centre
            lifted_features = self.point_encoder(lifted, centres, patch_valid)
            c2 = c2 + lifted_features.coarse
            if self.pixel_geometry is not None:
                fine_2d = fine_2d + self.pixel_geometry(
                    depth, K, lifted, lifted_features.fine, ImageEncoder.stride
                )
        if self.config.coarse_layers > 0:
            if rgbd:
                c2, c3 = self.coarse_attention(c2, centres, c3, pts.nodes, patch_valid)
            else:
                c2, c3 = self.coarse_attention(c2, patch_rays, c3, ray_depth(pts.nodes))
        if self.config.centre_features:
            c2, c3 = c2 - c2.mean(1, keepdim=True), c3 - c3.mean(1, keepdim=True)
        grid = fine_grid(image.shape[-2], image.shape[-1], ImageEncoder.stride, image)
        fine_lifted = fine_valid = None
        if self.fine_attention is not None:
            assert depth is not None  # fine attention needs an rgbd model
            stride = ImageEncoder.stride
            z = depth[:, 0, ::stride, ::stride].reshape(depth.shape[0], -1)
            fine_valid = z > 0
            fine_lifted = backproject_pixels(grid.expand(z.shape[0], -1, -1), z, K)
        return Encoding(
            coarse_2d=F.normalize(c2, dim=-1),
            coarse_3d=F.normalize(c3, dim=-1),
            fine_2d=fine_2d,
            fine_3d=pts.fine,
            groups=pts.groups,
            nodes=pts.nodes,
            patch_rays=patch_rays,
            patch_valid=patch_valid,
            centres=centres,
            fine_shape=(hf, wf),
            grid=grid,
            fine_lifted=fine_lifted,
            fine_valid=fine_valid,
            points=points if self.fine_attention is not None else None,
        )

    def _set_pair_features(
        self, e: Encoding, pixel_sets: torch.Tensor, point_sets: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The fine features of each patch pair's pixels and points, L2-normalised: the
        (centred) set features, through :class:`~diffreg_ops.models.FineAttention` where the
        model has it."""
        centre = self.config.centre_features
        if self.fine_attention is None:
            return set_features(e.fine_2d, pixel_sets, centre), set_features(
                e.fine_3d, point_sets, centre
            )
        assert e.fine_lifted is not None and e.fine_valid is not None and e.points is not None
        b = pixel_sets.shape[0]
        y2, y3 = self.fine_attention(
            gather(e.fine_2d, pixel_sets),
            gather(e.fine_lifted, pixel_sets),
            gather(e.fine_3d, point_sets),
            gather(e.points, point_sets),
            torch.gather(e.fine_valid, 1, pixel_sets.reshape(b, -1)).reshape(pixel_sets.shape),
        )
        return F.normalize(y2, dim=-1), F.normalize(y3, dim=-1)

    def _correspondences(
        self,
        e: Encoding,
        patch_idx: torch.Tensor,
        node_idx: torch.Tensor,
        coarse_score: torch.Tensor,
        guide: tuple[torch.Tensor, ...] | None = None,
    ) -> tuple[Correspondences, torch.Tensor, torch.Tensor]:
        """The fine matches of the patch pairs, and their pixel and point sets; with
        ``guide = (points, K, R, t)`` and ``guided_fine_sigma``, under the reprojection
        prior of that pose (:func:`~diffreg_ops.models.reprojection_prior_logits`)."""
        cells = ImageEncoder.patch // ImageEncoder.stride
        pixel_sets = patch_pixels(patch_idx, *e.fine_shape, cells, self.config.fine_window)
        groups = e.groups
        point_sets = torch.gather(groups, 1, node_idx[..., None].expand(-1, -1, groups.shape[-1]))
        prior = None
        if guide is not None and self.config.guided_fine_sigma > 0:
            points, K, R, t = guide
            b = point_sets.shape[0]
            prior = reprojection_prior_logits(
                e.grid[pixel_sets].expand(b, -1, -1, -1),
                gather(points, point_sets),
                K.expand(b, 3, 3) if K.dim() == 2 else K,
                R,
                t,
                self.config.guided_fine_sigma,
            )
        corr = fine_match(
            e.fine_2d,
            e.fine_3d,
            pixel_sets,
            point_sets,
            coarse_score,
            e.grid,
            self.config.per_patch,
            self.config.temperature,
            centre=self.config.centre_features,
            prior=prior,
            features=self._set_pair_features(e, pixel_sets, point_sets),
        )
        return corr, pixel_sets, point_sets

    def _guided_pass(
        self,
        e: Encoding,
        sim: torch.Tensor,
        points: torch.Tensor,
        K: torch.Tensor,
        R0: torch.Tensor,
        t0: torch.Tensor,
        use_dct: bool | None,
        generator: torch.Generator | None,
    ) -> Registration:
        """``register``'s guided pass (``guided_sigma``): the matching again, guided by the
        previous pass's PnP pose ``(R0, t0)``, then PnP-RANSAC refining from that pose."""
        cfg = self.config
        b, nc = sim.shape[0], sim.shape[2]
        prior = pose_prior_logits(e.patch_rays, e.nodes, R0.detach(), t0.detach(), cfg.guided_sigma)
        temp = cfg.ranking_temperature
        scores = dual_softmax(sim + temp * prior, temp).flatten(1)
        top = scores.topk(min(cfg.test_patches, scores.shape[1]), dim=1)
        patch_idx, node_idx = top.indices // nc, top.indices % nc
        guide = (points, K, R0.detach(), t0.detach())
        corr, _, _ = self._correspondences(e, patch_idx, node_idx, top.values, guide)
        x = self._matched_points(e, corr, points, K, use_dct)
        sol = pnp_ransac(
            x,
            corr.pixels.expand(b, -1, -1),
            K,
            threshold=cfg.verify_threshold,
            num_hypotheses=cfg.ransac_hypotheses,
            hessian=cfg.hessian,
            generator=generator,
            pose_init=(R0, t0),
            weights=corr.weight.to(x.dtype) if cfg.fine_weighted else None,
        )
        return Registration(
            sol.R,
            sol.t,
            x,
            corr.pixels,
            corr.weight,
            sol.inliers,
            sol.converged,
            patch_idx,
            node_idx,
            e.groups,
        )

    def _matched_points(
        self,
        e: Encoding,
        corr: Correspondences,
        points: torch.Tensor,
        K: torch.Tensor,
        use_dct: bool | None,
    ) -> torch.Tensor:
        """The matched points, moved by the DCT offsets where they are used (``use_dct``,
        default the config's); the head's work (for "neighbours" a kNN search) only then."""
        if self.config.use_dct if use_dct is None else use_dct:
            x, offsets = self._offsets(e, corr, points, K)
            return x + offsets
        return gather(points, corr.point_idx)

    def _offsets(
        self,
        e: Encoding,
        corr: Correspondences,
        points: torch.Tensor,
        K: torch.Tensor,
        valid: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        x = gather(points, corr.point_idx)
        f2 = gather(e.fine_2d, corr.pixel_idx)
        if isinstance(self.dct, NeighbourCorrespondenceTuning):
            # each matched point moves among its nearest cloud points (itself the first)
            nbrs = knn(x, points, min(self.config.dct_neighbours, points.shape[1]))
            f3n = F.normalize(gather(e.fine_3d, nbrs), dim=-1)
            off = self.dct(F.normalize(f2, dim=-1), f3n, x, gather(points, nbrs), valid=valid)
            return x, off
        f3 = gather(e.fine_3d, corr.point_idx)
        return x, self.dct(f3, f2, x, corr.pixels, K, valid=valid)

    # -- training -----------------------------------------------------------------------
    def forward(
        self,
        image: torch.Tensor,
        points: torch.Tensor,
        K: torch.Tensor,
        depth: torch.Tensor,
        R_gt: torch.Tensor,
        t_gt: torch.Tensor,
        generator: torch.Generator | None = None,
        depth_gt: torch.Tensor | None = None,
    ) -> ModelOutput:
        """Training losses of a batch.

        Args:
            image: :math:`(B, 3, H, W)` RGB in ``[0, 1]``.
            points: :math:`(B, N, 3)` clouds (all real points).
            K: :math:`(B, 3, 3)` intrinsics.
            depth: :math:`(B, 1, H, W)` the sensor's depth of the image, 0 where missing:
                with ``image_input = "rgbd"`` an input; the supervision too where
                ``depth_gt`` is ``None``.
            R_gt: :math:`(B, 3, 3)` ground-truth rotation.
            t_gt: :math:`(B, 3)` ground-truth translation.
            generator: random draws of RANSAC and CSD.
            depth_gt: :math:`(B, 1, H, W)` the clean depth that every supervision target
                is computed from (patch overlaps, fine, sub-pixel and offset losses, the
                stand-in CSD prior's ground-truth latents; ``None``: ``depth``).

        Returns:
            :class:`ModelOutput`.

        Raises:
            ShapeError: bad shapes.
        """
        cfg = self.config
        b = image.shape[0]
        if depth_gt is not None:
            check_shape(depth_gt, "depth_gt", tuple(depth.shape))
        truth = depth if depth_gt is None else depth_gt  # the supervision's depth
        e = self.encode(image, points, K, depth, generator)
        gt = patch_overlaps(
            points,
            e.groups,
            truth,
            K,
            R_gt,
            t_gt,
            stride=ImageEncoder.stride,
            patch=ImageEncoder.patch,
        )
        coarse = coarse_circle_loss(
            e.coarse_2d,
            e.coarse_3d,
            gt.overlap_2d,
            gt.overlap_3d,
            valid_2d=gt.pixel_valid,
            pos_overlap=cfg.coarse_pos_overlap,
            neg_overlap=cfg.coarse_neg_overlap,
            reduction="none",
        ).mean()
        # ground-truth patch pairs (as 2D3D-MATR trains its fine level)
        quality = torch.minimum(gt.overlap_2d, gt.overlap_3d).flatten(1)
        q, top = quality.topk(cfg.train_patches, dim=1)
        pair_valid = q > 0.1
        nc = e.coarse_3d.shape[1]
        patch_idx, node_idx = top // nc, top % nc
        scores = dual_softmax(e.coarse_2d @ e.coarse_3d.transpose(1, 2), cfg.temperature).flatten(1)
        corr, pixel_sets, point_sets = self._correspondences(
            e, patch_idx, node_idx, torch.gather(scores, 1, top)
        )
        fine_depth = truth[:, 0, :: ImageEncoder.stride, :: ImageEncoder.stride].reshape(b, -1)
        kp, s, g = pixel_sets.shape[1], pixel_sets.shape[2], point_sets.shape[2]
        c = e.fine_2d.shape[-1]
        rep = lambda x: x.repeat_interleave(kp, dim=0)
        f2, f3 = self._set_pair_features(e, pixel_sets, point_sets)
        fine = fine_circle_loss(
            f2.reshape(b * kp, s, c),
            f3.reshape(b * kp, g, c),
            e.grid[pixel_sets].reshape(b * kp, s, 2),
            torch.gather(fine_depth, 1, pixel_sets.reshape(b, -1)).reshape(b * kp, s),
            gather(points, point_sets).reshape(b * kp, g, 3),
            rep(K),
            rep(R_gt),
            rep(t_gt),
            pos_radius_3d=cfg.pos_radius_3d,
            neg_radius_3d=cfg.neg_radius_3d,
            pos_radius_2d=cfg.pos_radius_2d,
            neg_radius_2d=cfg.neg_radius_2d,
            squared=cfg.fine_squared,
            reduction="none",
        ).reshape(b, kp)
        fine = _per_sample_mean(fine, pair_valid)
        zero = image.new_zeros(())
        subpixel = zero
        if cfg.fine_subpixel > 0:
            expected = subpixel_expectation(
                e.fine_2d,
                e.fine_3d,
                pixel_sets,
                point_sets,
                e.grid,
                cfg.temperature,
                cfg.centre_features,
            )
            dist, counted = subpixel_loss(
                expected,
                points,
                point_sets,
                pixel_sets,
                gt.point_pixel,
                K,
                R_gt,
                t_gt,
                stride=ImageEncoder.stride,
                valid=pair_valid,
            )
            subpixel = _per_sample_mean(dist.flatten(1), counted.flatten(1))
        corr_valid = pair_valid.repeat_interleave(cfg.per_patch, dim=1)
        if cfg.use_dct:
            x, offsets = self._offsets(e, corr, points, K, corr_valid)
            pix_depth = torch.gather(fine_depth, 1, corr.pixel_idx)
            off = offset_loss(
                x,
                offsets,
                corr.pixels,
                pix_depth,
                K,
                R_gt,
                t_gt,
                valid=corr_valid,
                reduction="none",
            )
            offset = _per_sample_mean(off, corr_valid & (pix_depth > 0))
            x = x + offsets
        else:  # the no-DCT model: the matched points as they are, no offset loss
            x, offset = gather(points, corr.point_idx), zero
        csd, pose, converged = zero, zero, image.new_ones(())
        if cfg.gamma > 0 or cfg.delta > 0:
            R, t, ok = self._training_pose(K, x, corr, corr_valid, generator)
            converged = ok.to(x.dtype).mean()
            if cfg.gamma > 0:
                csd = self._csd_term(image, points, K, truth, R, t, ok, generator)
            if cfg.delta > 0:
                pose = _pose_loss(points, R, t, R_gt, t_gt, ok)
        loss = (
            cfg.alpha * (coarse + fine)
            + cfg.beta * offset
            + cfg.gamma * csd
            + cfg.delta * pose
            + cfg.fine_subpixel * subpixel
        )
        return ModelOutput(loss, coarse, fine, offset, csd, converged, subpixel, pose)

    def _training_pose(
        self,
        K: torch.Tensor,
        x: torch.Tensor,
        corr: Correspondences,
        valid: torch.Tensor,
        generator: torch.Generator | None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The training pose: RANSAC's inliers, then BPnP weighted by the match weights
        (differentiable wrt them and the points ``x``); ``ok`` where BPnP converged, else
        RANSAC's pose without gradient."""
        cfg = self.config
        b, m = corr.weight.shape
        with torch.no_grad():
            init = pnp_ransac(
                x.detach(),
                corr.pixels.expand(b, -1, -1),
                K,
                threshold=cfg.train_threshold,
                num_hypotheses=cfg.train_hypotheses,
                refine_rounds=1,
                generator=generator,
            )
        keep = (init.inliers & valid).to(x.dtype)
        w = corr.weight * keep
        w = w / w.detach().sum(1, keepdim=True).clamp_min(1e-12) * m
        with warnings.catch_warnings():
            # a sample that runs out of its 10 iterations keeps RANSAC's pose below (``ok``):
            # bpnp's warning about their zero gradient is for callers that do not check
            warnings.filterwarnings("ignore", "bpnp: .* did not converge", UserWarning)
            sol = bpnp(
                x,
                corr.pixels.expand(b, -1, -1),
                K,
                w,
                pose_init=(init.R, init.t),
                max_iters=10,
                hessian=cfg.hessian,
            )
        ok = sol.converged & init.converged & (keep.sum(1) >= 6)
        R = torch.where(ok[:, None, None], sol.R, init.R.detach())
        t = torch.where(ok[:, None], sol.t, init.t.detach())
        return R, t, ok

    def _csd_term(
        self,
        image: torch.Tensor,
        points: torch.Tensor,
        K: torch.Tensor,
        depth: torch.Tensor,
        R: torch.Tensor,
        t: torch.Tensor,
        ok: torch.Tensor,
        generator: torch.Generator | None,
    ) -> torch.Tensor:
        b = image.shape[0]
        rendered = render_depth(points, R, t, K, tuple(image.shape[-2:]), gradient="warp")
        csd = self._csd_op(image.device)
        latents = self._latent_fn(image, depth).detach()
        mask = (rendered.detach() > 0) & ok[:, None, None, None]
        out = csd(latents, rendered, mask=mask, generator=generator)
        return out.loss / b

    # -- inference ----------------------------------------------------------------------
    @torch.no_grad()
    def register(
        self,
        image: torch.Tensor,
        points: torch.Tensor,
        K: torch.Tensor,
        depth: torch.Tensor | None = None,
        *,
        use_dct: bool | None = None,
        verify: bool | None = None,
        generator: torch.Generator | None = None,
        patch_pairs: tuple[torch.Tensor, torch.Tensor] | None = None,
        pose_prior: tuple[torch.Tensor, torch.Tensor] | None = None,
        prior_sigma: float | None = None,
    ) -> Registration:
        """Register images to clouds: matching, DCT, PnP-RANSAC with BPnP refinement.

        Args:
            image: :math:`(B, 3, H, W)` RGB in ``[0, 1]``.
            points: :math:`(B, N, 3)` clouds.
            K: :math:`(B, 3, 3)` intrinsics.
            depth: :math:`(B, 1, H, W)` the image's own depth (0 where missing); required
                with ``image_input = "rgbd"``, ignored otherwise.
            use_dct: override ``config.use_dct``.
            verify: ``False`` turns the geometric verification of the coarse matches off
                (``config.coarse_verify``); ``None`` or ``True``: the config's.
            generator: RANSAC's random draws.
            patch_pairs: ``(patch_idx, node_idx)``, each :math:`(B, K)` int64, to use in
                place of the predicted coarse matches (e.g. ground-truth pairs, which
                evaluates everything after the coarse level on its own). The nodes are
                those of the point encoder (farthest point sampling, deterministic).
            pose_prior: ``(R, t)``, :math:`(B, 3, 3)` and :math:`(B, 3)`: a rough
                cloud-to-camera pose (odometry, a previous frame) that guides the coarse
                matching (:func:`~diffreg_ops.models.pose_prior_logits`); default: the
                identity when the prior is on.
            prior_sigma: the prior's ``sigma`` (override ``config.coarse_prior_sigma``);
                0 turns it off.

        Returns:
            :class:`Registration`.

        Raises:
            ShapeError: bad shapes.
            ValueError: a negative ``prior_sigma``, or ``pose_prior`` with no ``sigma``.
        """
        cfg = self.config
        sigma = cfg.coarse_prior_sigma if prior_sigma is None else prior_sigma
        if not sigma >= 0:
            raise ValueError(f"prior_sigma: expected >= 0, got {sigma!r}")
        if pose_prior is not None and sigma == 0:
            raise ValueError("pose_prior: needs a prior sigma > 0 (prior_sigma or the config's)")
        b = image.shape[0]
        lift_gen = torch.Generator(device=image.device).manual_seed(0)  # deterministic lifting
        e = self.encode(image, points, K, depth, lift_gen)
        sim = e.coarse_2d @ e.coarse_3d.transpose(1, 2)
        if e.patch_valid is not None:  # image patches without depth are never matched
            sim = sim.masked_fill(~e.patch_valid[..., None], -10.0)
        plain_sim = sim
        temp = cfg.ranking_temperature  # inference may rank sharper than training
        if sigma > 0:
            if pose_prior is None:
                eye = torch.eye(3, dtype=sim.dtype, device=sim.device)
                pose_prior = (eye.expand(b, 3, 3), sim.new_zeros(b, 3))
            prior = pose_prior_logits(e.patch_rays, e.nodes, *pose_prior, sigma)
            sim = sim + temp * prior  # logits sim / T + log-prior
        scores = dual_softmax(sim, temp).flatten(1)
        nc = e.coarse_3d.shape[1]
        num = min(cfg.test_patches, scores.shape[1])
        verified = None
        if patch_pairs is None and cfg.coarse_verify > 0 and verify is not False:
            assert e.centres is not None  # coarse_verify > 0 needs an rgbd model
            verified = verify_patch_pairs(
                scores.reshape(sim.shape),
                e.centres,
                e.nodes,
                num,
                cfg.coarse_verify,
                candidates=min(cfg.verify_candidates, scores.shape[1]),
                num_hypotheses=cfg.verify_hypotheses,
                patch_valid=e.patch_valid,
                generator=generator,
            )
            patch_idx, node_idx = verified.patch_idx, verified.node_idx
            score = torch.gather(scores, 1, patch_idx * nc + node_idx)
        elif patch_pairs is None:
            top = scores.topk(num, dim=1)
            patch_idx, node_idx, score = top.indices // nc, top.indices % nc, top.values
        else:
            patch_idx, node_idx = patch_pairs
            score = torch.gather(scores, 1, patch_idx * nc + node_idx)
        seed = None
        if verified is None and patch_pairs is None and cfg.coarse_pnp > 0:
            # the 2-D counterpart of the verification: PnP-RANSAC on the coarse matches
            Kb = K.expand(b, 3, 3) if K.dim() == 2 else K
            seed = coarse_pnp(
                scores.reshape(sim.shape),
                e.nodes,
                Kb,
                image.shape[-1],
                ImageEncoder.patch,
                candidates=min(cfg.verify_candidates, scores.shape[1]),
                threshold=cfg.coarse_pnp,
                num_hypotheses=cfg.ransac_hypotheses,
                generator=generator,
            )
            if cfg.coarse_rank > 0:  # the pairs its pose projects onto their patch first
                patch_idx, node_idx, _ = rank_by_pose(
                    scores.reshape(sim.shape),
                    e.nodes,
                    seed.R,
                    seed.t,
                    Kb,
                    image.shape[-1],
                    ImageEncoder.patch,
                    num,
                    cfg.coarse_rank,
                )
                score = torch.gather(scores, 1, patch_idx * nc + node_idx)
        corr, pixel_sets, point_sets = self._correspondences(e, patch_idx, node_idx, score)
        if cfg.subpixel:
            expected = subpixel_expectation(
                e.fine_2d,
                e.fine_3d,
                pixel_sets,
                point_sets,
                e.grid,
                cfg.temperature,
                cfg.centre_features,
            )
            corr = corr._replace(pixels=subpixel_pixels(corr, expected, point_sets, cfg.per_patch))
        x = self._matched_points(e, corr, points, K, use_dct)
        pixels = corr.pixels.expand(b, -1, -1)
        # with a verified rigid motion, BPnP refines from it on the matches it reprojects
        # within verify_threshold (and, with fine_verify, that agree with it in 3-D);
        # otherwise PnP-RANSAC draws its own hypotheses
        pose_init, mask, draw = None, None, None
        seeded = verified is not None
        if seed is not None:
            pose_init, seeded = (seed.R, seed.t), True
            draw = cfg.coarse_seed == "hypothesis"
        if verified is not None:
            pose_init = (verified.R, verified.t)
            if cfg.fine_verify:
                assert depth is not None  # verified implies an rgbd model
                s = ImageEncoder.stride
                z = torch.gather(depth[:, 0, ::s, ::s].flatten(1), 1, corr.pixel_idx)
                lifted = backproject_pixels(pixels, z, K)
                R0, t0, mask = refit_rigid(
                    x.detach(), lifted, *pose_init, cfg.fine_verify, valid=z > 0
                )
                pose_init = (R0, t0)
        if verified is not None and cfg.verified_pose == "rigid":
            # the verified (and refit) motion is the pose; without the fine verification its
            # inliers are the matches it reprojects within the threshold
            assert pose_init is not None  # set from the verified motion above
            R, t = pose_init
            if mask is None:
                uv, zc = project_points(x, K, R, t)
                mask = ((uv - pixels).norm(dim=-1) < cfg.verify_threshold) & (zc > 0)
            inliers, converged = mask, torch.ones(b, dtype=torch.bool, device=x.device)
        else:
            sol = pnp_ransac(
                x,
                pixels,
                K,
                threshold=cfg.verify_threshold if seeded else cfg.ransac_threshold,
                num_hypotheses=cfg.ransac_hypotheses,
                hessian=cfg.hessian,
                generator=generator,
                pose_init=pose_init,
                mask=mask,
                draw=draw,
                weights=corr.weight.to(x.dtype) if cfg.fine_weighted else None,
            )
            R, t, inliers, converged = sol.R, sol.t, sol.inliers, sol.converged
        if cfg.guided_sigma > 0 and verified is None and patch_pairs is None:
            for _ in range(cfg.guided_passes):
                reg = self._guided_pass(e, plain_sim, points, K, R, t, use_dct, generator)
                R, t = reg.R, reg.t
            return reg
        return Registration(
            R,
            t,
            x,
            corr.pixels,
            corr.weight,
            inliers,
            converged,
            patch_idx,
            node_idx,
            e.groups,
        )
