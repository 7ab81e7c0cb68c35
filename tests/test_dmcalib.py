"""DM-Calib calibration: sampler math with an oracle UNet, exact K through a pass-through VAE,
reproducibility, batching, loading (tiny models the tests build)."""

# ruff: noqa: E402  (imports follow the importorskip guards)
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("diffusers")
pytest.importorskip("transformers")

from calib.camera import Intrinsics
from calib.camera_image import encode
from calib.dmcalib import (
    DMCalib,
    DMCalibResult,
    confidence_from_spread,
    estimate_dmcalib,
    letterbox_geometry,
    preprocess,
)
from calib.sd_components import CheckpointError
from tests import dm_tiny


@pytest.fixture(autouse=True, scope="module")
def _one_torch_thread():
    with dm_tiny.torch_single_thread():
        yield

EMBED = torch.zeros(1, 2, dm_tiny.TEXT_DIM)


class OracleUNet(torch.nn.Module):
    """Returns the exact v-prediction for a known clean latent x0 (and checks the 8-channel input)."""

    def __init__(self, x0: torch.Tensor, alphas_cumprod: torch.Tensor, cond: torch.Tensor | None = None):
        super().__init__()
        self.x0, self.alphas, self.cond = x0, alphas_cumprod, cond
        self.config = SimpleNamespace(in_channels=8, cross_attention_dim=dm_tiny.TEXT_DIM)
        self.calls = 0

    def forward(self, x, t, encoder_hidden_states=None, return_dict=True):
        assert x.shape[1] == 8 and encoder_hidden_states.shape[0] == x.shape[0]
        if self.cond is not None:  # channels 4..7 are the image latent
            torch.testing.assert_close(x[:, 4:], self.cond[: x.shape[0]], rtol=0, atol=0)
        a = self.alphas[int(t)].double()
        xt, x0 = x[:, :4].double(), self.x0[: x.shape[0]].double()
        eps = (xt - a.sqrt() * x0) / (1 - a).sqrt()
        self.calls += 1
        return ((a.sqrt() * eps - (1 - a).sqrt() * x0).to(x.dtype),)


class ZeroUNet(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.config = SimpleNamespace(in_channels=8, cross_attention_dim=dm_tiny.TEXT_DIM)

    def forward(self, x, t, encoder_hidden_states=None, return_dict=True):
        return (torch.zeros_like(x[:, :4]),)


class PassThroughVAE(torch.nn.Module):
    """Stand-in VAE: decode returns the known Camera Image of the image each row belongs to (rows are
    image-major, `ensemble` per image), plus `wobble` x the (nearest-upsampled) latent; encode
    records its input and returns 8x8-average-pooled RGB + gray as the latent."""

    def __init__(self, maps: list[np.ndarray], ensemble: int, wobble: float = 0.0):
        super().__init__()
        self.maps = [torch.from_numpy(m).permute(2, 0, 1).float() for m in maps]  # (3, R, R) in [-1, 1]
        self.ensemble, self.wobble, self.row, self.encoded = ensemble, wobble, 0, []
        self.config = SimpleNamespace(block_out_channels=(1, 1, 1, 1), scaling_factor=0.18215)

    def encode(self, x):
        self.encoded.append(x.clone())
        self.row = 0
        pooled = torch.nn.functional.avg_pool2d(x, 8)
        latent = torch.cat([pooled, pooled.mean(1, keepdim=True)], dim=1)
        return SimpleNamespace(latent_dist=SimpleNamespace(mode=lambda: latent))

    def decode(self, z, return_dict=True):
        rows = []
        for k in range(z.shape[0]):
            base = self.maps[(self.row + k) // self.ensemble]
            up = torch.nn.functional.interpolate(z[k : k + 1, :3], scale_factor=8, mode="nearest")[0]
            rows.append((base + self.wobble * torch.tanh(up)).clamp(-1, 1))
        self.row += z.shape[0]
        return (torch.stack(rows),)


def true_map(K: Intrinsics, res: int) -> np.ndarray:
    """The Camera Image a perfect model would draw for K: (res, res, 3), -1 in the letterbox bands."""
    _, (w2, h2), (left, right, top, bottom) = letterbox_geometry(K.width, K.height, res)
    inner = encode(K.resized_to(w2, h2))
    out = -np.ones((res, res, 3), np.float32)
    out[top : res - bottom, left : res - right] = inner
    return out


def scheduler_config(**overrides):
    return dict(dm_tiny.SD21_SCHEDULER_CONFIG, **overrides)


# --- preprocessing ----------------------------------------------------------------------------------
@pytest.mark.parametrize("size", [(640, 480), (480, 640), (500, 500), (1001, 333), (100, 80)])
def test_letterbox_geometry_matches_reference_rules(size):
    W, H = size
    (w1, h1), (w2, h2), (l, r, t, b) = letterbox_geometry(W, H)
    f = min(768 / W, 768 / H)
    assert (w1, h1) == (int(W * f), int(H * f))
    assert max(w2, h2) == 768 and l + r + w2 == 768 and t + b + h2 == 768
    assert (t, l) == ((768 - h2) // 2, (768 - w2) // 2)


def test_preprocess_letterbox_is_minus_one_and_image_in_range():
    img = np.full((60, 100, 3), 0.5, np.float32)
    x, orig, proc, (l, r, t, b) = preprocess(img, 96)
    assert orig == (100, 60) and proc == (96, 57) and (l, r, t, b) == (0, 0, 19, 20)
    assert x.shape == (1, 3, 96, 96)
    assert torch.all(x[..., :t, :] == -1) and torch.all(x[..., 96 - b :, :] == -1)
    torch.testing.assert_close(x[..., t : 96 - b, :], torch.full((1, 3, 57, 96), 2 * 128 / 255 - 1))


# --- the sampler -------------------------------------------------------------------------------------
@pytest.mark.parametrize("alpha_to_one", [False, True])
def test_oracle_unet_sampler_reaches_the_target_latent(alpha_to_one):
    vae = dm_tiny.tiny_vae()
    cfg = scheduler_config(set_alpha_to_one=alpha_to_one)
    gen = torch.Generator().manual_seed(1)
    x0 = torch.randn(3, 4, 8, 8, generator=gen)
    cond = torch.randn(3, 4, 8, 8, generator=gen)
    from diffusers import DDIMScheduler

    alphas = DDIMScheduler.from_config(cfg).alphas_cumprod
    unet = OracleUNet(x0, alphas, cond)
    model = DMCalib(unet, vae, EMBED, cfg, processing_res=64)
    noise = model.initial_noise(666, 3)
    final = model.denoise(cond, noise, steps=20)
    assert unet.calls == 20
    if alpha_to_one:
        torch.testing.assert_close(final, x0, atol=2e-5, rtol=0)
    else:
        # SD 2.1 keeps alpha_bar_0 = 1 - beta_0 at the last step: x = sqrt(a0) x0 + sqrt(1 - a0) eps,
        # with eps the noise direction fixed by the first step (exact predictions keep it constant).
        a0, a_t = alphas[0].double(), alphas[951].double()
        eps = (noise.double() - a_t.sqrt() * x0.double()) / (1 - a_t).sqrt()
        expected = a0.sqrt() * x0.double() + (1 - a0).sqrt() * eps
        torch.testing.assert_close(final.double(), expected, atol=2e-5, rtol=0)
        assert float((final - x0).abs().max()) < 0.2


def test_member_chunks_give_the_same_latents():
    vae, unet = dm_tiny.tiny_vae(), dm_tiny.tiny_unet()
    cond = torch.randn(3, 4, 8, 8, generator=torch.Generator().manual_seed(2))
    whole = DMCalib(unet, vae, EMBED, scheduler_config(), processing_res=64)
    one_by_one = DMCalib(unet, vae, EMBED, scheduler_config(), processing_res=64, max_batch=1)
    noise = whole.initial_noise(7, 3)
    torch.testing.assert_close(whole.denoise(cond, noise, 4), one_by_one.denoise(cond, noise, 4), atol=1e-5, rtol=1e-5)


# --- K through a pass-through VAE --------------------------------------------------------------------
@pytest.mark.parametrize(
    "K",
    [
        Intrinsics(520.0, 520.0, 235.0, 330.0, 480, 640),  # portrait
        Intrinsics(700.0, 690.0, 655.3, 350.8, 1280, 720),  # landscape, fx != fy, off-centre
        Intrinsics(300.0, 300.0, 249.5, 249.5, 500, 500),  # square
    ],
    ids=["portrait", "landscape", "square"],
)
def test_calibrate_returns_the_true_K_at_the_original_size(K):
    res = 768
    vae = PassThroughVAE([true_map(K, res)], ensemble=3)
    model = DMCalib(ZeroUNet(), vae, EMBED, scheduler_config())
    image = np.random.default_rng(0).random((K.height, K.width, 3)).astype(np.float32)
    result = model.calibrate(image, steps=2, ensemble=3)
    assert isinstance(result, DMCalibResult)
    assert result.camera_image.shape == (3, 768, 768) and result.camera_image.dtype == np.float32
    np.testing.assert_allclose(result.camera_image * 255, np.round(result.camera_image * 255), atol=1e-3)  # 8-bit levels
    _, proc, pad = letterbox_geometry(K.width, K.height, res)
    assert result.padding == pad and result.processing_size == proc
    k = result.intrinsics
    assert (k.width, k.height) == (K.width, K.height)
    assert k.fx == pytest.approx(K.fx, rel=3e-3) and k.fy == pytest.approx(K.fy, rel=3e-3)
    assert k.cx == pytest.approx(K.cx, abs=0.3 * K.width / proc[0]) and k.cy == pytest.approx(K.cy, abs=0.3 * K.height / proc[1])
    assert max(result.spread.values()) < 1e-9 and len(result.members) == 3
    assert vae.encoded[0].shape == (1, 3, 768, 768)  # one encode; members share it


def _wobbly_model(maps, ensemble, max_batch=None):
    vae = PassThroughVAE(maps, ensemble=ensemble, wobble=0.02)
    return DMCalib(dm_tiny.tiny_unet(), vae, EMBED, scheduler_config(), processing_res=128, max_batch=max_batch)


def test_seeded_runs_are_bit_reproducible_and_seeds_matter():
    K = Intrinsics(150.0, 150.0, 79.5, 59.5, 160, 120)
    image = np.random.default_rng(1).random((120, 160, 3)).astype(np.float32)
    a = _wobbly_model([true_map(K, 128)], 3).calibrate(image, steps=3, ensemble=3, seed=5)
    b = _wobbly_model([true_map(K, 128)], 3).calibrate(image, steps=3, ensemble=3, seed=5)
    c = _wobbly_model([true_map(K, 128)], 3).calibrate(image, steps=3, ensemble=3, seed=6)
    assert np.array_equal(a.camera_image, b.camera_image) and a.intrinsics == b.intrinsics
    assert not np.array_equal(a.camera_image, c.camera_image)
    assert a.spread["fx"] > 0 and a.intrinsics.fx == pytest.approx(150.0, rel=0.05)
    latents = _wobbly_model([true_map(K, 128)], 3).initial_noise(5, 3)
    d = _wobbly_model([true_map(K, 128)], 3).calibrate(image, steps=3, ensemble=3, seed=0, latents=latents)
    assert np.array_equal(a.camera_image, d.camera_image)  # given latents replace the seeded noise
    with pytest.raises(ValueError, match="latents must be"):
        _wobbly_model([true_map(K, 128)], 3).calibrate(image, steps=3, ensemble=2, latents=latents)


def test_batch_and_single_agree():
    K1 = Intrinsics(150.0, 150.0, 79.5, 59.5, 160, 120)
    K2 = Intrinsics(90.0, 95.0, 40.0, 70.0, 90, 140)
    rng = np.random.default_rng(2)
    im1, im2 = rng.random((120, 160, 3)).astype(np.float32), rng.random((140, 90, 3)).astype(np.float32)
    maps = [true_map(K1, 128), true_map(K2, 128)]
    batch = _wobbly_model(maps, 2).calibrate([im1, im2], steps=3, ensemble=2)
    singles = [_wobbly_model([maps[i]], 2).calibrate(im, steps=3, ensemble=2) for i, im in enumerate((im1, im2))]
    chunked = _wobbly_model(maps, 2, max_batch=1).calibrate([im1, im2], steps=3, ensemble=2)
    for one, many, chunk in zip(singles, batch, chunked):
        np.testing.assert_allclose(one.camera_image, many.camera_image, atol=1.01 / 255)
        assert np.mean(one.camera_image != many.camera_image) < 1e-3
        np.testing.assert_allclose(one.intrinsics.K, many.intrinsics.K, rtol=1e-3, atol=0.05)
        np.testing.assert_allclose(chunk.intrinsics.K, many.intrinsics.K, rtol=1e-3, atol=0.05)


def test_confidence_from_spread():
    K = Intrinsics(500.0, 500.0, 320.0, 240.0, 640, 480)
    res = DMCalibResult(K, np.zeros((3, 8, 8), np.float32), (0, 0, 0, 0), (640, 480), [K, K, K],
                        {"fx": 0.0, "fy": 0.0, "cx": 0.0, "cy": 0.0})
    assert confidence_from_spread(res) == pytest.approx(0.95)
    res.spread = {"fx": 15.0, "fy": 0.0, "cx": 0.0, "cy": 0.0}  # 3 % -> halved
    assert confidence_from_spread(res) == pytest.approx(0.475)
    res.members = [K]
    assert confidence_from_spread(res) == pytest.approx(0.475)


# --- loading -----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    root = tmp_path_factory.mktemp("dm")
    base = dm_tiny.write_base(root / "base", "hf_cache")
    weights = dm_tiny.write_weights_root(root / "weights", "calib")
    return weights, base


def test_from_pretrained_runs_the_real_components(checkpoint):
    weights, base = checkpoint
    model = DMCalib.from_pretrained(weights, base=base, processing_res=64, attention_slicing=True)
    assert model.latent_side == 8 and tuple(model.prompt_embeds.shape) == (1, 2, dm_tiny.TEXT_DIM)
    image = torch.rand(1, 3, 64, 64) * 2 - 1
    cond = model.encode_image(image).repeat(2, 1, 1, 1)
    final = model.denoise(cond, model.initial_noise(666, 2), steps=2)
    maps = model.decode_latents(final)
    assert maps.shape == (2, 3, 64, 64) and float(maps.min()) >= 0 and float(maps.max()) <= 1
    again = model.decode_latents(model.denoise(cond, model.initial_noise(666, 2), steps=2))
    assert torch.equal(maps, again)


def test_from_pretrained_rejects_wrong_pieces(tmp_path, checkpoint, monkeypatch):
    _weights, base = checkpoint
    four = dm_tiny.write_weights_root(tmp_path / "four", "calib/unet", unet=dm_tiny.tiny_unet(in_channels=4))
    with pytest.raises(CheckpointError, match="in_channels=4"):
        DMCalib.from_pretrained(four, base=base)
    monkeypatch.delenv("DMCALIB_WEIGHTS", raising=False)
    with pytest.raises(CheckpointError, match="juneyoung9/DM-Calib"):
        DMCalib.from_pretrained(None, base=base)
    wide = dm_tiny.write_weights_root(tmp_path / "wide", "calib", unet=dm_tiny.tiny_unet(cross_attention_dim=16))
    with pytest.raises(CheckpointError, match="not Stable Diffusion 2.1"):
        DMCalib.from_pretrained(wide, base=base)


def test_estimator_reads_options_and_environment(checkpoint, monkeypatch):
    weights, base = checkpoint
    monkeypatch.setenv("DMCALIB_WEIGHTS", str(weights))
    monkeypatch.setenv("DMCALIB_BASE", str(base))
    K = Intrinsics(60.0, 60.0, 31.5, 23.5, 64, 48)
    model = DMCalib.from_pretrained(None, processing_res=64)
    model.vae = PassThroughVAE([true_map(K, 64)], ensemble=2)
    from calib import dmcalib

    monkeypatch.setattr(dmcalib, "_cached_model", lambda *a, **k: model)
    request = SimpleNamespace(inputs=[np.zeros((48, 64, 3), np.float32)], names=["a"], sizes=[(64, 48)], known={},
                              options={"steps": 2, "ensemble": 2})
    (est,) = estimate_dmcalib(request)
    assert est.intrinsics.fx == pytest.approx(60.0, rel=0.02) and 0 < est.confidence <= 0.95
    assert "2 member(s)" in est.note and est.extra["spread"]["fx"] == 0.0
    assert math.isfinite(est.intrinsics.cx)


def test_bfloat16_runs_and_stays_close_to_float32(checkpoint):
    weights, base = checkpoint
    ref = DMCalib.from_pretrained(weights, base=base, processing_res=64)
    half = DMCalib.from_pretrained(weights, base=base, processing_res=64, dtype="bfloat16")
    assert next(half.unet.parameters()).dtype == torch.bfloat16
    image = torch.rand(1, 3, 64, 64) * 2 - 1
    maps = []
    for model in (ref, half):
        cond = model.encode_image(image).repeat(2, 1, 1, 1)
        final = model.denoise(cond, model.initial_noise(1, 2), steps=3)
        assert final.dtype == torch.float32  # the scheduler state stays float32
        maps.append(model.decode_latents(final))
    assert maps[1].dtype == torch.float32
    assert float((maps[0] - maps[1]).abs().mean()) < 0.05


def test_estimator_reports_an_unfittable_map_as_a_failed_estimate(monkeypatch):
    K = Intrinsics(60.0, 60.0, 31.5, 23.5, 64, 48)
    flat = -np.ones((64, 64, 3), np.float32)  # every angle saturated: nothing to fit

    class KeyedVAE(PassThroughVAE):
        """Dark images get the unfittable map, bright ones the true one."""

        def decode(self, z, return_dict=True):
            keys = [int(float(x.mean()) > 0) for x in self.encoded[-1]]
            rows = [self.maps[keys[(self.row + k) // self.ensemble]] for k in range(z.shape[0])]
            self.row += z.shape[0]
            return (torch.stack(rows),)

    model = DMCalib(ZeroUNet(), KeyedVAE([flat, true_map(K, 64)], ensemble=2), EMBED, scheduler_config(),
                    processing_res=64)
    from calib import dmcalib

    monkeypatch.setattr(dmcalib, "_cached_model", lambda *a, **k: model)
    dark, bright = np.zeros((48, 64, 3), np.float32), np.ones((48, 64, 3), np.float32)
    request = SimpleNamespace(inputs=[dark, bright], names=["a", "b"], sizes=[(64, 48)] * 2, known={},
                              options={"steps": 1, "ensemble": 2, "dmcalib_weights": "x"})
    first, second = estimate_dmcalib(request)
    assert first.intrinsics is None and "could not be fitted" in first.note and first.confidence == 0.0
    assert second.intrinsics.fx == pytest.approx(60.0, rel=0.02)
