"""Run independent units of work as Ray tasks, or one by one in this process when Ray is absent.

The one execution layer of tomgs for work that splits into independent, resumable units: the
recordings of ``tomgs batch`` (each a whole pipeline in its own workspace), and any other unit
whose state lives in files (each unit must be safe to rerun after a kill: stages write atomically
and resume through the manifest). The API, for every caller::

    outcomes = run_tasks(fn, items, use_ray=None, address=None, workers=None,
                         cpus_per_task=2, retries=0, on_done=None)

* ``fn(item) -> value``: a **module-level** function (Ray workers import it by name, so it must
  live in an importable module, not a closure or lambda); ``item`` and ``value`` must pickle
  (small plain data: paths, option dicts, figure dicts; pass file paths, not frames). It runs in a
  Ray worker process, so it must not rely on state of the calling process.
* ``use_ray``: ``None`` (default) uses Ray when ``import ray`` works and otherwise runs the items
  one by one here (the same ``fn``, the same outcomes); ``False`` always runs them here;
  ``True`` requires Ray (``InputError`` when it is not installed: ``pip install -e ".[cluster]"``).
* ``address``: a Ray cluster to join (``ray://host:10001`` or ``host:6379``); default the
  ``RAY_ADDRESS`` environment variable; without either, a private local Ray is started for the
  call (``ray.init(address="local")``: never someone else's ``ray start`` cluster on this host)
  and shut down at its end. A Ray already initialised by the caller is used as it is.
* ``workers``: at most this many items in flight. Local Ray gets ``workers * cpus_per_task``
  CPUs. Default: locally ``max(1, os.cpu_count() // cpus_per_task)``; on a cluster no limit (the
  cluster's CPUs decide).
* ``cpus_per_task``: CPUs each item reserves in Ray's scheduler (Ray also sets the task's
  ``OMP_NUM_THREADS`` to it). Default :data:`CPUS_PER_TASK` = 2: the pipeline's torch, numba and
  OpenCV parts use a few threads each, so one task per two cores keeps them from starving each
  other without leaving cores idle.
* ``retries``: Ray re-runs an item whose worker process died this many times (default 0: a
  killed item is reported, and the caller reruns it; resumable units lose nothing).
* ``on_done(outcome)``: called in this process as each item finishes (in completion order),
  e.g. to print a line or rewrite a summary file.

Returns one :class:`TaskOutcome` per item, in the order of ``items``. An exception raised by
``fn`` or a worker that died fails only that item (``ok=False``, ``error`` one line); the others
run on. ``KeyboardInterrupt`` in this process cancels the items in flight and propagates.
"""
from __future__ import annotations

import os
import socket
import time
from dataclasses import dataclass
from typing import Any, Callable, Sequence

from tomgs_recon.errors import InputError

CPUS_PER_TASK = 2            # CPUs one task reserves by default (see the module docstring)
LOCAL_OBJECT_STORE_MB = 256  # local Ray's shared-memory store: tasks pass only small dicts through it


@dataclass
class TaskOutcome:
    """What became of one item."""

    index: int
    """position in ``items``"""
    ok: bool
    value: Any = None
    """``fn(item)`` when ``ok``"""
    error: str | None = None
    """one line when not ``ok``"""
    error_type: str | None = None
    """the exception's class name, or 'WorkerDied' / 'Cancelled'"""
    seconds: float = 0.0
    """wall time of ``fn`` (for a dead worker: since the item was started)"""
    engine: str = "local"
    """'ray' or 'local' (one by one in the calling process)"""
    host: str = ""
    """host name and pid that ran it"""
    pid: int | None = None


def ray_available() -> bool:
    """True when Ray can be imported here."""
    try:
        import ray  # noqa: F401
    except ImportError:
        return False
    return True


def default_workers(cpus_per_task: int = CPUS_PER_TASK) -> int:
    """Items in flight on a local run: one per ``cpus_per_task`` cores, at least one."""
    return max(1, (os.cpu_count() or 1) // max(1, cpus_per_task))


def _one_line(e: BaseException) -> str:
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__


def _invoke(fn: Callable, item: Any) -> tuple[Any, float, str, int]:
    """Run ``fn(item)`` and report where and how long (the body of every task)."""
    t0 = time.perf_counter()
    value = fn(item)
    return value, time.perf_counter() - t0, socket.gethostname(), os.getpid()


def _run_here(fn, items, on_done) -> list[TaskOutcome]:
    out = []
    for i, item in enumerate(items):
        t0 = time.perf_counter()
        try:
            value, dt, host, pid = _invoke(fn, item)
            res = TaskOutcome(i, True, value, seconds=dt, host=host, pid=pid)
        except Exception as e:  # one failed item never stops the others
            res = TaskOutcome(i, False, error=_one_line(e), error_type=type(e).__name__,
                              seconds=time.perf_counter() - t0, host=socket.gethostname(), pid=os.getpid())
        out.append(res)
        if on_done is not None:
            on_done(res)
    return out


def _failure(ray, e: BaseException, index: int, seconds: float) -> TaskOutcome:
    exc = ray.exceptions
    if isinstance(e, exc.RayTaskError):
        cause = getattr(e, "cause", None)
        if isinstance(cause, BaseException):
            return TaskOutcome(index, False, error=_one_line(cause), error_type=type(cause).__name__,
                               seconds=seconds, engine="ray")
        return TaskOutcome(index, False, error=_one_line(e), error_type=type(e).__name__,
                           seconds=seconds, engine="ray")
    if isinstance(e, exc.TaskCancelledError):
        return TaskOutcome(index, False, error="cancelled", error_type="Cancelled", seconds=seconds, engine="ray")
    # WorkerCrashedError, NodeDiedError, OutOfMemoryError, ...: the process running it is gone
    return TaskOutcome(index, False, error=f"the worker running it died ({type(e).__name__}: killed, out of "
                                           "memory or node lost); rerun to resume",
                       error_type="WorkerDied", seconds=seconds, engine="ray")


def _run_ray(ray, fn, items, address, workers, cpus_per_task, retries, on_done) -> list[TaskOutcome]:
    started_here = False
    if not ray.is_initialized():
        if address:
            ray.init(address=address, include_dashboard=False)
        else:
            ray.init(address="local", num_cpus=workers * cpus_per_task, num_gpus=0, include_dashboard=False,
                     object_store_memory=LOCAL_OBJECT_STORE_MB * 2**20)
        started_here = True
    try:
        remote = ray.remote(_invoke).options(num_cpus=cpus_per_task, max_retries=retries)
        cap = workers if workers else len(items)
        results: list[TaskOutcome | None] = [None] * len(items)
        queue = list(range(len(items)))
        running: dict[Any, tuple[int, float]] = {}
        try:
            while queue or running:
                while queue and len(running) < cap:
                    i = queue.pop(0)
                    running[remote.remote(fn, items[i])] = (i, time.perf_counter())
                ready, _ = ray.wait(list(running), num_returns=1)
                for ref in ready:
                    i, t0 = running.pop(ref)
                    try:
                        value, dt, host, pid = ray.get(ref)
                        res = TaskOutcome(i, True, value, seconds=dt, engine="ray", host=host, pid=pid)
                    except ray.exceptions.RayError as e:
                        res = _failure(ray, e, i, time.perf_counter() - t0)
                    results[i] = res
                    if on_done is not None:
                        on_done(res)
        except KeyboardInterrupt:
            for ref in running:
                ray.cancel(ref, force=True)
            raise
        return [r for r in results if r is not None]
    finally:
        if started_here:
            ray.shutdown()


@dataclass(frozen=True)
class Engine:
    """Where :func:`run_tasks` runs its items (what it resolved from its arguments)."""

    use_ray: bool
    address: str | None
    """Ray cluster address; None: a private local Ray (or no Ray)"""
    workers: int | None
    """items in flight; None: as many as the cluster schedules"""
    cpus_per_task: int
    description: str
    """one line for messages and summaries"""


def _cpus(n: int) -> str:
    return f"{n} CPU" if n == 1 else f"{n} CPUs"


def resolve_engine(use_ray: bool | None = None, address: str | None = None, workers: int | None = None,
                   cpus_per_task: int = CPUS_PER_TASK) -> Engine:
    """The engine :func:`run_tasks` uses for these arguments (``InputError`` on impossible ones)."""
    if workers is not None and (not isinstance(workers, int) or workers < 1):
        raise InputError(f"--workers {workers}: must be an integer >= 1")
    if not isinstance(cpus_per_task, int) or cpus_per_task < 1:
        raise InputError(f"--cpus-per-task {cpus_per_task}: must be an integer >= 1")
    explicit = address
    address = address or os.environ.get("RAY_ADDRESS") or None
    have = ray_available()
    if use_ray and not have:
        raise InputError('Ray is not installed (pip install -e ".[cluster]"), so it cannot run the tasks')
    if explicit and not (have and use_ray is not False):
        raise InputError(f"--ray-address {explicit}: Ray is off or not installed (pip install -e \".[cluster]\")")
    if use_ray is False or not have:
        why = "Ray off" if use_ray is False else "Ray not installed"
        return Engine(False, None, 1, cpus_per_task, f"one by one in this process ({why})")
    if address:
        cap = f"at most {workers} at once" if workers else "as many at once as it schedules"
        return Engine(True, address, workers, cpus_per_task,
                      f"Ray cluster {address} ({_cpus(cpus_per_task)} per task, {cap})")
    workers = workers or default_workers(cpus_per_task)
    return Engine(True, None, workers, cpus_per_task,
                  f"local Ray ({_cpus(workers * cpus_per_task)}, {cpus_per_task} per task, {workers} at once)")


def run_tasks(fn: Callable[[Any], Any], items: Sequence[Any], *, use_ray: bool | None = None,
              address: str | None = None, workers: int | None = None, cpus_per_task: int = CPUS_PER_TASK,
              retries: int = 0, on_done: Callable[[TaskOutcome], None] | None = None) -> list[TaskOutcome]:
    """Run ``fn`` over ``items`` on Ray or one by one here (the API is in the module docstring)."""
    items = list(items)
    if not isinstance(retries, int) or retries < 0:
        raise InputError(f"--retries {retries}: must be an integer >= 0")
    eng = resolve_engine(use_ray, address, workers, cpus_per_task)
    if not items:
        return []
    if not eng.use_ray:
        return _run_here(fn, items, on_done)
    import ray

    return _run_ray(ray, fn, items, eng.address, eng.workers, eng.cpus_per_task, retries, on_done)
