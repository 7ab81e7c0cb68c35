"""recon.pointmaps_dust3r: exact frame mapping, pair conventions, and the generator end to end on
the sample scene with a tiny saved model, followed by the fixed-intrinsics global alignment."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from calib.camera import Intrinsics
from recon import dust3r_model as dm
from recon.pointmaps import prepare_view
from recon.pointmaps_dust3r import dust3r_pointmaps, implied_focal, network_to_grid
from tests.dm_tiny import torch_single_thread

TOY = Path(__file__).resolve().parents[1] / "data_samples" / "toy_room"
TINY = dict(enc_embed_dim=32, enc_depth=2, enc_num_heads=2, dec_embed_dim=24, dec_depth=10, dec_num_heads=2,
            head_type="dpt", img_size=(64, 64), pos_embed="RoPE100", landscape_only=False)


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Tiny tensors: one torch thread is several times faster than two on a shared CI machine."""
    with torch_single_thread():
        yield


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    model = dm.build_model(**TINY).eval()
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.02 * torch.randn_like(p))
    return model.save_pth(tmp_path_factory.mktemp("dust3r") / "tiny_dpt.pth")


@pytest.fixture(scope="module")
def toy_views():
    if not (TOY / "gt" / "cameras.json").is_file():
        pytest.skip("data_samples/toy_room is absent (make_sample_scene)")
    from calib.image_io import read_image

    gt = json.loads((TOY / "gt" / "cameras.json").read_text())
    names = sorted(gt["images"])[:4]
    views = []
    for name in names:
        img = read_image(TOY / "images" / name)
        views.append(prepare_view(name, img.rgb, Intrinsics.from_dict(gt["images"][name]["intrinsics"]), 1024))
    return views


def test_network_to_grid_maps_pixel_centres_exactly():
    # network frame of a 1000 x 700 image at 512: resized 512 x 358, crop top 3 -> 512 x 352
    fr = dm.network_frame(1000, 700, 512)
    assert (fr.resized, fr.top, fr.height) == ((512, 358), 3, 352)
    vn, un = np.mgrid[0:fr.height, 0:fr.width].astype(np.float64)
    lin = np.stack([0.3 * un - 0.2 * vn + 1.0, 0.05 * vn, un * 0 + 2.0], axis=-1)  # bilinear-exact fields
    target = Intrinsics(800.0, 800.0, 499.5, 349.5, 1000, 700).resized_to(320, 224)
    out, inside = network_to_grid(lin, fr, target)
    ua = np.arange(320)
    va = np.arange(224)
    u_n = (ua + 0.5) * 512 / 320 - 0.5
    v_n = (va + 0.5) * 358 / 224 - 0.5 - 3
    ok_v = (v_n >= -0.5) & (v_n <= 351.5)
    assert inside.shape == (224, 320) and (inside == ok_v[:, None]).all()
    assert not ok_v[:2].any() and not ok_v[-2:].any() and ok_v[2:-2].all()  # 3 network rows cropped each side
    rows = np.nonzero(ok_v & (v_n >= 0) & (v_n <= 351))[0]
    expect = 0.3 * u_n[None, :] - 0.2 * v_n[rows, None] + 1.0
    np.testing.assert_allclose(out[rows, :, 0], expect, atol=2e-5)
    np.testing.assert_allclose(out[rows, :, 1], np.broadcast_to(0.05 * v_n[rows, None], (len(rows), 320)), atol=2e-6)
    # identical grids: an exact copy
    same = Intrinsics(400.0, 400.0, 255.5, 191.5, 512, 384)
    maps = np.random.default_rng(0).normal(size=(384, 512, 4)).astype(np.float32)
    out, inside = network_to_grid(maps, dm.network_frame(512, 384, 512), same)
    assert inside.all() and np.array_equal(out, maps)


def test_implied_focal_recovers_the_focal_of_a_pointmap():
    cam = Intrinsics(300.0, 300.0, 63.5, 47.5, 128, 96)
    depth = 2.0 + np.random.default_rng(0).random((96, 128))
    pts = cam.pixel_rays() * depth[..., None]
    assert implied_focal(pts, cam.cx, cam.cy) == pytest.approx(300.0, rel=1e-6)


def test_generator_end_to_end_on_the_sample_scene_then_fixed_intrinsics_alignment(tiny_checkpoint, toy_views):
    from recon.align import global_align
    from recon.pairs import make_pairs

    views = toy_views[:3]
    pairs = make_pairs(len(views), "complete", symmetrize=True)
    pm = dust3r_pointmaps(views, pairs, align_side=160, weights=tiny_checkpoint, batch_size=4)
    assert pm.method == "dust3r" and pm.dropped == {}
    assert pm.info["checkpoint"] == str(tiny_checkpoint) and pm.info["num_network_pairs"] == 6
    assert pm.to_json()["info"]["network_size"] == 64
    assert [(p.i, p.j) for p in pm.pairs] == pairs  # both orders, in the pair list's order
    # sparse front end for the refinement: features at the working resolution, verified geometries
    assert len(pm.features) == 3 and all(f.size == (320, 240) for f in pm.features)
    assert set(pm.geometries) == {(0, 1), (0, 2), (1, 2)}
    assert sum(g.ok for g in pm.geometries.values()) >= 2
    for p in pm.pairs:
        assert p.points_i_in_i.shape == p.points_j_in_i.shape == (120, 160, 3)
        assert p.intrinsics_i.size == (160, 120) and p.intrinsics_i.fx == pytest.approx(views[p.i].intrinsics.fx / 2)
        # 320x240 -> network 64x48: the whole view is inside the network frame; DUSt3R's raw conf >= 1
        assert p.valid_i.all() and p.valid_j.all()
        assert float(p.conf_i.min()) >= 1.0 and float(p.conf_j.min()) >= 1.0
        assert p.info["generator"] == "dust3r" and p.info["checkpoint"] == "tiny_dpt.pth"
        assert p.info["net_fx"] == pytest.approx(views[p.i].intrinsics.fx / 5)
        assert not p.metric and p.cam_j_to_cam_i is None
    cams = [next(p.intrinsics_i for p in pm.pairs if p.i == k) for k in range(3)]
    scene = global_align(pm.pairs, cams, [v.name for v in views], max_iters=5)
    assert scene.view_names == [v.name for v in views] and not scene.skipped
    assert all(a is b for a, b in zip(scene.intrinsics, cams))  # intrinsics FIXED
    assert all(d.shape == (120, 160) and np.isfinite(d).all() for d in scene.depth)
    assert all(np.isfinite(T).all() for T in scene.cam_to_world)
    assert min(np.abs(T - np.eye(4)).max() for T in scene.cam_to_world) < 1e-9  # the anchor camera's frame


def test_pairs_carry_the_network_outputs_in_their_own_order(tiny_checkpoint, toy_views):
    """At the network's own resolution the PairPrediction holds pred1/pred2 unchanged."""
    views = toy_views[:2]
    model = dm.load(tiny_checkpoint)
    pm = dust3r_pointmaps(views, [(0, 1), (1, 0)], align_side=64, weights=model, batch_size=1)
    x0, x1 = (dm.preprocess(v.image, 64) for v in views)
    with torch.no_grad():
        p1, p2 = model(x1, x0)  # the ordered pair (1, 0)
    pred = pm.pairs[1]
    assert (pred.i, pred.j) == (1, 0) and pred.points_i_in_i.shape == (48, 64, 3)
    np.testing.assert_allclose(pred.points_i_in_i, p1["pts3d"][0].numpy(), atol=1e-6)
    np.testing.assert_allclose(pred.points_j_in_i, p2["pts3d_in_other_view"][0].numpy(), atol=1e-6)
    np.testing.assert_allclose(pred.conf_j, p2["conf"][0].numpy(), atol=1e-6)
    assert pm.info["checkpoint"] == str(tiny_checkpoint)


def test_options_and_errors(tiny_checkpoint, toy_views):
    from recon.pairs import make_pairs

    pairs = make_pairs(4, "complete")
    pm = dust3r_pointmaps(toy_views, pairs, align_side=64, weights=tiny_checkpoint, max_pairs_per_view=1)
    dense = {(min(p.i, p.j), max(p.i, p.j)) for p in pm.pairs}
    assert pm.sparse_only and not dense & set(pm.sparse_only)
    assert dense | set(pm.sparse_only) == set(pm.geometries)
    with pytest.raises(ValueError, match="float16 needs a CUDA"):
        dust3r_pointmaps(toy_views, pairs, weights=tiny_checkpoint, dtype="float16")
    with pytest.raises(ValueError, match="dtype"):
        dust3r_pointmaps(toy_views, pairs, weights=tiny_checkpoint, dtype="int8")
    with pytest.raises(FileNotFoundError, match="download"):
        dust3r_pointmaps(toy_views, pairs, weights=Path("/nonexistent/dust3r.pth"))


def _toy_scene(tmp_path: Path, n: int = 4) -> tuple[Path, dict[str, Intrinsics]]:
    import shutil

    gt = json.loads((TOY / "gt" / "cameras.json").read_text())
    names = sorted(gt["images"])[:n]
    scene = tmp_path / "scene"
    (scene / "images").mkdir(parents=True)
    for name in names:
        shutil.copy(TOY / "images" / name, scene / "images" / name)
    known = {name: Intrinsics.from_dict(gt["images"][name]["intrinsics"]) for name in names}
    (scene / "intrinsics.json").write_text(json.dumps({k: v.to_dict() for k, v in known.items()}))
    return scene, known


@pytest.mark.slow  # ~10-15 s on the shared 2-core machine (alignment + refinement of random-weight pointmaps)
def test_pipeline_reconstruct_with_the_dust3r_generator(tiny_checkpoint, toy_views, tmp_path):
    from recon.pipeline import ReconOptions, reconstruct

    scene, known = _toy_scene(tmp_path)
    paths = sorted((scene / "images").iterdir())
    opts = ReconOptions(pointmaps="dust3r", dust3r_weights=tiny_checkpoint, mesh="none", progress=False,
                        align_side=128)
    rec = reconstruct(paths, intrinsics=known, options=opts)
    assert rec.pointmaps.method == "dust3r" and rec.pointmaps.info["checkpoint"] == str(tiny_checkpoint)
    assert len(rec.recon_idx) == 4 and not rec.skipped
    assert all(p.info["generator"] == "dust3r" for p in rec.pointmaps.pairs)
    for k, name in zip(rec.recon_idx, rec.names):
        cam = rec.views[k].intrinsics
        assert (cam.fx, cam.cx, cam.cy) == (known[name].fx, known[name].cx, known[name].cy)  # fixed
    assert all(np.isfinite(T).all() for T in rec.cam_to_world)


@pytest.mark.slow
def test_run_sparse_recon_command_with_dust3r_writes_every_output(tiny_checkpoint, toy_views, tmp_path):
    from pipelines import run_sparse_recon

    scene, _ = _toy_scene(tmp_path)
    out = tmp_path / "out"
    rc = run_sparse_recon.main([str(scene), "-o", str(out), "--pointmaps", "dust3r", "--dust3r-weights",
                                str(tiny_checkpoint), "--mesh", "none", "--align-side", "128", "-q"])
    assert rc == 0
    for name in ("cameras.json", "report.json", "report.md", "points.ply", "scene.glb",
                 "colmap/cameras.bin", "colmap/images.bin", "colmap/points3D.bin"):
        assert (out / name).is_file(), name
    assert len(list((out / "depth").glob("*.npy"))) == 4
    report = (out / "report.json").read_text()
    assert "dust3r" in report and "tiny_dpt.pth" in report
