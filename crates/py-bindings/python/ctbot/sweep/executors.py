"""Where the points run: local worker processes, or Ray tasks on a cluster.

Both yield one result row per point as the points finish (in completion order); a
point whose worker fails outside `evaluate` (a process that died, a lost node) yields
an error row. Closing the iterator early cancels what has not started.
"""

from __future__ import annotations

import multiprocessing
import os
import sys
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Callable, Generator, Optional, Sequence

from .connect import check_reachable
from .evaluate import error_row, init_worker, local_task, ray_task, worker_env
from .spec import Point, Spec


def default_workers(threads: int = 1) -> int:
    """Local worker processes: the usable cores over the threads per point."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    return max(1, cores // max(1, threads))


def run_local(
    spec: Spec,
    points: Sequence[Point],
    workers: int,
    task: Callable[[int, dict], dict] = local_task,
) -> Generator[dict[str, Any], None, None]:
    """Runs the points in `workers` fresh ("spawn") processes, each given the spec once
    at its start and then `task(index, values)` per point; at most two points are
    queued per worker, so an interrupted run leaves little started-but-unsaved work.
    When a worker process dies, the pool is replaced and the points that were running
    are run again one at a time: the one that kills its worker alone is recorded as
    failed, the others complete."""
    todo = list(reversed(points))
    suspects: list[Point] = []
    running: dict[Future, Point] = {}
    pool = _pool(workers, spec)
    try:
        while todo or running or suspects:
            if suspects:
                p = suspects.pop()
                try:
                    yield pool.submit(task, p.index, p.values).result()
                except BrokenProcessPool as e:
                    yield error_row(
                        p, RuntimeError(f"the worker process died running this point ({e})")
                    )
                    pool.shutdown(wait=True)
                    pool = _pool(workers, spec)
                except Exception as e:  # e.g. the row could not be sent back
                    yield error_row(p, e)
                continue
            while todo and len(running) < 2 * workers:
                p = todo.pop()
                running[pool.submit(task, p.index, p.values)] = p
            done, _ = wait(running, return_when=FIRST_COMPLETED)
            for f in done:
                p = running.pop(f)
                try:
                    yield f.result()
                except BrokenProcessPool:
                    suspects.append(p)
                except Exception as e:
                    yield error_row(p, e)
            if suspects:  # the pool is broken: everything still queued failed with it
                suspects += running.values()
                running.clear()
                pool.shutdown(wait=True, cancel_futures=True)
                pool = _pool(workers, spec)
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _pool(workers: int, spec: Spec) -> ProcessPoolExecutor:
    # spawn, not fork: the parent may already hold a running thread pool.
    ctx = multiprocessing.get_context("spawn")
    return ProcessPoolExecutor(
        max_workers=workers, mp_context=ctx, initializer=init_worker, initargs=(spec,)
    )


def ray_session(address: Optional[str], **init: Any) -> bool:
    """Connects to Ray unless already connected: `address` "local" starts a Ray instance
    on this machine, anything else is passed to `ray.init(address=...)` ("auto",
    "ray://head:10001", "head:6379"), after checking that the head accepts a connection
    within a bounded time (`connect.check_reachable`): a wrong address is a
    RuntimeError at once, not Ray's minutes of retries. Returns whether this call
    connected (and so should disconnect)."""
    try:
        import ray
    except ImportError:
        raise RuntimeError("Ray mode needs the `ray` package: pip install 'ray>=2.40'") from None
    if ray.is_initialized():
        return False
    kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, **init}
    if address and address != "local":
        check_reachable(address)
        kwargs["address"] = address
    ray.init(**kwargs)
    return True


def run_ray(
    spec: Spec, points: Sequence[Point], address: Optional[str] = None
) -> Generator[dict[str, Any], None, None]:
    """Runs each point as a Ray task (`num_cpus = spec.threads`) on the connected
    cluster (connecting first, see `ray_session`). The spec (base scene, parameters,
    body meshes) goes into the object store once with `ray.put`; each task carries only
    its index and values and its worker reads the spec from the store once."""
    import ray

    owned = ray_session(address)
    largest = max((n["Resources"].get("CPU", 0) for n in ray.nodes() if n["Alive"]), default=0)
    if largest < spec.threads:  # an autoscaling cluster may still add one
        print(
            f"ctbot-sweep: warning: sweep.threads = {spec.threads} but no Ray node has that "
            f"many CPUs (largest: {largest:g}); the tasks wait until such a node joins",
            file=sys.stderr,
        )
    task = ray.remote(ray_task).options(
        num_cpus=spec.threads,
        max_retries=1,
        runtime_env={"env_vars": worker_env(spec.threads)},
    )
    pending: dict[Any, Point] = {}
    try:
        shared = [ray.put(spec)]  # in a list: the tasks get the reference, not a copy
        pending = {task.remote(shared, p.index, p.values): p for p in points}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=len(pending), timeout=0.5)
            for ref in done:
                p = pending.pop(ref)
                try:
                    yield ray.get(ref)
                except Exception as e:  # worker or node lost after the retry
                    yield error_row(p, e)
    finally:
        for ref in pending:
            ray.cancel(ref)
        if owned:
            ray.shutdown()
