"""calib.parallel: forked runs return exactly the serial results, in order; errors surface; the
allotted CPU count follows CALIB_WORKERS / OMP_NUM_THREADS."""

import os
from functools import partial

import numpy as np
import pytest

from calib import parallel


def _work(seed: int, big: np.ndarray) -> tuple[int, float, int]:
    rng = np.random.default_rng(seed)
    return seed, float(rng.normal(size=1000) @ big[:1000]), os.getpid()


def test_forked_results_equal_serial_and_keep_order() -> None:
    big = np.arange(10_000, dtype=np.float64)  # seen by the children through fork, not pickled
    tasks = [partial(_work, s, big) for s in range(7)]
    serial = parallel.run_forked(tasks, workers=1)
    forked = parallel.run_forked(tasks, workers=2)
    assert [r[:2] for r in forked] == [r[:2] for r in serial]
    assert {r[2] for r in serial} == {os.getpid()}
    assert os.getpid() not in {r[2] for r in forked}  # really ran elsewhere


def _fail() -> None:
    raise ValueError("bad task")


def test_error_in_a_forked_task_is_raised() -> None:
    with pytest.raises(ValueError, match="bad task"):
        parallel.run_forked([lambda: 1, _fail], workers=2)


def test_nested_runs_stay_serial() -> None:
    inner = lambda: parallel.run_forked([os.getpid, os.getpid], workers=2)  # noqa: E731
    outer = parallel.run_forked([inner, inner], workers=2)
    for pids in outer:
        assert len(set(pids)) == 1  # each child ran its inner tasks itself


def test_worker_count(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CALIB_WORKERS", "3")
    assert parallel.worker_count() == 3
    monkeypatch.setenv("CALIB_WORKERS", "x")
    assert parallel.worker_count() == 1
    monkeypatch.delenv("CALIB_WORKERS")
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    assert parallel.worker_count() == 1
    monkeypatch.delenv("OMP_NUM_THREADS")
    assert parallel.worker_count() == len(os.sched_getaffinity(0))


def test_multiview_calibration_identical_in_one_process_and_forked(monkeypatch: pytest.MonkeyPatch) -> None:
    """The sample scene's multi-view calibration: every piece run in forked processes gives exactly
    the one-process intrinsics."""
    from pathlib import Path

    from calib import vanishing
    from calib.multiview import calibrate_multiview

    images = sorted((Path(__file__).resolve().parents[1] / "data_samples" / "toy_room" / "images").glob("*.png"))[:4]
    out = {}
    for workers in ("1", "2"):
        monkeypatch.setenv("CALIB_WORKERS", workers)
        vanishing._RESULT_CACHE.clear()
        res = calibrate_multiview(images)
        out[workers] = [(c.fx, c.fy, c.cx, c.cy) for c in res.intrinsics]
    assert out["1"] == out["2"]
    assert all(k is not None for k in out["2"])
