"""recon.dust3r_model: architecture keys/shapes, checkpoint forms, safety, activations, preprocessing."""

from __future__ import annotations

import argparse
import math
import os

import numpy as np
import pytest
import torch

from calib.camera import Intrinsics
from recon import dust3r_model as dm
from tests.dm_tiny import torch_single_thread

TINY = dict(enc_embed_dim=32, enc_depth=2, enc_num_heads=2, dec_embed_dim=24, dec_depth=10, dec_num_heads=2,
            head_type="dpt", img_size=(64, 64), pos_embed="RoPE100", landscape_only=False)
TINY_LINEAR = dict(TINY, head_type="linear", dec_depth=2)
# the DPT head's widths are fixed by the reference (96..768 -> 256 channels), so even a tiny DPT
# model has ~38 M parameters: it is built once per module and the other tests use the linear head


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Tiny tensors: one torch thread is several times faster than two on a shared CI machine."""
    with torch_single_thread():
        yield


@pytest.fixture(scope="module")
def tiny_dpt():
    return _tiny(**TINY)


def _tiny(seed: int = 0, **over) -> dm.AsymmetricDust3R:
    torch.manual_seed(seed)
    model = dm.build_model(**{**TINY, **over}).eval()
    with torch.no_grad():  # non-trivial heads (default init leaves biases small but that is fine)
        for p in model.parameters():
            p.add_(0.02 * torch.randn_like(p))
    return model


def _views(seed: int = 1, b: int = 1, h: int = 48, w: int = 64):
    g = torch.Generator().manual_seed(seed)
    img1 = torch.rand((b, 3, h, w), generator=g) * 2 - 1
    img2 = torch.rand((b, 3, h, w), generator=g) * 2 - 1
    return {"img": img1, "true_shape": torch.tensor([[h, w]] * b)}, {"img": img2, "true_shape": torch.tensor([[h, w]] * b)}


# ------------------------------------------------------------------------------------------
# the full-size 512 DPT architecture (meta device, no weights)
# ------------------------------------------------------------------------------------------
def test_full_size_512_dpt_keys_and_shapes_match_the_reference_table():
    with torch.device("meta"):
        model = dm.build_model(**dm.CONFIG_512_DPT)
    sd = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    assert sd["patch_embed.proj.weight"] == (1024, 3, 16, 16) and sd["patch_embed.proj.bias"] == (1024,)
    assert sd["mask_token"] == (1, 1, 768)
    assert {int(k.split(".")[1]) for k in sd if k.startswith("enc_blocks.")} == set(range(24))
    for k in range(24):
        e = f"enc_blocks.{k}."
        assert sd[e + "norm1.weight"] == sd[e + "norm2.bias"] == (1024,)
        assert sd[e + "attn.qkv.weight"] == (3072, 1024) and sd[e + "attn.qkv.bias"] == (3072,)
        assert sd[e + "attn.proj.weight"] == (1024, 1024)
        assert sd[e + "mlp.fc1.weight"] == (4096, 1024) and sd[e + "mlp.fc2.weight"] == (1024, 4096)
    assert sd["enc_norm.weight"] == (1024,)
    assert sd["decoder_embed.weight"] == (768, 1024) and sd["decoder_embed.bias"] == (768,)
    for blocks in ("dec_blocks", "dec_blocks2"):
        assert {int(k.split(".")[1]) for k in sd if k.startswith(blocks + ".")} == set(range(12))
        for k in range(12):
            d = f"{blocks}.{k}."
            for n in ("norm1", "norm2", "norm3", "norm_y"):
                assert sd[d + n + ".weight"] == (768,)
            assert sd[d + "attn.qkv.weight"] == (2304, 768) and sd[d + "attn.proj.weight"] == (768, 768)
            for n in ("projq", "projk", "projv", "proj"):
                assert sd[d + f"cross_attn.{n}.weight"] == (768, 768) and sd[d + f"cross_attn.{n}.bias"] == (768,)
            assert sd[d + "mlp.fc1.weight"] == (3072, 768) and sd[d + "mlp.fc2.weight"] == (768, 3072)
    assert sd["dec_norm.weight"] == (768,)
    for h in ("downstream_head1", "downstream_head2"):
        p = f"{h}.dpt."
        assert sd[p + "act_postprocess.0.0.weight"] == (96, 1024, 1, 1)
        assert sd[p + "act_postprocess.0.1.weight"] == (96, 96, 4, 4)  # ConvTranspose k4 s4
        assert sd[p + "act_postprocess.1.0.weight"] == (192, 768, 1, 1)
        assert sd[p + "act_postprocess.1.1.weight"] == (192, 192, 2, 2)
        assert sd[p + "act_postprocess.2.0.weight"] == (384, 768, 1, 1)
        assert sd[p + "act_postprocess.3.0.weight"] == (768, 768, 1, 1)
        assert sd[p + "act_postprocess.3.1.weight"] == (768, 768, 3, 3)
        for k, cin in enumerate((96, 192, 384, 768), 1):
            assert sd[p + f"scratch.layer{k}_rn.weight"] == (256, cin, 3, 3)
            assert sd[p + f"scratch.layer_rn.{k - 1}.weight"] == (256, cin, 3, 3)  # the second name
            assert p + f"scratch.layer{k}_rn.bias" not in sd  # no bias
            r = p + f"scratch.refinenet{k}."
            assert sd[r + "out_conv.weight"] == (256, 256, 1, 1) and sd[r + "out_conv.bias"] == (256,)
            for u in ("resConfUnit1", "resConfUnit2"):
                for c in ("conv1", "conv2"):
                    assert sd[r + f"{u}.{c}.weight"] == (256, 256, 3, 3) and sd[r + f"{u}.{c}.bias"] == (256,)
        assert sd[p + "head.0.weight"] == (128, 256, 3, 3)
        assert sd[p + "head.2.weight"] == (128, 128, 3, 3)
        assert sd[p + "head.4.weight"] == (4, 128, 1, 1) and sd[p + "head.4.bias"] == (4,)
        assert not any(k.startswith(p + "head.1") or k.startswith(p + "head.3") for k in sd)
    # nothing else; ~570 M parameters as the released 2.28 GB fp32 file
    assert not [k for k in sd if not k.startswith(("patch_embed.", "mask_token", "enc_", "decoder_embed", "dec_",
                                                       "downstream_head1.dpt.", "downstream_head2.dpt."))]
    n = sum(p.numel() for p in model.parameters())
    assert 565e6 < n < 575e6
    assert model.downstream_head1.dpt.hooks == [0, 6, 9, 12]


def test_linear_head_keys_and_dpt_needs_ten_decoder_layers():
    with torch.device("meta"):
        lin = dm.build_model(**{**dm.CONFIG_512_DPT, "head_type": "linear"})
    sd = lin.state_dict()
    assert tuple(sd["downstream_head1.proj.weight"].shape) == (4 * 16 * 16, 768)
    assert tuple(sd["downstream_head2.proj.bias"].shape) == (1024,)
    with pytest.raises(ValueError, match="dec_depth >= 10"):
        dm.build_model(**{**TINY, "dec_depth": 9})
    with pytest.raises(ValueError, match="unknown DUSt3R constructor"):
        dm.build_model(enc_width=3)
    with pytest.raises(ValueError, match="cosine"):
        dm.build_model(pos_embed="cosine")


# ------------------------------------------------------------------------------------------
# checkpoints
# ------------------------------------------------------------------------------------------
RELEASED_512_DPT = ("AsymmetricCroCo3DStereo(pos_embed='RoPE100', patch_embed_cls='ManyAR_PatchEmbed', "
                    "img_size=(512, 512), head_type='dpt', output_mode='pts3d', depth_mode=('exp', -inf, inf), "
                    "conf_mode=('exp', 1, inf), enc_embed_dim=1024, enc_depth=24, enc_num_heads=16, "
                    "dec_embed_dim=768, dec_depth=12, dec_num_heads=12)")


def test_constructor_string_parsed_without_eval():
    kw = dm.parse_constructor(RELEASED_512_DPT)
    assert kw["depth_mode"] == ("exp", -math.inf, math.inf) and kw["conf_mode"] == ("exp", 1, math.inf)
    assert kw["img_size"] == (512, 512) and kw["enc_depth"] == 24 and kw["patch_embed_cls"] == "ManyAR_PatchEmbed"
    cfg = dm.normalise_config(**dm._inference_config(kw))
    assert cfg["patch_embed_cls"] == "PatchEmbedDust3R" and cfg["landscape_only"] is False
    for bad in ("AsymmetricCroCo3DStereo(enc_depth=__import__('os').getpid())",
                "os.system('echo hi')", "AsymmetricCroCo3DStereo(**{'enc_depth': 2})",
                "AsymmetricCroCo3DStereo(2)", "AsymmetricCroCo3DStereo(enc_depth=inf.real)"):
        with pytest.raises(dm.CheckpointError):
            dm.parse_constructor(bad)


@pytest.mark.parametrize("kind", ["dpt", "linear"])
def test_both_checkpoint_forms_load_back_bit_identically(tmp_path, kind, tiny_dpt):
    model = tiny_dpt if kind == "dpt" else _tiny(**TINY_LINEAR)
    pth = model.save_pth(tmp_path / "tiny.pth")
    folder = model.save_pretrained(tmp_path / "hub")
    ref = model.state_dict()
    v1, v2 = _views()
    with torch.no_grad():
        out_ref = model(v1, v2)
    forms = []
    for n, path in enumerate((pth, folder, folder / "model.safetensors")):
        loaded = dm.load(path)
        forms.append(loaded.load_report.form)
        assert not loaded.training
        sd = loaded.state_dict()
        assert sd.keys() == ref.keys()
        assert all(torch.equal(sd[k], ref[k]) for k in ref)
        if n < 2:
            with torch.no_grad():
                out = loaded(v1, v2)
            for a, b in zip(out, out_ref):
                assert all(torch.equal(a[k], b[k]) for k in b)
    assert forms == ["pth", "safetensors", "safetensors"]


def test_either_name_of_the_shared_dpt_layers_is_accepted(tmp_path, tiny_dpt):
    from safetensors.torch import load_file, save_file

    model = tiny_dpt
    folder = model.save_pretrained(tmp_path / "a")
    state = load_file(str(folder / "model.safetensors"))
    for keep in ("layer_rn.", "_rn.weight"):
        only = {}
        for k, v in model.state_dict().items():
            is_list = ".scratch.layer_rn." in k
            is_named = ".scratch.layer" in k and "_rn.weight" in k and not is_list
            if (keep == "layer_rn." and is_named) or (keep == "_rn.weight" and is_list):
                continue
            only[k] = v.clone()
        out = tmp_path / keep.strip("._")
        out.mkdir()
        (out / "config.json").write_text((folder / "config.json").read_text())
        save_file(only, str(out / "model.safetensors"))
        loaded = dm.load(out)
        assert len(loaded.load_report.aliased) == 8
        got = loaded.state_dict()
        assert all(torch.equal(got[k], v) for k, v in model.state_dict().items())
    assert len(state) < len(model.state_dict())  # the hub form keeps one name per shared tensor


def test_mismatching_checkpoints_are_refused_with_clear_errors(tmp_path):
    model = _tiny(**TINY_LINEAR)
    sd = model.state_dict()
    # the constructor says more decoder layers than the weights hold
    p = tmp_path / "deeper.pth"
    torch.save({"args": argparse.Namespace(model=model.constructor_string().replace("dec_depth=2", "dec_depth=3")),
                "model": sd}, p)
    with pytest.raises(dm.CheckpointError, match="missing key"):
        dm.load(p)
    # a wider encoder: same keys, other shapes
    p = tmp_path / "wider.pth"
    torch.save({"args": argparse.Namespace(model=model.constructor_string().replace("enc_embed_dim=32",
                                                                                    "enc_embed_dim=48")),
                "model": sd}, p)
    with pytest.raises(dm.CheckpointError, match="shape mismatch"):
        dm.load(p)
    # unexpected keys are reported (and refused on request)
    p = tmp_path / "extra.pth"
    torch.save({"args": argparse.Namespace(model=model.constructor_string()), "model": {**sd, "extra.w": torch.ones(2)}}, p)
    assert dm.load(p).load_report.unexpected == ["extra.w"]
    with pytest.raises(dm.CheckpointError, match="unexpected"):
        dm.load(p, strict_unexpected=True)
    # a CroCo-style checkpoint without dec_blocks2 gets them from dec_blocks, as the reference
    p = tmp_path / "croco.pth"
    torch.save({"args": argparse.Namespace(model=model.constructor_string()),
                "model": {k: v for k, v in sd.items() if not k.startswith("dec_blocks2.")}}, p)
    loaded = dm.load(p)
    assert loaded.load_report.copied_from_dec_blocks > 0
    assert torch.equal(loaded.state_dict()["dec_blocks2.1.attn.qkv.weight"], sd["dec_blocks.1.attn.qkv.weight"])
    # wrong containers
    p = tmp_path / "plain.pth"
    torch.save(sd, p)
    with pytest.raises(dm.CheckpointError, match="'args' and 'model'"):
        dm.load(p)
    with pytest.raises(FileNotFoundError, match="download"):
        dm.load(tmp_path / "absent.pth")
    (tmp_path / "noconf").mkdir()
    (tmp_path / "noconf" / "model.safetensors").write_bytes(b"")
    with pytest.raises(dm.CheckpointError, match="config.json"):
        dm.load(tmp_path / "noconf")


class _Payload:
    def __init__(self, marker: str):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_malicious_pickle_is_refused_and_nothing_runs(tmp_path):
    marker = tmp_path / "pwned"
    p = tmp_path / "evil.pth"
    torch.save({"args": argparse.Namespace(model="AsymmetricCroCo3DStereo()"), "model": {}, "x": _Payload(str(marker))}, p)
    with pytest.raises(dm.CheckpointError, match="refused to unpickle"):
        dm.load(p)
    assert not marker.exists()
    # a payload inside the Namespace itself
    p = tmp_path / "evil2.pth"
    torch.save({"args": argparse.Namespace(model=_Payload(str(marker))), "model": {}}, p)
    with pytest.raises(dm.CheckpointError):
        dm.load(p)
    assert not marker.exists()


# ------------------------------------------------------------------------------------------
# forward pass: shapes, activations, pair order
# ------------------------------------------------------------------------------------------
def test_output_activations_follow_depth_and_conf_modes():
    g = torch.Generator().manual_seed(0)
    raw = torch.randn((2, 4, 5, 6), generator=g)
    xyz = raw[:, :3].permute(0, 2, 3, 1)
    n = xyz.norm(dim=-1, keepdim=True)
    out = dm.postprocess(raw, ("exp", -math.inf, math.inf), ("exp", 1, math.inf))
    torch.testing.assert_close(out["pts3d"], xyz / n * torch.expm1(n))
    torch.testing.assert_close(out["conf"], 1 + raw[:, 3].exp())
    out = dm.postprocess(raw, ("square", -math.inf, math.inf), ("sigmoid", 1, 5))
    torch.testing.assert_close(out["pts3d"], xyz * n)
    torch.testing.assert_close(out["conf"], 1 + 4 * torch.sigmoid(raw[:, 3]))
    out = dm.postprocess(raw, ("linear", -math.inf, math.inf), None)
    assert torch.equal(out["pts3d"], xyz) and "conf" not in out


@pytest.mark.parametrize("kind", ["dpt", "linear"])
def test_forward_shapes_conf_and_batch_consistency(kind, tiny_dpt):
    model = tiny_dpt if kind == "dpt" else _tiny(**TINY_LINEAR)
    v1, v2 = _views(b=2)
    with torch.no_grad():
        p1, p2 = model(v1, v2)
        q1, q2 = model({"img": v1["img"][1:]}, {"img": v2["img"][1:]})  # true_shape defaults to the tensor's
    assert set(p1) == {"pts3d", "conf"} and set(p2) == {"pts3d_in_other_view", "conf"}
    assert p1["pts3d"].shape == p2["pts3d_in_other_view"].shape == (2, 48, 64, 3)
    assert p1["conf"].shape == p2["conf"].shape == (2, 48, 64)
    assert float(p1["conf"].min()) >= 1.0 and float(p2["conf"].min()) >= 1.0
    torch.testing.assert_close(q1["pts3d"][0], p1["pts3d"][1], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(q2["conf"][0], p2["conf"][1], atol=1e-5, rtol=1e-5)


def test_pair_order_convention_head1_is_view1_head2_is_view2_in_view1_frame():
    model = _tiny(**TINY_LINEAR)
    v1, v2 = _views()
    with torch.no_grad():
        p1, p2 = model(v1, v2)
        for prm in model.downstream_head2.parameters():
            prm.add_(0.1)
        r1, r2 = model(v1, v2)
    assert torch.equal(p1["pts3d"], r1["pts3d"]) and torch.equal(p1["conf"], r1["conf"])
    assert not torch.allclose(p2["pts3d_in_other_view"], r2["pts3d_in_other_view"])
    # identical decoders and heads on identical images: both outputs coincide (symmetric network)
    sym = _tiny(**TINY_LINEAR)
    with torch.no_grad():
        sym.dec_blocks2.load_state_dict(sym.dec_blocks.state_dict())
        sym.downstream_head2.load_state_dict(sym.downstream_head1.state_dict())
        s1, s2 = sym(v1, {"img": v1["img"].clone()})
        t1, t2 = sym(v1, v2)
        u1, u2 = sym(v2, v1)
    torch.testing.assert_close(s1["pts3d"], s2["pts3d_in_other_view"], atol=1e-6, rtol=1e-6)
    # swapping the views swaps the roles
    torch.testing.assert_close(t1["pts3d"], u2["pts3d_in_other_view"], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(t2["conf"], u1["conf"], atol=1e-5, rtol=1e-5)


def test_rope_scores_depend_only_on_relative_positions():
    rope = dm.RoPE2D(100.0)
    g = torch.Generator().manual_seed(0)
    q = torch.randn((1, 2, 1, 16), generator=g)
    k = torch.randn((1, 2, 1, 16), generator=g)

    def score(pq, pk):
        a = rope(q, torch.tensor([[pq]]))
        b = rope(k, torch.tensor([[pk]]))
        return (a * b).sum(-1)

    torch.testing.assert_close(score((3, 5), (1, 2)), score((7, 9), (5, 6)), atol=1e-5, rtol=1e-5)
    assert not torch.allclose(score((3, 5), (1, 2)), score((3, 5), (2, 1)))
    # rotation keeps norms; position 0 is the identity
    torch.testing.assert_close(rope(q, torch.tensor([[(4, 7)]])).norm(dim=-1), q.norm(dim=-1))
    assert torch.equal(rope(q, torch.tensor([[(0, 0)]])), q)
    # the first half of the channels follows y, the second x
    moved_x = rope(q, torch.tensor([[(0, 3)]]))
    assert torch.equal(moved_x[..., :8], q[..., :8]) and not torch.equal(moved_x[..., 8:], q[..., 8:])


def test_portrait_images_run_natively_and_many_ar_transposes(tiny_dpt):
    model = tiny_dpt
    v1, v2 = _views(h=64, w=48)
    with torch.no_grad():
        p1, p2 = model(v1, v2)
    assert p1["pts3d"].shape == (1, 64, 48, 3) and p2["conf"].shape == (1, 64, 48)
    # ManyAR + landscape_only (training form): a portrait view stored transposed (landscape memory)
    many = _tiny(**{**TINY_LINEAR, "patch_embed_cls": "ManyAR_PatchEmbed", "landscape_only": True})
    native = _tiny(**TINY_LINEAR)
    native.load_state_dict(many.state_dict())
    t1 = {"img": v1["img"].swapaxes(-1, -2), "true_shape": torch.tensor([[64, 48]])}
    t2 = {"img": v2["img"].swapaxes(-1, -2), "true_shape": torch.tensor([[64, 48]])}
    with torch.no_grad():
        m1, m2 = many(t1, t2)
        n1, n2 = native(v1, v2)
    assert m1["pts3d"].shape == (1, 48, 64, 3)  # outputs in the memory (landscape) layout
    torch.testing.assert_close(m1["pts3d"].swapaxes(1, 2), n1["pts3d"], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(m2["conf"].swapaxes(1, 2), n2["conf"], atol=1e-5, rtol=1e-5)


# ------------------------------------------------------------------------------------------
# preprocessing and the intrinsics mapping
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("size_in,size,resized,crop,resample", [
    ((640, 480), 512, (512, 384), (0, 0, 512, 384), "lanczos"),       # landscape 4:3
    ((1024, 683), 512, (512, 342), (0, 3, 512, 336), "lanczos"),      # 3:2, crop to a multiple of 16
    ((480, 640), 512, (384, 512), (0, 0, 384, 512), "lanczos"),       # portrait stays portrait
    ((500, 500), 512, (512, 512), (0, 64, 512, 384), "bicubic"),      # square -> 4:3, enlarged
    ((100, 80), 512, (512, 410), (0, 5, 512, 400), "bicubic"),        # small image enlarged
    ((641, 479), 512, (512, 383), (0, 7, 512, 368), "lanczos"),       # odd sizes: centre (W//2, H//2)
    ((640, 480), 224, (299, 224), (37, 0, 224, 224), "lanczos"),      # 224: short side, square crop
    ((480, 640), 224, (224, 299), (0, 37, 224, 224), "lanczos"),
    ((300, 200), 224, (336, 224), (56, 0, 224, 224), "bicubic"),
])
def test_network_frame_follows_the_reference_rules(size_in, size, resized, crop, resample):
    fr = dm.network_frame(*size_in, size=size)
    assert fr.resized == resized
    assert (fr.left, fr.top, fr.width, fr.height) == crop
    assert fr.resample == resample
    img = np.random.default_rng(0).integers(0, 256, (size_in[1], size_in[0], 3), dtype=np.uint8)
    out = dm.preprocess(img, size=size)
    assert out["img"].shape == (1, 3, crop[3], crop[2]) and out["img"].dtype == torch.float32
    assert out["true_shape"].tolist() == [[crop[3], crop[2]]] and out["true_shape"].dtype == np.int32
    assert float(out["img"].min()) >= -1.0 and float(out["img"].max()) <= 1.0


def test_preprocess_pixels_filters_and_exif(tmp_path):
    from PIL import Image

    rng = np.random.default_rng(1)
    img = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    out = dm.preprocess(img, 512)["img"][0].permute(1, 2, 0).numpy()
    expect = np.asarray(Image.fromarray(img).resize((512, 384), Image.LANCZOS), np.float32) / 255
    np.testing.assert_array_equal(out, (expect - 0.5) / 0.5)
    small = rng.integers(0, 256, (80, 100, 3), dtype=np.uint8)
    out = dm.preprocess(small, 512)["img"][0].permute(1, 2, 0).numpy()
    expect = np.asarray(Image.fromarray(small).resize((512, 410), Image.BICUBIC), np.float32)[5:405] / 255
    np.testing.assert_array_equal(out, (expect - 0.5) / 0.5)
    # float [0, 1] input equals its 8-bit form
    np.testing.assert_array_equal(dm.preprocess(img.astype(np.float32) / 255, 512)["img"].numpy(),
                                  dm.preprocess(img, 512)["img"].numpy())
    # a JPEG whose EXIF says "rotate 90 clockwise" is loaded portrait
    path = tmp_path / "rot.jpg"
    exif = Image.Exif()
    exif[0x0112] = 6
    Image.fromarray(img).save(path, exif=exif)
    assert dm.preprocess(path, 512)["true_shape"].tolist() == [[512, 384]]
    with pytest.raises(FileNotFoundError):
        dm.preprocess(tmp_path / "none.png")


def _blob_image(w: int, h: int, u0: float, v0: float, sigma: float) -> np.ndarray:
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    g = np.exp(-((u - u0) ** 2 + (v - v0) ** 2) / (2 * sigma**2))
    return np.repeat(np.round(255 * g)[..., None], 3, axis=2).astype(np.uint8)


@pytest.mark.parametrize("size_in,size", [((1000, 700), 512), ((700, 1000), 512), ((160, 120), 512),
                                          ((1000, 700), 224)])
def test_intrinsics_mapping_is_exact_a_projected_point_lands_on_the_same_pixel(size_in, size):
    w, h = size_in
    K = Intrinsics(0.9 * w, 0.92 * w, 0.52 * w, 0.47 * h, w, h)
    X = np.array([0.11, -0.07, 2.0])
    u0, v0 = K.project(X[None])[0]
    Kn = dm.network_intrinsics(K, size)
    fr = dm.network_frame(w, h, size)
    assert (Kn.width, Kn.height) == (fr.width, fr.height)
    # the image transform moves the point exactly where the converted intrinsics project it
    sx, sy = fr.scale
    un, vn = Kn.project(X[None])[0]
    assert un == pytest.approx((u0 + 0.5) * sx - 0.5 - fr.left, abs=1e-9)
    assert vn == pytest.approx((v0 + 0.5) * sy - 0.5 - fr.top, abs=1e-9)
    # ... and the preprocessed pixels agree: centroid of a blob drawn at (u0, v0)
    sigma = 8.0 * max(w, h) / 1000
    img = dm.preprocess(_blob_image(w, h, u0, v0, sigma), size)["img"][0, 0].numpy().astype(np.float64)
    wgt = (img + 1) / 2
    wgt = np.where(wgt > 0.02, wgt, 0.0)
    vv, uu = np.mgrid[0:wgt.shape[0], 0:wgt.shape[1]]
    assert (wgt * uu).sum() / wgt.sum() == pytest.approx(un, abs=0.05)
    assert (wgt * vv).sum() / wgt.sum() == pytest.approx(vn, abs=0.05)
    # and back
    back = dm.original_intrinsics(Kn, w, h, size)
    for a, b in zip((back.fx, back.fy, back.cx, back.cy), (K.fx, K.fy, K.cx, K.cy)):
        assert a == pytest.approx(b, abs=1e-9)
    assert (back.width, back.height) == (w, h)
    with pytest.raises(ValueError, match="network frame"):
        dm.original_intrinsics(K, w, h, size)
