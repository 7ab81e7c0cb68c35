"""pipelines.batch: results in task order, recorded failures, retried dead workers, bounded retries,
the serial path, and model actors that batch their inputs."""

from __future__ import annotations

import pytest

from pipelines.batch import (
    EngineOptions,
    ModelActorPool,
    Task,
    one_line,
    resolve_factory,
    run_tasks,
)
from tests import _batch_tasks as bt
from tests._batch_tasks import ray_cpus  # noqa: F401 - fixture

OPTS = EngineOptions(workers=2, progress=False)


def test_results_in_order_and_failures_recorded(ray_cpus):  # noqa: F811
    tasks = [Task(f"t{i}", bt.fail if i == 2 else bt.square, (i,)) for i in range(5)]
    run = run_tasks(tasks, OPTS)
    assert run.engine == "ray" and run.slots == 2
    assert [r.key for r in run.results] == ["t0", "t1", "t2", "t3", "t4"]
    assert [r.value for r in run.results] == [0, 1, None, 9, 16]
    assert [r.ok for r in run.results] == [True, True, False, True, True]
    assert run.results[2].error == "ValueError: bad input 2"
    assert run.to_json()["done"] == 4 and run.to_json()["failed"] == 1


def test_serial_path_gives_the_same_results():
    tasks = [Task(f"t{i}", bt.fail if i == 2 else bt.square, (i,)) for i in range(5)]
    run = run_tasks(tasks, EngineOptions(workers=1, progress=False))
    assert run.engine == "serial" and run.startup_s == 0.0
    assert [(r.ok, r.value, r.error) for r in run.results] == [
        (True, 0, ""), (True, 1, ""), (False, None, "ValueError: bad input 2"), (True, 9, ""), (True, 16, "")]


def test_a_killed_worker_is_retried(ray_cpus, tmp_path):  # noqa: F811
    marker = tmp_path / "died"
    seen = []
    run = run_tasks([Task("dies", bt.die_once, (7, str(marker))), Task("fine", bt.square, (3,))], OPTS,
                    on_result=seen.append)
    dies = run.results[0]
    assert dies.ok, dies.error
    assert dies.value["value"] == 49
    assert dies.value["first_pid"] != dies.value["pid"]  # the first worker is gone; another ran it again
    assert run.results[1].value == 9
    assert sorted(r.key for r in seen) == ["dies", "fine"]


def test_retries_are_bounded(ray_cpus):  # noqa: F811
    run = run_tasks([Task("always", bt.always_die), Task("fine", bt.square, (4,))],
                    EngineOptions(workers=2, max_retries=1, progress=False))
    assert not run.results[0].ok
    assert run.results[0].error.startswith("worker lost after 1 retries")
    assert run.results[1].ok and run.results[1].value == 16


def test_duplicate_keys_are_refused():
    with pytest.raises(ValueError, match="unique"):
        run_tasks([Task("a", bt.square, (1,)), Task("a", bt.square, (2,))], EngineOptions(workers=1, progress=False))


def test_model_actors_batch_their_inputs(ray_cpus):  # noqa: F811
    items = [float(k) for k in range(10)]
    with ModelActorPool("tests._batch_tasks:Scaler", {"scale": 2.0}, batch_size=4, options=OPTS,
                        cpu_actors=2) as pool:
        assert pool.num_actors == 2
        info = pool.info()
        out = pool.map(items)
    assert [o[0] for o in out] == [2.0 * x for x in items]
    assert [o[1] for o in out] == [4] * 8 + [2] * 2  # batches of 4, 4, 2
    assert {o[2] for o in out} == {"cpu"}  # no GPU here: CPU actors, the model got device="cpu"
    assert len({i["pid"] for i in info}) == 2 and all(i["device"] == "cpu" for i in info)


def test_model_in_process_when_serial():
    pool = ModelActorPool("tests._batch_tasks:Scaler", {"scale": -1.0, "device": "cpu"}, batch_size=3,
                          options=EngineOptions(workers=1))
    assert [o[:2] for o in pool.map([1.0, 2.0, 3.0, 4.0])] == [(-1.0, 3), (-2.0, 3), (-3.0, 3), (-4.0, 1)]
    pool.close()


def test_factory_and_messages():
    assert resolve_factory("tests._batch_tasks:square") is bt.square
    with pytest.raises(ValueError, match="module:Class"):
        resolve_factory("no_colon")
    assert one_line(RuntimeError("first\nsecond")) == "RuntimeError: first"


def _strip_times(x):
    """A run record without its wall-clock fields (they differ between any two runs)."""
    if isinstance(x, dict):
        return {k: _strip_times(v) for k, v in x.items() if k not in ("seconds", "timings", "seconds_per_image", "seconds_mean")}
    if isinstance(x, list):
        return [_strip_times(v) for v in x]
    return x


@pytest.mark.slow
def test_benchmark_runs_on_the_engine_equal_the_serial_ones(ray_cpus, tmp_path):  # noqa: F811
    import json

    import pipelines.bench_pose_error as bpe
    from tests.recon_synthetic import write_scene

    scene = write_scene(tmp_path / "syn", n=3, width=320, height=240)
    # our rows only: pycolmap's multi-threaded matching and mapping differ slightly from process to
    # process (seen serially too), so the peer rows are not reproducible bit for bit
    argv = [str(scene), "--methods", "ours-gt,ours-nocue", "-q"]
    assert bpe.main(argv + ["--json", str(tmp_path / "serial.json")]) == 0
    assert bpe.main(argv + ["--json", str(tmp_path / "ray.json"), "--workers", "2"]) == 0
    serial, ray_ = (json.loads((tmp_path / f).read_text()) for f in ("serial.json", "ray.json"))
    assert [r["row"] for r in ray_["runs"]] == ["ours-gt", "ours-nocue"]
    assert ray_["runs"][0]["registered"] == 3 and ray_["runs"][0]["max_rel_rot_deg"] < 0.5
    assert _strip_times(ray_["runs"]) == _strip_times(serial["runs"])
    assert _strip_times(ray_["summary"]) == _strip_times(serial["summary"])


def test_a_suite_on_ray_is_one_batch_with_the_serial_records(ray_cpus, caplog):  # noqa: F811
    import logging

    from pipelines import bench_pose_error as bpe
    from pipelines.bench_common import run_suite

    def suite_args(*extra: str):
        args = bpe.build_parser().parse_args(["--suite", "quick", "--seeds", "0,1", "-q", *extra])
        args.seeds_given, args.max_side_given = True, False
        return args

    log = logging.getLogger("test_suite")
    settings, serial = run_suite(suite_args(), ["ours-gt", "ours-calib"], bt.suite_measure, log, "bench_t_")
    with caplog.at_level(logging.INFO, logger="test_suite"):
        _, batched = run_suite(suite_args("--workers", "2"), ["ours-gt", "ours-calib"], bt.suite_measure, log,
                               "bench_t_")
    assert len(serial) == len(settings) * 2 * 2 and settings
    assert [{k: v for k, v in r.items() if k != "seconds"} for r in batched] == [
        {k: v for k, v in r.items() if k != "seconds"} for r in serial]
    assert serial[0]["setting"] == settings[0].label and serial[0]["size_seen"] == 512
    assert sum("runs on 2 Ray slots" in m for m in caplog.messages) == 1  # one batch, not one per setting
