"""run_batch end to end on Ray: three scenes (two copies of toy-room views, one broken) give two
reconstructions and one recorded failure, a worker killed in the middle of a scene is retried,
--resume reruns only the missing scene, the results equal the single command's; the calibrate job;
stale partial folders of dead processes are removed (live ones kept)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from pipelines._common import _TEMP_DIR, clean_stale_partials
from pipelines.run_batch import main, output_complete
from tests._batch_tasks import ray_cpus  # noqa: F401 - fixture
from tests.test_run_sparse_recon import TOY, _toy_subset

VIEWS = ["view_00.png", "view_01.png", "view_02.png"]
RECON_OPTS = ["--mesh", "none", "--max-side", "256", "--align-side", "96"]


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("scenes")
    _toy_subset(root / "room_a", VIEWS)
    shutil.copytree(root / "room_a", root / "room_b")
    (root / "broken").mkdir()  # one readable image and one unreadable one
    shutil.copy(TOY / "images" / "view_00.png", root / "broken")
    (root / "broken" / "view_01.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 64)
    (root / "notes").mkdir()  # no images: not a scene
    return root


class _Killer(threading.Thread):
    """Kills (SIGKILL) the worker that owns the first partial output folder seen in OUT."""

    def __init__(self, out: Path):
        super().__init__(daemon=True)
        self.out, self.killed, self.stop = out, None, False

    def run(self) -> None:
        while not self.stop and self.killed is None:
            for entry in (self.out.iterdir() if self.out.is_dir() else []):
                m = _TEMP_DIR.match(entry.name)
                if m and m["pid"] and int(m["pid"]) != os.getpid():
                    self.killed = (entry.name.split(".partial-")[0].lstrip("."), int(m["pid"]))
                    os.kill(int(m["pid"]), signal.SIGKILL)
                    return
            time.sleep(0.01)


@pytest.fixture(scope="module")
def batch(root, tmp_path_factory, ray_cpus):  # noqa: F811
    out = tmp_path_factory.mktemp("batch") / "out"
    killer = _Killer(out)
    killer.start()
    t0 = time.perf_counter()
    rc = main([str(root), "-o", str(out), "--workers", "2", "-q", "--", *RECON_OPTS])
    seconds = time.perf_counter() - t0
    killer.stop = True
    doc = json.loads((out / "batch.json").read_text())
    return rc, out, doc, killer.killed, seconds


def test_two_reconstructions_and_one_recorded_failure(batch):
    rc, out, doc, _, _ = batch
    assert rc == 1  # one scene failed
    tasks = {t["name"]: t for t in doc["tasks"]}
    assert sorted(tasks) == ["broken", "room_a", "room_b"]
    assert doc["ignored_folders"] == ["notes"]
    assert doc["totals"] == {"tasks": 3, "done": 2, "failed": 1, "resumed": 0, "pending": 0}
    assert "need at least two usable images, got 1" in tasks["broken"]["error"]
    assert not (out / "broken").exists()
    for name in ("room_a", "room_b"):
        t = tasks[name]
        assert t["status"] == "done" and t["registered"] == 3 and t["num_images"] == 3
        assert t["intrinsics_sources"] == {"given": 3}
        assert t["poses"] == "unchecked"  # given intrinsics are held, not compared (recon.pose_reliability)
        assert t["gt"]["max_rel_rot_deg"] < 0.5 and t["gt"]["max_centre_err_pct"] < 1.0
        assert output_complete(out / name)
    md = (out / "batch.md").read_text()
    assert "| room_a | done | 3/3 | unchecked | given x3 |" in md and "| broken | failed |" in md


def test_a_worker_killed_mid_scene_is_retried(batch):
    _, out, doc, killed, _ = batch
    assert killed is not None, "no partial output folder was seen to kill its worker"
    scene, pid = killed
    task = next(t for t in doc["tasks"] if t["name"] == scene)
    assert task["status"] == "done" and task["pid"] != pid  # finished by another worker process
    assert output_complete(out / scene)
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # the killed run's partial folder is gone


def test_results_equal_the_single_command(batch, root, tmp_path):
    from pipelines.run_sparse_recon import main as single

    _, out, _, _, _ = batch
    assert single([str(root / "room_a"), "-o", str(tmp_path / "room_a"), "-q", *RECON_OPTS]) == 0
    a = json.loads((out / "room_a" / "cameras.json").read_text())
    b = json.loads((tmp_path / "room_a" / "cameras.json").read_text())
    assert sorted(a["images"]) == sorted(b["images"]) == VIEWS
    for name in VIEWS:
        ea, eb = a["images"][name], b["images"][name]
        np.testing.assert_allclose(ea["cam_to_world"], eb["cam_to_world"], atol=1e-9)
        assert ea["intrinsics"] == eb["intrinsics"]


def test_resume_reruns_only_the_missing_scene(batch, root, tmp_path, ray_cpus):  # noqa: F811
    _, out, _, _, _ = batch
    root2, out2 = tmp_path / "scenes", tmp_path / "out"
    for name in ("room_a", "room_b"):
        shutil.copytree(root / name, root2 / name)
        shutil.copytree(out / name, out2 / name)
    # an interrupted batch: room_b's output never finished (its run was killed: a stale partial)
    shutil.rmtree(out2 / "room_b")
    dead = out2 / f".room_b.partial-{_dead_pid()}-{socket.gethostname()}-abc_1234"
    live = out2 / f".room_b.partial-{os.getpid()}-{socket.gethostname()}-xyz_5678"
    dead.mkdir()
    live.mkdir()
    stamp = (out2 / "room_a" / "cameras.json").stat().st_mtime_ns
    rc = main([str(root2), "-o", str(out2), "--workers", "2", "--resume", "-q", "--", *RECON_OPTS])
    assert rc == 0
    doc = json.loads((out2 / "batch.json").read_text())
    status = {t["name"]: t["status"] for t in doc["tasks"]}
    assert status == {"room_a": "complete", "room_b": "done"}
    assert doc["totals"]["resumed"] == 1 and doc["totals"]["done"] == 1
    assert (out2 / "room_a" / "cameras.json").stat().st_mtime_ns == stamp  # not rerun
    assert output_complete(out2 / "room_b")
    assert not dead.exists() and live.exists()
    # without --resume an existing output is refused (no silent overwrite)
    assert main([str(root2), "-o", str(out2), "-q", "--workers", "1"]) == 2


def test_calibrate_job_in_chunks(tmp_path, ray_cpus):  # noqa: F811
    from calib import calibrate

    images = tmp_path / "photos"
    images.mkdir()
    for p in sorted((TOY / "images").iterdir()):
        shutil.copy(p, images / p.name)
    (images / "corrupt.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 16)
    out = tmp_path / "out"
    args = [str(images), "-o", str(out), "--job", "calibrate", "--chunk", "3", "--workers", "2", "-q",
            "--", "--method", "prior", "--prior-hfov", "55"]
    assert main(args) == 0
    got = json.loads((out / "intrinsics.json").read_text())
    expected = calibrate(sorted((TOY / "images").iterdir()), method="prior", prior_hfov_deg=55.0)
    assert sorted(got) == [r.image for r in expected]
    for r in expected:
        e = r.intrinsics.to_dict()
        assert {k: got[r.image][k] for k in e} == pytest.approx(e, rel=1e-12)
        assert got[r.image]["source"] == r.source
    doc = json.loads((out / "batch.json").read_text())
    assert [t["name"] for t in doc["tasks"]] == ["chunk_0000", "chunk_0001", "chunk_0002"]
    assert doc["tasks"][0]["skipped"] == 1  # corrupt.png sorts first
    assert sum(t["registered"] for t in doc["tasks"]) == 8
    # --resume: every chunk is complete, nothing runs, the merged file is the same
    assert main(args[:-5] + ["--resume", "--", "--method", "prior", "--prior-hfov", "55"]) == 0
    doc = json.loads((out / "batch.json").read_text())
    assert doc["totals"]["resumed"] == 3 and json.loads((out / "intrinsics.json").read_text()) == got


def test_stale_partial_folders(tmp_path):
    host = socket.gethostname()
    dead_pid = _dead_pid()
    names = {
        "dead": f".scene.partial-{dead_pid}-{host}-q1w2e3r4",
        "dead_old": f".scene.old-{dead_pid}-{host}",
        "live": f".scene.partial-{os.getpid()}-{host}-a1b2c3d4",
        "other_host": f".scene.partial-{dead_pid}-elsewhere.example-a1b2c3d4",
        "unrelated": ".scene.partial-nopid",
        "output": "scene",
    }
    for n in names.values():
        (tmp_path / n).mkdir()
    removed = clean_stale_partials(tmp_path)
    assert sorted(p.name for p in removed) == sorted([names["dead"], names["dead_old"]])
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        names[k] for k in ("live", "other_host", "unrelated", "output"))
    assert clean_stale_partials(tmp_path / "missing") == []


def test_bad_usage(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert main([str(tmp_path / "empty"), "-o", str(tmp_path / "o")]) == 2
    assert "no scene folders" in capsys.readouterr().err
    (tmp_path / "root" / "s").mkdir(parents=True)
    shutil.copy(TOY / "images" / "view_00.png", tmp_path / "root" / "s")
    assert main([str(tmp_path / "root"), "-o", str(tmp_path / "o"), "--", "-o", "x"]) == 2
    assert "must not set -o" in capsys.readouterr().err
    assert main([str(tmp_path / "root"), "-o", str(tmp_path / "o"), "--", "--no-such-option"]) == 2


def test_learned_calibrator_runs_on_model_actors(tmp_path, ray_cpus):  # noqa: F811
    """The calibrate chunks go through ModelActorPool: one long-lived actor (a CPU actor here,
    one per GPU on a GPU cluster) holds the calibrator and batches each chunk's images; the
    results equal the serial calibration."""
    from calib import calibrate
    from pipelines.batch import EngineOptions, Task
    from pipelines.run_batch import calibrate_chunk, run_learned_calibration

    paths = [str(p) for p in sorted((TOY / "images").iterdir())]
    job = ["--method", "prior", "--prior-hfov", "50"]
    tasks = [Task(f"chunk_{k}", calibrate_chunk, (paths[k * 4:(k + 1) * 4], job, str(tmp_path / f"c{k}.json")))
             for k in range(2)]
    seen = []
    run = run_learned_calibration(tasks, job, EngineOptions(workers=2, progress=False), seen.append)
    assert run.engine == "ray" and run.slots == 1 and [r.ok for r in run.results] == [True, True]
    expected = {r.image: r.intrinsics.to_dict() for r in calibrate(paths, method="prior", prior_hfov_deg=50.0)}
    for k in range(2):
        doc = json.loads((tmp_path / f"c{k}.json").read_text())
        assert len(doc["images"]) == 4 and [r.key for r in seen] == ["chunk_0", "chunk_1"]
        for name, entry in doc["images"].items():
            assert {key: entry[key] for key in expected[name]} == pytest.approx(expected[name], rel=1e-12)


def test_dmcalib_job_uses_one_model_for_every_chunk(tmp_path, monkeypatch):
    """`run_batch --job calibrate -- --method dmcalib`: serial run, the learned estimator called per
    chunk through the model host; its intrinsics reach intrinsics.json with source dmcalib."""
    pytest.importorskip("diffusers")
    import calib.dmcalib as dm_mod
    from calib.camera import Intrinsics
    from calib.registry import Estimate
    from pipelines import run_batch

    calls, hosts = [], []
    monkeypatch.setattr(dm_mod, "estimate_dmcalib", lambda req: calls.append(len(req)) or [
        Estimate(Intrinsics.centred(333.0, w, h), 0.9) for w, h in req.sizes])
    real_init = run_batch.LearnedCalibrator.__init__
    monkeypatch.setattr(run_batch.LearnedCalibrator, "__init__",
                        lambda self, *a, **k: hosts.append(1) or real_init(self, *a, **k))
    out = tmp_path / "out"
    assert main([str(TOY / "images"), "-o", str(out), "--job", "calibrate", "--chunk", "3", "--workers", "1", "-q",
                 "--", "--method", "dmcalib", "--weights", str(tmp_path), "--base", str(tmp_path)]) == 0
    got = json.loads((out / "intrinsics.json").read_text())
    assert len(got) == 8 and {e["source"] for e in got.values()} == {"dmcalib"}
    assert {e["fx"] for e in got.values()} == {333.0}
    assert hosts == [1] and sum(calls) == 8  # one model host for the three chunks


def test_learned_depth_runs_on_one_shared_model_actor(tmp_path, monkeypatch, ray_cpus):  # noqa: F811
    """`run_batch ROOT -- --pointmaps depth --depth dmcalib ...`: the depth model lives in one
    long-lived actor (one per GPU on a GPU cluster); every scene task sends it its views as one
    batch, and the metric depth it returns makes metric reconstructions."""
    from pipelines import run_batch
    from pipelines.batch_jobs import learned_depth_pool
    from tests.recon_synthetic import write_scene

    root = tmp_path / "scenes"
    for k in range(2):
        write_scene(root / f"s{k}", n=3, seed=k)
    monkeypatch.setattr(run_batch, "learned_depth_pool", lambda job, engine: learned_depth_pool(
        job, engine, factory="tests._batch_tasks:GroundTruthDepth"))
    out = tmp_path / "out"
    assert main([str(root), "-o", str(out), "--workers", "2", "-q", "--", "--mesh", "none", "--align-side", "160",
                 "--pointmaps", "depth", "--depth", "dmcalib", "--weights", str(root), "--base", str(root),
                 "--depth-domain", "indoor"]) == 0
    calls = sorted(p.read_text() for p in (root / "calls").iterdir())
    assert calls == ["3 indoor", "3 indoor"]  # one batch per scene
    assert len({p.name.split("-")[0] for p in (root / "calls").iterdir()}) == 1  # one model process
    for k in range(2):
        rep = json.loads((out / f"s{k}" / "report.json").read_text())
        assert rep["units"] == "metres" and rep["ground_truth"]["poses"]["max_rel_rot_deg"] < 0.2
