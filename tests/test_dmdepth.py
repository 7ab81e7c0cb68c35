"""depth.dmdepth: layouts, safe decoder loading, the reference formulas, and the tiny model end to end."""

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("diffusers")
pytest.importorskip("transformers")

from calib.camera import Intrinsics  # noqa: E402
from calib.sd_components import CheckpointError  # noqa: E402
from depth.dmdepth import (  # noqa: E402
    DMDepth,
    depth_camera_image,
    domain_scale,
    processing_size,
    range_map,
)
from tests import dm_tiny  # noqa: E402


def write_depth_root(root, subfolder="depth", prefix=True, decoder="safetensors", decoder_seed=7, unet=None):
    """A weights root with a tiny depth UNet and a fine-tuned (other-seed) decoder."""
    from safetensors.torch import save_file

    dm_tiny.save_unet(unet if unet is not None else dm_tiny.tiny_unet(seed=3), root / subfolder)
    dec = dm_tiny.tiny_vae(seed=decoder_seed).decoder
    state = {(f"decoder.{k}" if prefix else k): v.contiguous() for k, v in dec.state_dict().items()}
    if decoder == "safetensors":
        save_file(state, str(root / subfolder / "vae_decoder.safetensors"))
    elif decoder == "module":
        torch.save(dec, root / subfolder / "vae_decoder.pth")
    return root, dec


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    return dm_tiny.write_base(tmp_path_factory.mktemp("base"))


@pytest.fixture(scope="module")
def model(tmp_path_factory, base):
    root, _ = write_depth_root(tmp_path_factory.mktemp("weights"))
    m = DMDepth.from_pretrained(root, base=base)
    m.max_side = 64
    return m


def _decoder_equal(model, dec):
    ours = model.vae.decoder.state_dict()
    return all(torch.equal(ours[k], v) for k, v in dec.state_dict().items())


@pytest.mark.parametrize("subfolder", ["depth", "depth_safe"])
@pytest.mark.parametrize("prefix", [True, False])
def test_layouts_and_decoder_prefixes_resolve(tmp_path, base, subfolder, prefix):
    root, dec = write_depth_root(tmp_path, subfolder, prefix)
    m = DMDepth.from_pretrained(root, base=base)
    assert m.unet.config.in_channels == 8 and m.source.endswith(subfolder)
    assert _decoder_equal(m, dec)  # the fine-tuned decoder replaced the base one
    assert m.num_train_timesteps == 1000


def test_wrong_checkpoints_are_rejected(tmp_path, base):
    root4, _ = write_depth_root(tmp_path / "four", unet=dm_tiny.tiny_unet(in_channels=4))
    with pytest.raises(CheckpointError, match="in_channels=4"):
        DMDepth.from_pretrained(root4, base=base)
    nodec = tmp_path / "nodec"
    dm_tiny.save_unet(dm_tiny.tiny_unet(), nodec / "depth")
    with pytest.raises(CheckpointError, match="vae_decoder.safetensors"):
        DMDepth.from_pretrained(nodec, base=base)
    with pytest.raises(CheckpointError, match="no depth UNet found"):
        DMDepth.from_pretrained(_empty(tmp_path), base=base)
    bad = tmp_path / "bad"
    write_depth_root(bad)
    from safetensors.torch import save_file

    save_file({"conv_in.weight": torch.zeros(3, 3, 3, 3)}, str(bad / "depth" / "vae_decoder.safetensors"))
    with pytest.raises(CheckpointError, match="does not match the base VAE's decoder"):
        DMDepth.from_pretrained(bad, base=base)
    no_sched = dm_tiny.write_base(tmp_path / "base_nosched", skip=("scheduler",))
    with pytest.raises(CheckpointError, match="scheduler"):
        DMDepth.from_pretrained(write_depth_root(tmp_path / "ok")[0], base=no_sched)


def _empty(tmp_path):
    d = tmp_path / "empty"
    d.mkdir()
    return d


def test_malicious_pickled_decoder_is_refused_and_nothing_runs(tmp_path, base):
    root = tmp_path / "w"
    dm_tiny.save_unet(dm_tiny.tiny_unet(), root / "depth")
    marker = tmp_path / "executed.txt"
    dm_tiny.write_malicious_checkpoint(root / "depth" / "vae_decoder.pth", marker)
    with pytest.raises(CheckpointError, match="pickled decoder is refused.*safetensors"):
        DMDepth.from_pretrained(root, base=base)
    assert not marker.exists()
    with pytest.raises(CheckpointError, match="refused"):
        DMDepth.from_pretrained(root, base=base, allow_pickled_decoder=True)
    assert not marker.exists()


def test_legacy_pickled_decoder_module_loads_only_with_opt_in(tmp_path, base, caplog):
    root, dec = write_depth_root(tmp_path, decoder="module")
    with pytest.raises(CheckpointError, match="refused"):
        DMDepth.from_pretrained(root, base=base)
    m = DMDepth.from_pretrained(root, base=base, allow_pickled_decoder=True)
    assert _decoder_equal(m, dec)
    assert "pickled decoder" in caplog.text


# --- the reference formulas, written out independently ------------------------------------------
def test_range_mapping_and_domain_scales_match_the_reference():
    x = np.array([-25.0, -10.0, -3.0, -1.0, -0.25, 0.0, 0.5, 1.0, 4.0, 10.0, 99.0], np.float32)
    for scale_10 in (True, False):
        lim = 10.0 if scale_10 else 1.0
        expected = [(min(max(float(v), -lim), lim) / lim + 1.0) / 2.0 for v in x]
        np.testing.assert_allclose(range_map(x, scale_10), expected, rtol=0, atol=1e-7)
    assert domain_scale("indoor") == 50.0 and domain_scale("outdoor") == 150.0 and domain_scale("object") == 10.0
    for d in ("indoor", "outdoor", "object", "none"):
        assert domain_scale(d, domain_specify=False) == 150.0
    with pytest.raises(ValueError, match="domain"):
        domain_scale("underwater")
    with pytest.raises(ValueError, match="domain_specify"):
        domain_scale("none", True)
    # recommended flags: depth = (clip(x,-10,10)/10 + 1)/2 * s  <=>  x = 20 d / s - 10
    d = np.array([0.0, 7.5, 75.0, 150.0])
    np.testing.assert_allclose(range_map(20 * d / 150 - 10) * 150, d, atol=1e-4)


def test_processing_size_truncates_like_the_reference():
    assert processing_size(1242, 375) == (768, int(375 * 768 / 1242))
    assert processing_size(640, 480) == (768, 576)
    assert processing_size(480, 640) == (576, 768)
    assert processing_size(100, 50) == (768, 384)  # small images are upscaled


@pytest.mark.parametrize("size", [(1242, 375), (480, 640), (333, 333)])
def test_camera_image_frame_conversion_is_exact(size):
    W, H = size
    K = Intrinsics(0.9 * W, 0.95 * W, 0.47 * W, 0.52 * H, W, H)
    w, h = processing_size(W, H)
    rng = np.random.default_rng(0)
    small = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    rgb, cam, K_small = depth_camera_image(K, small)
    # reference: K in its own (+0.5) convention scaled by the resize, rays at (u + 0.5, v + 0.5)
    sx, sy = w / W, h / H
    fx, fy = K.fx * sx, K.fy * sy
    cx_ref, cy_ref = (K.cx + 0.5) * sx, (K.cy + 0.5) * sy
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    r = np.stack([(u - cx_ref) / fx, (v - cy_ref) / fy, np.ones_like(u)], -1)
    r /= np.linalg.norm(r, axis=-1, keepdims=True)
    theta = np.arctan2(r[..., 0], r[..., 2]) / math.pi
    phi = np.arccos(r[..., 1]) / math.pi
    theta_n = np.clip(2 * ((theta + 0.31) / 0.62 - 0.5), -1, 1)
    phi_n = np.clip(2 * ((phi - 0.21) / 0.58 - 0.5), -1, 1)
    rgb_ref = small.astype(np.float64).transpose(2, 0, 1) / 255 * 2 - 1
    gray_ref = (0.299 * rgb_ref[0] + 0.587 * rgb_ref[1] + 0.114 * rgb_ref[2]) / (0.299 + 0.587 + 0.114)
    np.testing.assert_allclose(cam[0], theta_n, atol=2e-6)
    np.testing.assert_allclose(cam[1], phi_n, atol=2e-6)
    np.testing.assert_allclose(cam[2], gray_ref, atol=1e-6)
    np.testing.assert_allclose(rgb, rgb_ref, atol=1e-6)
    assert (K_small.width, K_small.height) == (w, h)
    assert K_small.cx + 0.5 == pytest.approx(cx_ref) and K_small.fy == pytest.approx(fy)


# --- the tiny model --------------------------------------------------------------------------
def _image(W=48, H=36, seed=0):
    return np.random.default_rng(seed).random((H, W, 3)).astype(np.float32)


def test_one_unet_pass_at_t1000_with_rgb_then_camera_latent(model):
    seen = {}

    def hook(module, args, kwargs):
        seen["x"] = args[0].detach().clone()
        seen["t"] = args[1].detach().clone()
        seen["emb"] = kwargs["encoder_hidden_states"].detach().clone()
        seen["calls"] = seen.get("calls", 0) + 1

    handle = model.unet.register_forward_pre_hook(hook, with_kwargs=True)
    try:
        K = Intrinsics.centred(40.0, 48, 36)
        model.estimate(_image(), K, domain="indoor")
    finally:
        handle.remove()
    assert seen["calls"] == 1
    assert torch.all(seen["t"] == 1000.0)
    prep = model.prepare(_image(), K)
    with torch.no_grad():
        rgb_lat = model.vae.encode(torch.from_numpy(prep.rgb[None])).latent_dist.mean * 0.18215
        cam_lat = model.vae.encode(torch.from_numpy(prep.camera[None])).latent_dist.mean * 0.18215
    assert seen["x"].shape[1] == 8
    torch.testing.assert_close(seen["x"][:, :4], rgb_lat)
    torch.testing.assert_close(seen["x"][:, 4:], cam_lat)
    from calib.sd_components import prompt_embedding

    torch.testing.assert_close(seen["emb"], prompt_embedding(model.tokenizer, model.text_encoder, "indoor geometry"))


@pytest.mark.parametrize("domain,scale_10,specify", [("outdoor", True, True), ("indoor", False, True),
                                                       ("object", True, False)])
def test_depth_is_the_reference_mapping_of_the_decoder_output(model, monkeypatch, domain, scale_10, specify):
    from PIL import Image

    K = Intrinsics.centred(40.0, 48, 36)
    h_proc, w_proc = 48, 64  # 64 x 48 processing size; pretend the decoder emits 48 x 64
    x = np.linspace(-12.0, 12.0, h_proc * w_proc, dtype=np.float32).reshape(h_proc, w_proc)
    monkeypatch.setattr(model, "decode_raw", lambda latent: torch.from_numpy(x[None]).repeat(latent.shape[0], 1, 1))
    res = model.estimate(_image(), K, domain=domain, scale_10=scale_10, domain_specify=specify)
    lim = 10.0 if scale_10 else 1.0
    d01 = (np.clip(x, -lim, lim) / lim + 1) / 2
    back = np.asarray(Image.fromarray(d01.astype(np.float32), "F").resize((48, 36), Image.BICUBIC))
    s = {"indoor": 50.0, "outdoor": 150.0, "object": 10.0}[domain] if specify else 150.0
    expected = np.clip(back, 0, 1) * s
    assert res.depth.shape == (36, 48) and res.depth.dtype == np.float32
    np.testing.assert_allclose(res.depth, expected, rtol=1e-6, atol=1e-5)
    assert res.info["max_depth_m"] == s


def test_tiny_model_end_to_end_is_deterministic_and_batch_agrees(model):
    K1 = Intrinsics(40.0, 42.0, 23.0, 17.0, 48, 36)
    K2 = Intrinsics(30.0, 30.0, 24.0, 16.0, 48, 36)
    a = model.estimate(_image(seed=1), K1)
    b = model.estimate(_image(seed=1), K1)
    assert np.array_equal(a.depth, b.depth)
    assert a.depth.shape == (36, 48) and np.isfinite(a.depth).all()
    assert 0 <= a.depth.min() and a.depth.max() <= 150.0
    batch = model.estimate_batch([_image(seed=1), _image(seed=2), _image(60, 30, seed=3)],
                                 [K1, K2, Intrinsics.centred(30.0, 60, 30)], batch_size=2)
    np.testing.assert_allclose(batch[0].depth, a.depth, atol=1e-4)
    np.testing.assert_allclose(batch[1].depth, model.estimate(_image(seed=2), K2).depth, atol=1e-4)
    assert batch[2].depth.shape == (30, 60)
    # the Camera Image matters: other intrinsics give other depth
    assert not np.allclose(batch[1].depth, model.estimate(_image(seed=2), K1).depth)


def test_depth_estimate_dispatches(model, tmp_path, base):
    import depth
    from depth import api

    K = Intrinsics.centred(40.0, 48, 36)
    img = _image()
    res = depth.estimate(img, K, source="dmcalib", model=model)
    np.testing.assert_array_equal(res.depth, model.estimate(img, K).depth)
    assert res.source.startswith("dmcalib:")
    np.save(tmp_path / "d.npy", np.full((36, 48), 2.0))
    assert depth.estimate(img, K, source=tmp_path / "d.npy").source.startswith("file:")
    with pytest.raises(ValueError, match="needs the image's intrinsics"):
        depth.estimate(img, None, source="dmcalib", model=model)
    with pytest.raises(CheckpointError, match="no depth UNet found"):
        depth.estimate(img, K, source="dmcalib", weights=_empty(tmp_path), base=base)
    root, _ = write_depth_root(tmp_path / "w")
    api._MODEL_CACHE.clear()
    r1 = depth.estimate(img, K, weights=root, base=base, domain="indoor", processing_res=64)
    assert r1.depth.shape == (36, 48) and len(api._MODEL_CACHE) == 1
    assert r1.info["processing_size"] == [64, 48]
