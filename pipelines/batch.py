"""Batch engine on Ray: many independent runs (scenes, calibration chunks, benchmark runs) on this
machine's CPUs or on a Ray cluster, with bounded retries of dead workers and per-run error records.

- `run_tasks(tasks, EngineOptions(...))` runs a list of `Task`s (a module-level function + its
  arguments) and returns a `BatchRun` with one `TaskResult` per task, in task order. An exception in
  a task is recorded (`ok=False`, the one-line message) and the batch goes on; a worker process that
  dies (killed, segfault, OOM) is retried by Ray up to `max_retries` times (application exceptions are
  not retried: they would fail again).
- Without `address`, Ray starts in this process (`ray.init(address="local")`: never joins another
  user's cluster by accident) with `workers` CPUs (default: all) and a small object store; with
  `address="auto"` / `"ray://HOST:PORT"` it joins an existing cluster and ships the project's
  packages to it. `workers=1` without an address runs the tasks serially in this process, no Ray.
- `ModelActorPool("module:Class", kwargs)`: one long-lived actor per GPU (`num_gpus=1`) holding a
  learned model built by `Class.from_pretrained(**kwargs)` (or `Class(**kwargs)`); `map(items)`
  sends batches of items to the actors and returns one output per item, in order. Without GPUs the
  actors are CPU actors.
Ray is imported only inside the functions that need it.
"""

from __future__ import annotations

import contextlib
import importlib
import logging
import os
import socket
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Self

logger = logging.getLogger(__name__)

PROJECT_ROOT = Path(__file__).resolve().parents[1]
#: the project's packages, shipped to a cluster joined with --address (runtime_env py_modules)
PROJECT_PACKAGES = ("calib", "depth", "recon", "pipelines", "data_samples")


@dataclass
class EngineOptions:
    """Where and how a batch runs.

    workers: CPUs of the in-process Ray instance (None: all of this machine's), or on a joined
    cluster the most tasks in flight; 1 without an address: serial, in this process.
    address: None (start Ray here), "auto" or "ray://HOST:PORT" (join a cluster).
    object_store_mb: object store of the in-process instance (MiB; tasks here exchange file paths
    and small dicts). max_retries: re-executions of a task whose worker died.
    cpus_per_task: Ray CPUs reserved per task.
    """

    workers: int | None = None
    address: str | None = None
    object_store_mb: int = 384
    max_retries: int = 2
    cpus_per_task: float = 1.0
    progress: bool = True
    log_to_driver: bool = False

    @property
    def serial(self) -> bool:
        return self.address is None and self.workers == 1

    def to_json(self) -> dict[str, Any]:
        return dict(self.__dict__)


@dataclass
class Task:
    """One run: `func(*args, **kwargs)`; func must be importable (module level) to reach a worker."""

    key: str
    func: Callable[..., Any]
    args: tuple = ()
    kwargs: dict[str, Any] = field(default_factory=dict)


@dataclass
class TaskResult:
    """Outcome of one task: its return value, or the error message of the exception / dead worker."""

    key: str
    ok: bool
    value: Any = None
    error: str = ""
    seconds: float = float("nan")  # wall time of the (last) attempt inside the worker
    host: str = ""
    pid: int = 0

    def to_json(self) -> dict[str, Any]:
        return dict(self.__dict__)


@dataclass
class BatchRun:
    """All results of a batch (task order) and how it ran."""

    results: list[TaskResult]
    engine: str  # "serial" or "ray"
    slots: int  # tasks that could run at once
    startup_s: float  # starting or joining Ray (0 when serial or already running)
    wall_s: float  # whole batch, start-up included

    @property
    def failed(self) -> list[TaskResult]:
        return [r for r in self.results if not r.ok]

    def to_json(self) -> dict[str, Any]:
        return {"engine": self.engine, "slots": self.slots, "startup_s": self.startup_s, "wall_s": self.wall_s,
                "done": len(self.results) - len(self.failed), "failed": len(self.failed),
                "results": [r.to_json() for r in self.results]}


def one_line(exc: BaseException) -> str:
    """`Type: first line of the message`, for the batch records."""
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}".rstrip(": ")


def execute(key: str, func: Callable[..., Any], args: tuple, kwargs: dict[str, Any]) -> TaskResult:
    """Run one task here; an exception becomes a failed TaskResult (BaseExceptions propagate)."""
    t0 = time.perf_counter()
    try:
        value, ok, error = func(*args, **kwargs), True, ""
    except Exception as exc:  # recorded; the batch goes on
        logger.debug("task %s failed", key, exc_info=True)
        value, ok, error = None, False, one_line(exc)
    return TaskResult(key, ok, value, error, time.perf_counter() - t0, socket.gethostname(), os.getpid())


# ------------------------------------------------------------------------------------------
# Ray session
# ------------------------------------------------------------------------------------------
def _project_on_pythonpath() -> None:
    """Workers of an in-process instance inherit this environment: let them import the project."""
    parts = [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
    if str(PROJECT_ROOT) not in parts:
        os.environ["PYTHONPATH"] = os.pathsep.join([str(PROJECT_ROOT), *parts])


def start_ray(options: EngineOptions) -> float:
    """Start Ray in this process (or join `options.address`) unless it already runs; returns the
    seconds it took (0.0 when Ray was already initialised)."""
    import ray

    if ray.is_initialized():
        return 0.0
    t0 = time.perf_counter()
    common = {"include_dashboard": False, "logging_level": logging.WARNING, "log_to_driver": options.log_to_driver}
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    if options.address is None:
        _project_on_pythonpath()
        ray.init(address="local", num_cpus=options.workers or os.cpu_count(),
                 object_store_memory=int(options.object_store_mb) * 2**20, **common)
    else:
        modules = [importlib.import_module(name) for name in PROJECT_PACKAGES]
        ray.init(address=options.address, runtime_env={"py_modules": modules}, **common)
    seconds = time.perf_counter() - t0
    logger.info("Ray %s: %s CPUs, %s GPUs (%.1f s)", "joined" if options.address else "started",
                ray.cluster_resources().get("CPU", 0), ray.cluster_resources().get("GPU", 0), seconds)
    return seconds


@contextlib.contextmanager
def ray_session(options: EngineOptions) -> Iterator[float]:
    """Ray for the duration of a batch: yields the start-up seconds; shuts down only what it started."""
    import ray

    started_here = not ray.is_initialized()
    seconds = start_ray(options)
    try:
        yield seconds
    finally:
        if started_here:
            ray.shutdown()


# ------------------------------------------------------------------------------------------
# running a batch
# ------------------------------------------------------------------------------------------
class _Progress:
    """One tqdm bar on stderr: done / failed / running, ETA."""

    def __init__(self, total: int, desc: str, enabled: bool):
        from tqdm import tqdm

        self.bar = tqdm(total=total, desc=desc, unit="task", file=sys.stderr, disable=not enabled,
                        dynamic_ncols=True)
        self.done = self.failed = self.running = 0

    def update(self, finished: TaskResult | None = None, running: int | None = None) -> None:
        if running is not None:
            self.running = running
        if finished is not None:
            self.done += finished.ok
            self.failed += not finished.ok
            self.bar.update(1)
        self.bar.set_postfix(done=self.done, failed=self.failed, running=self.running, refresh=True)

    def close(self) -> None:
        self.bar.close()


def run_tasks(tasks: Sequence[Task], options: EngineOptions | None = None, desc: str = "batch",
              on_result: Callable[[TaskResult], None] | None = None) -> BatchRun:
    """Run every task (serially here, or on Ray) -> BatchRun with the results in task order.
    `on_result` is called in this process as each task finishes (e.g. to update a summary file)."""
    options = options or EngineOptions()
    keys = [t.key for t in tasks]
    if len(set(keys)) != len(keys):
        raise ValueError("task keys must be unique")
    t0 = time.perf_counter()
    bar = _Progress(len(tasks), desc, options.progress)
    try:
        if options.serial or not tasks:
            results = []
            for t in tasks:
                bar.update(running=1)
                res = execute(t.key, t.func, t.args, t.kwargs)
                results.append(res)
                bar.update(res, running=0)
                if on_result:
                    on_result(res)
            return BatchRun(results, "serial", 1, 0.0, time.perf_counter() - t0)
        with ray_session(options) as startup:
            results, slots = _run_on_ray(tasks, options, bar, on_result)
        return BatchRun(results, "ray", slots, startup, time.perf_counter() - t0)
    finally:
        bar.close()


def _run_on_ray(tasks: Sequence[Task], options: EngineOptions, bar: _Progress,
                on_result: Callable[[TaskResult], None] | None) -> tuple[list[TaskResult], int]:
    import ray

    remote = ray.remote(num_cpus=options.cpus_per_task, max_retries=options.max_retries,
                        retry_exceptions=False)(execute)
    cpus = ray.cluster_resources().get("CPU", 1.0)
    slots = max(1, int(cpus // options.cpus_per_task))
    if options.workers is not None:  # on a joined cluster, --workers caps the tasks in flight
        slots = min(slots, options.workers)
    results: dict[str, TaskResult] = {}
    queue = list(tasks)
    pending: dict[Any, str] = {}
    # at most `slots` tasks in flight: every submitted task runs, so "running" is exact and a Ctrl-C
    # leaves nothing queued inside Ray
    while queue or pending:
        while queue and len(pending) < slots:
            t = queue.pop(0)
            pending[remote.remote(t.key, t.func, t.args, t.kwargs)] = t.key
        bar.update(running=len(pending))
        ready, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
        for ref in ready:
            key = pending.pop(ref)
            try:
                res = ray.get(ref)
            except ray.exceptions.RayError as exc:  # the worker died more often than max_retries
                res = TaskResult(key, False, error=f"worker lost after {options.max_retries} retries: "
                                                   f"{one_line(exc)}")
            results[key] = res
            bar.update(res, running=len(pending))
            if on_result:
                on_result(res)
    return [results[t.key] for t in tasks], slots


# ------------------------------------------------------------------------------------------
# learned models: one long-lived actor per GPU
# ------------------------------------------------------------------------------------------
def resolve_factory(factory: str) -> Any:
    """"module:Attr" -> the object (a class or a function)."""
    module, _, attr = factory.partition(":")
    if not module or not attr:
        raise ValueError(f"factory must look like 'package.module:Class', got {factory!r}")
    return getattr(importlib.import_module(module), attr)


class ModelHost:
    """Holds one model; the body of an actor (or used in-process when serial).

    factory: "module:Class"; the model is `Class.from_pretrained(**kwargs)` when the class has that
    method, else `Class(**kwargs)`. device_kwarg: the keyword that receives "cuda" when this actor was
    given a GPU (Ray sets CUDA_VISIBLE_DEVICES to it) and "cpu" otherwise, unless kwargs name it.
    """

    def __init__(self, factory: str, kwargs: dict[str, Any] | None = None, device_kwarg: str | None = "device"):
        gpu_ids: list = []
        with contextlib.suppress(Exception):
            import ray

            if ray.is_initialized():
                gpu_ids = list(ray.get_gpu_ids())
        self.device = "cuda" if gpu_ids else "cpu"
        kw = dict(kwargs or {})
        if device_kwarg and device_kwarg not in kw:
            kw[device_kwarg] = self.device
        cls = resolve_factory(factory)
        make = getattr(cls, "from_pretrained", None) or cls
        self.model = make(**kw)
        self.info_ = {"device": self.device, "gpu_ids": [str(g) for g in gpu_ids], "pid": os.getpid(),
                      "host": socket.gethostname()}

    def info(self) -> dict[str, Any]:
        return self.info_

    def run(self, method: str, batch: list[Any], kwargs: dict[str, Any] | None = None) -> list[Any]:
        """`model.<method>(batch, **kwargs)`; it must return one output per item."""
        out = list(getattr(self.model, method)(batch, **(kwargs or {})))
        if len(out) != len(batch):
            raise ValueError(f"{method} returned {len(out)} outputs for a batch of {len(batch)}")
        return out


class ModelActorPool:
    """Long-lived model actors: one per GPU of the cluster (`num_gpus=1` each), or `cpu_actors` CPU
    actors when it has none; `num_actors` caps / sets the count. With `EngineOptions.serial` the
    model lives in this process. Use as a context manager (or call close())."""

    def __init__(self, factory: str, kwargs: dict[str, Any] | None = None, *, method: str = "__call__",
                 batch_size: int = 8, options: EngineOptions | None = None, num_actors: int | None = None,
                 cpu_actors: int = 1, device_kwarg: str | None = "device"):
        self.method, self.batch_size = method, max(1, int(batch_size))
        self.options = options or EngineOptions()
        self._local: ModelHost | None = None
        self._actors: list[Any] = []
        self._started_ray = False
        if self.options.serial:
            self._local = ModelHost(factory, kwargs, device_kwarg)
            return
        import ray

        self._started_ray = not ray.is_initialized()
        start_ray(self.options)
        gpus = int(ray.cluster_resources().get("GPU", 0))
        count = num_actors or (gpus if gpus else cpu_actors)
        resources = {"num_gpus": 1} if gpus else {"num_cpus": 1}
        actor_cls = ray.remote(max_restarts=1, max_task_retries=1, **resources)(ModelHost)
        self._actors = [actor_cls.remote(factory, kwargs, device_kwarg) for _ in range(max(1, count))]

    @property
    def num_actors(self) -> int:
        return len(self._actors) or 1

    def targets(self) -> list[Any]:
        """What tasks get to reach the model: the Ray actor handles (call `run.remote(...)`), or
        the in-process ModelHost when serial."""
        return list(self._actors) if self._actors else [self._local]

    def info(self) -> list[dict[str, Any]]:
        if self._local is not None:
            return [self._local.info()]
        import ray

        return ray.get([a.info.remote() for a in self._actors])

    def map(self, items: Sequence[Any], kwargs: dict[str, Any] | None = None) -> list[Any]:
        """One output per item, in order; items are sent in batches of `batch_size`, each batch to
        the next free actor."""
        batches = [list(items[k:k + self.batch_size]) for k in range(0, len(items), self.batch_size)]
        if self._local is not None:
            return [y for b in batches for y in self._local.run(self.method, b, kwargs)]
        from ray.util import ActorPool

        pool = ActorPool(self._actors)
        outs = pool.map(lambda actor, b: actor.run.remote(self.method, b, kwargs), batches)
        return [y for out in outs for y in out]

    def close(self) -> None:
        if self._actors:
            import ray

            for a in self._actors:
                ray.kill(a)
            self._actors = []
            if self._started_ray:
                ray.shutdown()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
