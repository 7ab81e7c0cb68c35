"""DM-Calib fine-tuning: conv_in widening, exact augmentation geometry, datasets, a short training run."""
# ruff: noqa: E402  (imports follow the importorskip guards)

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("diffusers")
pytest.importorskip("transformers")

from calib.camera import Intrinsics
from calib.camera_image import encode
from calib.dmcalib import DMCalib, letterbox_geometry
from calib.sd_components import load_base, prompt_embedding
from calib.train import (
    TrainConfig,
    TrainDataset,
    TrainSample,
    augment_scale_crop,
    dataset_from_colmap,
    dataset_from_folder,
    encode_pair,
    letterbox_sample,
    make_noise_scheduler,
    multires_noise,
    train,
    v_prediction_loss,
    widen_conv_in,
)
from tests import dm_tiny


@pytest.fixture(autouse=True, scope="module")
def _one_torch_thread():
    with dm_tiny.torch_single_thread():
        yield


def test_widened_conv_in_keeps_the_stock_output_for_a_duplicated_input():
    unet4 = dm_tiny.tiny_unet(in_channels=4, seed=1)
    x = torch.randn(2, 4, 8, 8)
    emb = torch.randn(2, 2, dm_tiny.TEXT_DIM)
    with torch.no_grad():
        ref = unet4(x, 10, encoder_hidden_states=emb).sample
        unet8 = widen_conv_in(unet4, 8)
        out = unet8(torch.cat([x, x], dim=1), 10, encoder_hidden_states=emb).sample
    assert unet8.config.in_channels == 8 and unet8.conv_in.weight.shape[1] == 8
    torch.testing.assert_close(out, ref, atol=1e-5, rtol=1e-5)


def test_scale_crop_augmentation_updates_K_exactly():
    W, H = 80, 60
    k = Intrinsics(70.0, 75.0, 38.2, 31.7, W, H)
    u, v = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    ramp = np.stack([u / W, v / H, np.zeros_like(u)], axis=-1)  # encodes the source coordinate
    for seed in range(4):
        out, k2 = augment_scale_crop(ramp, k, np.random.default_rng(seed), 2.0)
        assert out.shape == ramp.shape and (k2.width, k2.height) == (W, H)
        src_u, src_v = out[2:-2, 2:-2, 0] * W, out[2:-2, 2:-2, 1] * H  # bilinear is exact on a ramp
        du, dv = np.meshgrid(np.arange(2, W - 2), np.arange(2, H - 2))
        inside = (src_u > 1) & (src_u < W - 2) & (src_v > 1) & (src_v < H - 2)
        # same ray: (u_src - c) / f == (u_dst - c') / f'
        np.testing.assert_allclose(((src_u - k.cx) / k.fx)[inside], ((du - k2.cx) / k2.fx)[inside], atol=1e-4)
        np.testing.assert_allclose(((src_v - k.cy) / k.fy)[inside], ((dv - k2.cy) / k2.fy)[inside], atol=1e-4)
        assert k2.fx >= k.fx and k2.fx <= 2 * k.fx


def test_letterbox_sample_matches_the_inference_frame():
    k = Intrinsics(50.0, 50.0, 49.5, 29.5, 100, 60)
    rgb = np.random.default_rng(0).random((60, 100, 3)).astype(np.float32)
    img, cam, pad = letterbox_sample(rgb, k, 64)
    _, (w2, h2), pad_ref = letterbox_geometry(100, 60, 64)
    assert pad == pad_ref
    l, r, t, b = pad
    assert np.all(cam[:, :t] == -1) and np.all(img[:, 64 - b :] == -1)
    expected = encode(k.resized_to(w2, h2))
    np.testing.assert_allclose(cam[:2, t : 64 - b, l : 64 - r], expected[..., :2].transpose(2, 0, 1), atol=1e-6)
    _, cam2, _ = letterbox_sample(rgb, k, 64, np.random.default_rng(3), letterbox_prob=1.0)
    assert (cam2 == -1).sum() > (cam == -1).sum()


def test_multires_noise_is_seeded_and_unit_variance():
    a = multires_noise((2, 4, 16, 16), torch.Generator().manual_seed(0))
    b = multires_noise((2, 4, 16, 16), torch.Generator().manual_seed(0))
    assert torch.equal(a, b)
    torch.testing.assert_close(a.flatten(1).std(dim=1), torch.ones(2), atol=1e-5, rtol=0)


def _write_image(path, rgb):
    from PIL import Image

    Image.fromarray((rgb * 255).astype(np.uint8)).save(path)


def test_folder_and_colmap_datasets(tmp_path):
    rng = np.random.default_rng(0)
    folder = tmp_path / "set"
    folder.mkdir()
    for name in ("a.png", "b.png"):
        _write_image(folder / name, rng.random((30, 40, 3)))
    (folder / "intrinsics.json").write_text(json.dumps({"a.png": Intrinsics(80, 80, 39.5, 29.5, 80, 60).to_dict()}))
    ds = dataset_from_folder(folder)
    assert len(ds) == 1 and ds.samples[0].intrinsics == Intrinsics(40, 40, 19.5, 14.5, 40, 30)

    model = tmp_path / "scene" / "sparse" / "0"
    model.mkdir(parents=True)
    (tmp_path / "scene" / "images").mkdir()
    _write_image(tmp_path / "scene" / "images" / "x.png", rng.random((30, 40, 3)))
    (model / "cameras.txt").write_text("1 PINHOLE 40 30 45 46 20.5 15.5\n")
    (model / "images.txt").write_text("1 1 0 0 0 0 0 0 1 x.png\n\n")
    (model / "points3D.txt").write_text("")
    ds = dataset_from_colmap(tmp_path / "scene")
    assert len(ds) == 1 and ds.samples[0].intrinsics == Intrinsics(45, 46, 20.0, 15.0, 40, 30)


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    root = tmp_path_factory.mktemp("train")
    base = dm_tiny.write_base(root / "base")
    dm_tiny.save_unet(dm_tiny.tiny_unet(in_channels=4, seed=2), base / "unet")
    rng = np.random.default_rng(0)
    sets = []
    for name, (w, h, f) in {"wide": (64, 48, 40.0), "tele": (48, 64, 90.0)}.items():
        samples = [TrainSample(rng.random((h, w, 3)).astype(np.float32), Intrinsics(f, f, (w - 1) / 2, (h - 1) / 2, w, h))
                   for _ in range(2)]
        sets.append(TrainDataset(name, samples))
    return root, base, sets


def _fixed_loss(unet, base, sets):
    comps = load_base(base)
    emb = prompt_embedding(comps.tokenizer, comps.text_encoder, "")
    pairs = [letterbox_sample(np.asarray(s.image), s.intrinsics, 64) for d in sets for s in d.samples]
    images = torch.from_numpy(np.stack([p[0] for p in pairs]))
    cams = torch.from_numpy(np.stack([p[1] for p in pairs]))
    cond, target = encode_pair(comps.vae, images, cams)
    gen = torch.Generator().manual_seed(123)
    total = 0.0
    with torch.no_grad():
        for t in (100, 400, 700, 950):
            noise = torch.randn(target.shape, generator=gen)
            tt = torch.full((target.shape[0],), t)
            total += float(v_prediction_loss(unet.eval(), emb, make_noise_scheduler(comps.scheduler_config), cond, target, noise, tt))
    return total / 4


def test_short_training_run_lowers_the_loss_and_writes_a_loadable_checkpoint(toy):
    root, base, sets = toy
    out = root / "out"
    config = TrainConfig(base=base, out=out, steps=30, batch_size=2, lr=2e-3, resolution=64, save_every=15, seed=0,
                         letterbox_prob=0.3, scale_prob=0.5)
    before = _fixed_loss(widen_conv_in(dm_tiny.tiny_unet(in_channels=4, seed=2), 8), base, sets)
    summary = train(sets, config, progress=False)
    assert summary.steps_done == 30 and len(summary.losses) == 30
    assert (out / "calib" / "unet" / "diffusion_pytorch_model.safetensors").is_file()
    model = DMCalib.from_pretrained(out, base=base, processing_res=64)  # the released layout reads back
    after = _fixed_loss(model.unet, base, sets)
    assert after < 0.8 * before, (before, after)
    # resumable: two more steps continue from step 30 with the saved optimiser and generator states
    more = train(sets, TrainConfig(**{**config.__dict__, "steps": 32}), progress=False)
    assert more.steps_done == 32 and len(more.losses) == 2
    lines = (out / "train_log.jsonl").read_text().splitlines()
    assert json.loads(lines[-1])["step"] == 32


def test_training_is_seeded(toy):
    root, base, sets = toy
    runs = []
    for k in range(2):
        cfg = TrainConfig(base=base, out=root / f"seeded{k}", steps=3, batch_size=1, lr=1e-3, resolution=64, seed=7)
        runs.append(train(sets, cfg, progress=False).losses)
    assert runs[0] == runs[1]


def test_train_dmcalib_command(toy, tmp_path):
    from pipelines.train_dmcalib import main

    _, base, _ = toy
    folder = tmp_path / "set"
    folder.mkdir()
    _write_image(folder / "a.png", np.random.default_rng(4).random((48, 64, 3)))
    (folder / "intrinsics.json").write_text(json.dumps({"a.png": Intrinsics(50, 50, 31.5, 23.5, 64, 48).to_dict()}))
    out = tmp_path / "run"
    argv = [str(folder), "--base", str(base), "--out", str(out), "--steps", "2", "--resolution", "64", "-q",
            "--gradient-checkpointing", "--bf16"]
    assert main(argv) == 0
    summary = json.loads((out / "train_summary.json").read_text())
    assert summary["summary"]["steps_done"] == 2 and summary["datasets"] == {"set": 1}
    assert (out / "calib" / "unet" / "config.json").is_file()
    assert main([str(tmp_path / "nothing"), "--base", str(base), "--out", str(tmp_path / "r2"), "-q"]) == 2
