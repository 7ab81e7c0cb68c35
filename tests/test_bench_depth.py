"""bench_depth: known numbers on a tiny synthetic scene folder for every source kind."""

import json

import numpy as np
import pytest
from PIL import Image

from calib.camera import Intrinsics
from depth.metrics import depth_metrics
from pipelines import bench_depth, depth_bench
from pipelines.bench_depth import ROW_KEYS, main


def _scene(tmp_path, W=16, H=12):
    """Scene folder with two views and gt depth: a plane at 2 m and a ramp 1..4 m."""
    scene = tmp_path / "scene"
    (scene / "images").mkdir(parents=True)
    (scene / "gt" / "depth").mkdir(parents=True)
    cam = Intrinsics.centred(20.0, W, H)
    gts = {"a.png": np.full((H, W), 2.0, np.float32),
           "b.png": np.tile(np.linspace(1.0, 4.0, W, dtype=np.float32), (H, 1))}
    gts["b.png"][0, 0] = 0.0  # one invalid pixel
    images = {}
    for name, gt in gts.items():
        Image.fromarray(np.full((H, W, 3), 100, np.uint8)).save(scene / "images" / name)
        np.save(scene / "gt" / "depth" / f"{name[:-4]}.npy", gt)
        images[name] = {"intrinsics": cam.to_dict(), "cam_to_world": np.eye(4).tolist()}
    (scene / "gt" / "cameras.json").write_text(json.dumps({"units": "metres", "images": images}))
    return scene, cam, gts


def test_directory_source_gives_known_numbers(tmp_path, capsys):
    scene, _, gts = _scene(tmp_path)
    pred = tmp_path / "pred"
    pred.mkdir()
    np.save(pred / "a.npy", 2.0 * gts["a.png"])  # twice too far: AbsRel 1, δ1 0; exact after scaling
    np.save(pred / "b.npy", gts["b.png"][::2, ::2].copy())  # half resolution: nearest resize to gt
    out = tmp_path / "rows.json"
    assert main([str(scene), "--source", str(pred), "--json", str(out), "-q"]) == 0
    rows = json.loads(out.read_text())
    assert [r["alignment"] for r in rows] == ["metric", "scale"]
    assert all(list(r) == list(ROW_KEYS) for r in rows)
    metric, scale = rows
    # expected, view b: the nearest-resized half-resolution ramp against the full one
    gt_b = gts["b.png"]
    up = np.repeat(np.repeat(gt_b[::2, ::2], 2, 0), 2, 1)
    b_metric = depth_metrics(up, gt_b)
    assert metric["abs_rel"] == pytest.approx((1.0 + b_metric.abs_rel) / 2)
    assert metric["delta1"] == pytest.approx((0.0 + b_metric.delta1) / 2)
    assert metric["rmse"] == pytest.approx((2.0 + b_metric.rmse) / 2)
    assert metric["pixels"] == 12 * 16 + 12 * 16 - 4  # b: the invalid gt pixel spreads to 2x2 predicted ones
    b_scale = depth_metrics(up, gt_b, alignment="scale")
    assert scale["abs_rel"] == pytest.approx(b_scale.abs_rel / 2)
    assert scale["silog"] == pytest.approx(b_metric.silog / 2)  # a's SILog is 0 either way
    # a hand check of the nearest resize: column 1 takes column 0's value
    ok = (gt_b > 0) & (up > 0)
    assert b_metric.abs_rel == pytest.approx(np.mean(np.abs(up - gt_b)[ok] / gt_b[ok]))
    assert b_metric.abs_rel == pytest.approx(0.0438323, abs=1e-6)
    table = capsys.readouterr().out
    assert "| scene | dir:pred | metric | 0." in table and "2/2 views" in table


def test_recon_source_reports_scale_only_without_metric_scale(tmp_path, monkeypatch, capsys):
    scene, _, gts = _scene(tmp_path)

    def fake_recon(scene_dir, out, args):
        # what run_sparse_recon writes: cameras.json (arbitrary units) and depth at a lower resolution
        (out / "depth").mkdir(parents=True)
        (out / "cameras.json").write_text(json.dumps({"units": "arbitrary", "images": {}}))
        assert sorted(p.name for p in (scene_dir / "images").iterdir()) == ["a.png", "b.png"]
        assert json.loads((scene_dir / "intrinsics.json").read_text())["a.png"]["source"] == "given"
        np.save(out / "depth" / "a.npy", 0.5 * gts["a.png"][::2, ::2])  # only view a reconstructed
        return 0

    monkeypatch.setattr(depth_bench, "run_recon", fake_recon)
    out = tmp_path / "rows.json"
    assert main([str(scene), "--source", "recon", "--json", str(out), "-q"]) == 0
    rows = json.loads(out.read_text())
    assert len(rows) == 1 and rows[0]["alignment"] == "scale" and rows[0]["source"] == "recon"
    assert rows[0]["abs_rel"] == pytest.approx(0.0, abs=1e-7) and rows[0]["delta1"] == 1.0
    assert rows[0]["pixels"] == 12 * 16
    text = capsys.readouterr().out
    assert "metric row not meaningful" in text and "no prediction for b.png" in text
    assert "1/2 views" in text and f"{100 * 192 / 383:.1f} % of the valid ground-truth pixels" in text

    def failed(scene_dir, out, args):
        return 2

    monkeypatch.setattr(depth_bench, "run_recon", failed)
    assert main([str(scene), "--source", "recon", "--json", str(out), "-q"]) == 0
    rows = json.loads(out.read_text())
    assert rows[0]["pixels"] == 0 and rows[0]["abs_rel"] is None
    assert "no reconstruction (exit 2)" in capsys.readouterr().out


def test_dmcalib_source_equals_the_model_on_gt_intrinsics(tmp_path, capsys):
    pytest.importorskip("diffusers")
    from safetensors.torch import save_file

    from depth.dmdepth import DMDepth
    from tests import dm_tiny

    scene, cam, gts = _scene(tmp_path)
    root = dm_tiny.write_weights_root(tmp_path / "w", "depth", seed=2)
    save_file({k: v.contiguous() for k, v in dm_tiny.tiny_vae(seed=5).decoder.state_dict().items()},
              str(root / "depth" / "vae_decoder.safetensors"))
    base = dm_tiny.write_base(tmp_path / "base")
    out = tmp_path / "rows.json"
    assert main([str(scene), "--source", "dmcalib", "--weights", str(root), "--base", str(base),
                 "--processing-res", "64", "--max-depth", "1000", "--json", str(out), "-q"]) == 0
    rows = json.loads(out.read_text())
    model = DMDepth.from_pretrained(root, base=base, max_side=64)
    per = [depth_metrics(model.estimate(scene / "images" / n, cam, domain="indoor").depth, gts[n], max_depth=1000)
           for n in ("a.png", "b.png")]
    assert rows[0]["alignment"] == "metric"
    assert rows[0]["abs_rel"] == pytest.approx(np.mean([m.abs_rel for m in per]), rel=1e-5)
    assert rows[0]["rmse"] == pytest.approx(np.mean([m.rmse for m in per]), rel=1e-5)
    assert "domain indoor" in capsys.readouterr().out


def test_errors(tmp_path, capsys):
    scene, _, _ = _scene(tmp_path)
    assert main([str(scene), "--source", str(tmp_path / "nope"), "-q"]) == 2
    assert "not a folder of depth maps" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main([str(scene), "--source", str(tmp_path / "empty"), "-q"]) == 2
    assert "no depth map for any view" in capsys.readouterr().err
    assert main(["no_such_dataset", "--source", "recon", "-q"]) == 2
    assert "unknown dataset" in capsys.readouterr().err


def test_ground_truth_of_the_shared_sets(shared_datasets):
    from pipelines.datasets import load_dataset

    kitti = load_dataset("kitti")
    gt = bench_depth.ground_truth(kitti, kitti.views[0])
    assert gt.shape == (370, 1224) and 15_000 < (gt > 0).sum() < 25_000 and 4 < gt[gt > 0].min() < gt.max() < 90
    icl = load_dataset("icl_nuim")
    gt = bench_depth.ground_truth(icl, icl.views[0])
    assert gt.shape == (480, 640) and (gt > 0).mean() > 0.8 and 0.3 < np.median(gt[gt > 0]) < 6
