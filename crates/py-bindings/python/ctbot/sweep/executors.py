"""Where the points run: local worker processes, or Ray tasks on a cluster.

Both yield one result row per point as the points finish (in completion order); a
point whose worker fails outside `evaluate` (a process that died, a lost node) yields
an error row. Closing the iterator early cancels what has not started.
"""

from __future__ import annotations

import multiprocessing
import os
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from typing import Any, Iterator, Optional, Sequence

from .evaluate import error_row, evaluate, init_worker, worker_env
from .spec import Point


def default_workers(threads: int = 1) -> int:
    """Local worker processes: the usable cores over the threads per point."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    return max(1, cores // max(1, threads))


def run_local(payload: dict, points: Sequence[Point], workers: int) -> Iterator[dict[str, Any]]:
    """Runs the points in `workers` fresh ("spawn") processes, at most two points
    queued per worker so an interrupted run leaves little started-but-unsaved work."""
    # spawn, not fork: the parent may already hold a running thread pool.
    ctx = multiprocessing.get_context("spawn")
    threads = int(payload.get("threads", 1))
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=init_worker, initargs=(threads,))
    todo = list(reversed(points))
    running: dict[Future, Point] = {}
    try:
        while todo or running:
            while todo and len(running) < 2 * workers:
                p = todo.pop()
                running[pool.submit(evaluate, payload, p)] = p
            done, _ = wait(running, return_when=FIRST_COMPLETED)
            for f in done:
                p = running.pop(f)
                try:
                    yield f.result()
                except Exception as e:  # the worker died (BrokenProcessPool) or failed to unpickle
                    yield error_row(p, e)
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def ray_session(address: Optional[str], **init: Any) -> bool:
    """Connects to Ray unless already connected: `address` "local" starts a Ray instance
    on this machine, anything else is passed to `ray.init(address=...)` ("auto",
    "ray://head:10001", "head:6379"). Returns whether this call connected (and so
    should disconnect)."""
    try:
        import ray
    except ImportError:
        raise RuntimeError("Ray mode needs the `ray` package: pip install 'ray>=2.40'") from None
    if ray.is_initialized():
        return False
    kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, **init}
    if address and address != "local":
        kwargs["address"] = address
    ray.init(**kwargs)
    return True


def run_ray(payload: dict, points: Sequence[Point], threads: int, address: Optional[str] = None) -> Iterator[dict[str, Any]]:
    """Runs each point as a Ray task (`num_cpus = threads`) on the connected cluster
    (connecting first, see `ray_session`). The payload (body meshes, settings) goes
    into the object store once with `ray.put`; the tasks read it from there."""
    import ray

    owned = ray_session(address)
    task = ray.remote(evaluate).options(
        num_cpus=threads, max_retries=1, runtime_env={"env_vars": worker_env(threads)}
    )
    pending: dict[Any, Point] = {}
    try:
        shared = ray.put(payload)
        pending = {task.remote(shared, p): p for p in points}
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
