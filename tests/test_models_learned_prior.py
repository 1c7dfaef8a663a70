"""Tests of diffreg_ops.models.learned_prior and train_prior: the learned CSD prior.

Tiny priors are built from config and trained for a few steps here; the shipped prior is
loaded from the package, offline.
"""

from __future__ import annotations

import json
import math
import socket
from pathlib import Path

import pytest
import torch

import diffreg_ops as dro
from diffreg_ops.cli import main
from diffreg_ops.csd_prior import controlnet_unet
from diffreg_ops.models import (
    PixelLatents,
    PriorConfig,
    build_prior_modules,
    load_prior_config,
    load_trained_prior,
    save_trained_prior,
)
from diffreg_ops.models.train_prior import prior_examples

# the ranking test: the CSD t range of the measurement (docs/csd.rst: 89 % of 100 held-out
# pairs ranked right at 5 deg / 20 cm) and its CI-sized bar
RANK_T_RANGE = (0.02, 0.5)
RANK_MIN_RIGHT = 6  # of 8; chance gives 4 (14 % odds of >= 6); 8 with the shipped prior

TINY = PriorConfig(
    image_size=(24, 32),
    latent_size=(12, 16),
    block_out_channels=(8, 16),
    norm_num_groups=4,
    attention_head_dim=4,
    embed_dim=8,
    conditioning_channels=4,
)

TINY_TOML = """
[prior]
image_size = [24, 32]
latent_size = [12, 16]
block_out_channels = [8, 16]
norm_num_groups = 4
attention_head_dim = 4
embed_dim = 8
conditioning_channels = 4

[data]
seed = 7
height = 24
width = 32
num_points = 256
workers = 0
shuffle_buffer = 1

[train]
out_dir = "{out}"
steps = 4
batch_size = 4
fresh = 2
buffer_size = 8
ckpt_every = 2
log_every = 1
threads = 1
warmup = 2
"""


@pytest.fixture
def no_network(monkeypatch: pytest.MonkeyPatch) -> None:
    """Any attempt to open a connection fails."""

    def refuse(*args: object, **kwargs: object) -> None:
        raise OSError("network access attempted in an offline test")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")


def _saved_tiny(folder: Path) -> tuple[torch.nn.Module, torch.nn.Module, torch.Tensor]:
    torch.manual_seed(0)
    unet, controlnet, scheduler = build_prior_modules(TINY)
    with torch.no_grad():  # a fresh ControlNet's zero convolutions: make the control act
        for name, p in controlnet.named_parameters():
            if "controlnet_" in name:
                p.normal_(0.0, 0.3)
    embeds = torch.randn(1, 1, TINY.embed_dim)
    save_trained_prior(folder, TINY, unet, controlnet, scheduler, embeds, {"step": 0})
    return unet.eval(), controlnet.eval(), embeds


def test_config_checks_sizes_and_groups() -> None:
    with pytest.raises(ValueError, match="latent_size"):
        PriorConfig(image_size=(120, 160), latent_size=(32, 40))
    with pytest.raises(ValueError, match="one factor"):
        PriorConfig(image_size=(120, 160), latent_size=(30, 80))
    assert PriorConfig().factor == 4
    with pytest.raises(ValueError, match="block_out_channels"):
        PriorConfig(block_out_channels=(12, 16), norm_num_groups=8)
    with pytest.raises(ValueError, match="attention_levels"):
        PriorConfig(attention_levels=4)
    with pytest.raises(ValueError, match="unknown keys"):
        PriorConfig.from_dict({"channels": 3})
    assert PriorConfig.from_dict(TINY.to_dict()) == TINY


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_pixel_latents_are_area_means_in_minus_one_one(dtype: torch.dtype) -> None:
    image = torch.rand(2, 3, 24, 32, dtype=dtype)
    z = PixelLatents(2)(image)
    assert z.shape == (2, 3, 12, 16) and z.dtype == dtype
    expected = 2 * image.reshape(2, 3, 12, 2, 16, 2).mean((3, 5)) - 1
    torch.testing.assert_close(z, expected)
    assert z.min() >= -1 and z.max() <= 1
    with pytest.raises(dro.ShapeError, match="image"):
        PixelLatents(2)(torch.rand(2, 1, 24, 32))
    with pytest.raises(dro.ShapeError, match="multiple"):
        PixelLatents(2)(torch.rand(2, 3, 25, 32))
    with pytest.raises(ValueError, match="factor"):
        PixelLatents(0)


def test_save_and_load_roundtrip_offline_equals_the_training_forward(
    tmp_path: Path, no_network: None
) -> None:
    unet, controlnet, embeds = _saved_tiny(tmp_path / "p")
    prior, to_latents, alphas = load_trained_prior(tmp_path / "p")
    assert isinstance(prior, dro.DiffusersControlNetPrior)
    assert prior.control_scale_factor == 1 and prior.guidance_scale == 1.0
    assert alphas.shape == (1000,) and alphas.dtype == torch.float32
    assert not any(p.requires_grad for p in prior.parameters())
    z = to_latents(torch.rand(2, 3, 24, 32))
    assert z.shape == (2, 3, 12, 16)
    z_t, t = torch.randn_like(z), torch.tensor([5, 700])
    control = dro.depth_control_image(torch.rand(2, 1, 24, 32) + 1, size=(12, 16))
    with torch.no_grad():
        expected = controlnet_unet(unet, controlnet, z_t, t, embeds.expand(2, -1, -1), control)
        got = prior(z_t, t, control)
    torch.testing.assert_close(got, expected)
    # the control image acts on the prediction
    with torch.no_grad():
        other = prior(z_t, t, control.flip(-1))
    assert (other - got).abs().max() > 1e-4


def test_load_errors_name_the_folder(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="folder"):
        load_trained_prior(tmp_path)


def test_a_missing_or_truncated_weights_file_is_named(tmp_path: Path) -> None:
    from diffreg_ops.models.train import CheckpointError

    _saved_tiny(tmp_path / "p")
    weights = tmp_path / "p" / "unet" / "diffusion_pytorch_model.safetensors"
    data = weights.read_bytes()
    weights.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match=r"unet/diffusion_pytorch_model\.safetensors: not a"):
        load_trained_prior(tmp_path / "p")
    weights.unlink()  # and no pickled .bin fallback either: the missing file is named
    with pytest.raises(FileNotFoundError, match=r"missing unet/diffusion_pytorch_model\.safe"):
        load_trained_prior(tmp_path / "p")
    weights.write_bytes(data)
    embeds = tmp_path / "p" / "prompt_embeds.safetensors"
    embeds.write_bytes(embeds.read_bytes()[:20])
    with pytest.raises(CheckpointError, match="prompt_embeds.safetensors: not a readable"):
        load_trained_prior(tmp_path / "p")


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_csd_runs_on_the_loaded_prior(tmp_path: Path, dtype: torch.dtype) -> None:
    _saved_tiny(tmp_path / "p")
    prior, to_latents, alphas = load_trained_prior(tmp_path / "p")
    latents = to_latents(torch.rand(2, 3, 24, 32, dtype=dtype))
    depth = (torch.rand(2, 1, 24, 32, dtype=dtype) + 1).requires_grad_()
    out = dro.control_side_score_distillation(
        latents, depth, prior, alphas, generator=torch.Generator().manual_seed(0)
    )
    out.loss.backward()
    assert out.grad.shape == (2, 1, 12, 16) and out.grad.dtype == dtype
    assert depth.grad is not None and depth.grad.abs().sum() > 0
    assert bool(out.finite.all())


def test_prior_examples_render_the_true_pose() -> None:
    s = dro.data.make_pairs(dro.data.make_scene(3), 1, seed=3, height=24, width=32)[0]
    lat, ctl = prior_examples(
        s.image[None].float(),
        s.points[None].float(),
        s.R[None].float(),
        s.t[None].float(),
        s.K[None].float(),
        TINY,
    )
    assert lat.shape == ctl.shape == (1, 3, 12, 16)
    depth = dro.render_depth(
        s.points[None].float(), s.R[None].float(), s.t[None].float(), s.K[None].float(), (24, 32)
    )
    torch.testing.assert_close(ctl, dro.depth_control_image(depth, size=(12, 16)))
    assert 0.9 < ctl.max() <= 1.0 and ctl.min() >= 0.0  # nearest bright, resized


def test_load_prior_config_rejects_bad_tables(tmp_path: Path) -> None:
    base = TINY_TOML.format(out=tmp_path / "o")
    bad = tmp_path / "bad.toml"
    bad.write_text(base.replace("[data]\n", '[data]\nkind = "synthetic"\n'))
    with pytest.raises(ValueError, match="stream"):
        load_prior_config(bad)
    bad.write_text(base.replace("height = 24", "height = 48"))
    with pytest.raises(ValueError, match="image_size"):
        load_prior_config(bad)
    bad.write_text(base + "\n[model]\n")
    with pytest.raises(ValueError, match="unknown tables"):
        load_prior_config(bad)


def test_train_prior_smoke_and_resume(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY_TOML.format(out=tmp_path / "run"))
    assert main(["train-prior", str(cfg), "--no-progress"]) == 0
    assert "prior:" in capsys.readouterr().out
    log = [json.loads(ln) for ln in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [1, 2, 3, 4]
    assert all(r["loss"] > 0 and torch.isfinite(torch.tensor(r["loss"])) for r in log)
    info = json.loads((tmp_path / "run" / "prior" / "prior.json").read_text())
    assert info["step"] == 4 and info["config"]["latent_size"] == [12, 16]
    prior, _, _ = load_trained_prior(tmp_path / "run" / "prior")
    assert isinstance(prior, dro.DiffusersControlNetPrior)
    # resume: two more steps continue the log and the step count; a step logged after
    # last.pt (a killed run) is cut, not repeated
    with open(tmp_path / "run" / "log.jsonl", "a") as f:
        f.write('{"step": 5, "loss": -1.0}\n')
    assert main(["train-prior", str(cfg), "--no-progress", "--steps", "6"]) == 0
    log = [json.loads(ln) for ln in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [1, 2, 3, 4, 5, 6] and log[4]["loss"] != -1.0
    state = torch.load(tmp_path / "run" / "last.pt", weights_only=True)
    assert state["step"] == 6
    assert json.loads((tmp_path / "run" / "prior" / "prior.json").read_text())["step"] == 6


def test_train_prior_cli_reports_bad_config(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["train-prior", str(tmp_path / "missing.toml")]) == 2
    assert "train-prior" in capsys.readouterr().err


def test_the_shipped_prior_loads_offline_and_is_small(no_network: None) -> None:
    folder = Path(dro.models.__file__).parent / "checkpoints" / "prior"
    size = sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())
    assert size <= 10 * 2**20
    assert {p.name for p in folder.rglob("*.safetensors")} >= {
        "diffusion_pytorch_model.safetensors",
        "prompt_embeds.safetensors",
    }
    prior, to_latents, alphas = load_trained_prior()
    assert isinstance(prior, dro.DiffusersControlNetPrior)
    z = to_latents(torch.rand(2, 3, 120, 160))
    assert z.shape == (2, 3, 30, 40) and z.dtype == torch.float32
    control = dro.depth_control_image(torch.rand(2, 1, 120, 160) + 1, size=(30, 40))
    with torch.no_grad():
        eps = prior(z, torch.tensor([10, 900]), control)
    assert eps.shape == z.shape and torch.isfinite(eps).all()
    assert alphas.shape == (1000,) and torch.all(alphas[1:] < alphas[:-1])


def test_the_shipped_prior_ranks_the_true_pose_first() -> None:
    """The CSD residual (mean of 16 draws, the same draws for both poses, whole image) is
    lower at the depth rendered under the true pose than under a 5 deg / 20 cm perturbation,
    on pairs of a held-out seed (the CI-sized version of tools/csd_signal.py)."""
    prior, to_latents, alphas = load_trained_prior()
    csd = dro.ControlSideScoreDistillation(prior, alphas, t_range=RANK_T_RANGE)
    pairs = [
        p
        for s in (1000, 1001, 1002, 1003)
        for p in dro.data.make_pairs(dro.data.make_scene(s), 2, seed=s)
    ]
    g = torch.Generator().manual_seed(0)
    right = 0
    for p in pairs:
        points = p.points[torch.randperm(p.points.shape[0], generator=g)[:2048]][None]
        axis = torch.nn.functional.normalize(torch.randn(1, 3, generator=g), dim=1)
        shift = torch.nn.functional.normalize(torch.randn(1, 3, generator=g), dim=1) * 0.2
        R_pert = dro.axis_angle_to_matrix(axis * math.radians(5.0)) @ p.R[None]
        norms = []
        for R, t in ((p.R[None], p.t[None]), (R_pert, p.t[None] + shift)):
            depth = dro.render_depth(points, R, t, p.K[None], (120, 160)).repeat(16, 1, 1, 1)
            z = to_latents(p.image[None]).repeat(16, 1, 1, 1)
            out = csd(
                z, depth, mask=torch.ones_like(depth), generator=torch.Generator().manual_seed(1)
            )
            norms.append(out.residual_norm.mean())
        right += int(norms[0] < norms[1])
    assert right >= RANK_MIN_RIGHT, f"{right} of {len(pairs)} pairs ranked right"
