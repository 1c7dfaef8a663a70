"""Training and evaluation read the sensor's depth as input and the clean depth as truth.

The check: an RGB-only model never reads the depth as an input, so with the sensor's depth
in ``depth`` and the clean one in ``depth_gt`` its losses and metrics must equal, exactly,
those of a run fed the clean depth everywhere, and differ from a run that takes the
sensor's depth for the truth. Any supervision term or metric still reading ``depth``
breaks the first equality.
"""

from __future__ import annotations

from functools import lru_cache
from unittest import mock

import pytest
import torch

from diffreg_ops.data import SensorNoise, SyntheticPairs
from diffreg_ops.models import ModelConfig, ReferenceModel
from diffreg_ops.models.evaluation import evaluate
from diffreg_ops.models.train import DataConfig, PreparedPairs, TrainConfig, train

TINY = {
    "coarse_dim": 16,
    "fine_dim": 8,
    "image_width": 8,
    "num_nodes": 16,
    "group_size": 8,
    "knn": 8,
    "train_patches": 8,
    "test_patches": 8,
    "per_patch": 2,
    "dct_hidden": 16,
    "train_hypotheses": 32,
    "ransac_hypotheses": 32,
}
# Kinect-like noise with many holes: the sensor's depth is a poor truth
NOISE = SensorNoise(depth_std=0.0025, drop_rate=0.1, hole_blobs=0.2, edge_holes=1)


@lru_cache(maxsize=1)
def _pairs() -> PreparedPairs:
    return PreparedPairs(SyntheticPairs(1, 2, seed=3, height=48, width=64, noise=NOISE), 256)


def _variant(depth: str, depth_gt: str) -> PreparedPairs:
    """The pairs with ``depth`` / ``depth_gt`` taken from the sensor's or the clean map."""
    items = []
    for i in range(len(_pairs())):
        s = _pairs()[i]
        maps = {"sensor": s.depth, "clean": s.depth_gt}
        items.append(s._replace(depth=maps[depth], depth_gt=maps[depth_gt]))
    return PreparedPairs(items, 256)


def _losses(model: ReferenceModel, data: PreparedPairs, pass_gt: bool = True) -> torch.Tensor:
    b = data.batch([0, 1])
    torch.manual_seed(0)
    out = model(
        b.image, b.points, b.K, b.depth, b.R, b.t,
        generator=torch.Generator().manual_seed(0),
        depth_gt=b.depth_gt if pass_gt else None,
    )  # fmt: skip
    return torch.stack([out.coarse, out.fine, out.offset, out.csd])


def test_the_data_have_a_sensor_depth_unlike_the_clean_one() -> None:
    s = _pairs()[0]
    assert float(((s.depth == 0) & (s.depth_gt > 0)).float().mean()) > 0.2


@pytest.mark.filterwarnings("ignore:bpnp")  # the untrained model's poses are far off
def test_forward_supervises_with_depth_gt_and_reads_depth_as_input() -> None:
    torch.manual_seed(0)
    # CSD on, with the stand-in prior, whose latents are made from the true depth
    rgb = ReferenceModel(ModelConfig(**TINY, gamma=0.01, csd_prior="standin")).eval()
    sensor_in = _losses(rgb, _variant("sensor", "clean"))
    clean_in = _losses(rgb, _variant("clean", "clean"))
    assert torch.equal(sensor_in, clean_in)
    truth_from_sensor = _losses(rgb, _variant("sensor", "sensor"))
    assert (truth_from_sensor != sensor_in).all()  # coarse, fine, offset, CSD
    # depth_gt=None: the depth is the truth too (as before)
    assert torch.equal(_losses(rgb, _variant("sensor", "clean"), pass_gt=False), truth_from_sensor)
    # an RGB-D model reads the sensor's depth: the clean one as input changes its losses
    torch.manual_seed(0)
    rgbd = ReferenceModel(ModelConfig(**TINY, gamma=0.0, image_input="rgbd")).eval()
    assert not torch.equal(
        _losses(rgbd, _variant("sensor", "clean")), _losses(rgbd, _variant("clean", "clean"))
    )


def test_evaluation_measures_on_depth_gt() -> None:
    torch.manual_seed(0)
    rgb = ReferenceModel(ModelConfig(**TINY)).eval()

    def metrics(data: PreparedPairs) -> tuple[float, ...]:
        s = evaluate(rgb, data, batch_size=2, progress=False, oracle_coarse=True).summary()
        return s.inlier_ratio, s.patch_inlier_ratio, s.registration_recall

    sensor_in = metrics(_variant("sensor", "clean"))
    assert sensor_in == metrics(_variant("clean", "clean"))
    truth_from_sensor = metrics(_variant("sensor", "sensor"))
    assert sensor_in[1] != truth_from_sensor[1]  # PIR: the oracle's pairs' overlaps


def test_train_feeds_the_sensor_depth_and_supervises_with_the_clean_one(tmp_path) -> None:  # type: ignore[no-untyped-def]
    data = DataConfig(
        scenes=1, pairs_per_scene=2, height=48, width=64, num_points=192, drop_rate=0.1,
        hole_blobs=0.2,
    )  # fmt: skip
    cfg = TrainConfig(out_dir=str(tmp_path), steps=1, batch_size=2, device="cpu", threads=1)
    seen = []
    forward = ReferenceModel.forward

    def spy(self, *args, **kwargs):  # type: ignore[no-untyped-def]
        seen.append((args[3], kwargs["depth_gt"]))
        return forward(self, *args, **kwargs)

    with mock.patch.object(ReferenceModel, "forward", spy):
        train(ModelConfig(**TINY, gamma=0.0), data, cfg, progress=False)
    ((depth, depth_gt),) = seen
    assert ((depth == 0) & (depth_gt > 0)).float().mean() > 0.2
    assert (depth_gt[depth > 0] == depth[depth > 0]).all()  # no depth noise asked for
