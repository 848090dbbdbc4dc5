"""`ctbot-sweep bench`: the same design through one process, the local executor and Ray.

Reports, per executor: wall time, design points per second per core, the share of the
cores' time spent inside the points (efficiency), the overhead per point (core time
beyond the point's own), the CPU time the points got over their wall time (below 100 %
when other work shares the machine), and the overhead of an empty task; and whether the
three gave identical metrics.
"""

from __future__ import annotations

import os
import platform
import time
from concurrent.futures import ProcessPoolExecutor
import multiprocessing
from typing import Any, Optional

from .executors import default_workers, ray_session, run_local, run_ray
from .spec import METRICS, parse_spec


def _noop(x: int) -> int:
    return x


def bench_spec(points: int, n: int) -> dict:
    """The benchmark design: `points` base heights over a coarse phantom, `n` samples."""
    return {
        "scene": {
            "patient": {"kind": "mird", "organ_resolution": 0.006, "skin_resolution": 0.02},
            "sdf": {"step": 0.01},
        },
        "workspace": {"n": n, "bin_radius": 0.01},
        "parameters": {"base.position[1]": {"min": -0.24, "max": -0.16, "steps": points}},
    }


def bench(
    workers: Optional[int] = None,
    points: int = 8,
    n: int = 20_000,
    noop: int = 200,
    ray: str = "local",
) -> str:
    """Runs the benchmark and returns its report (a text table)."""
    import ray as ray_mod

    workers = workers or default_workers()
    spec = parse_spec(bench_spec(points, n))
    design = spec.design()
    results: dict[str, dict[str, dict[str, Any]]] = {}
    lines = []

    def record(
        name: str, cores: int, wall: float, rows: list[dict[str, Any]], extra: str = ""
    ) -> None:
        results[name] = {r["point_id"]: r for r in rows}
        busy = sum(r["task_seconds"] for r in rows)
        cpu = sum(r["task_cpu_seconds"] for r in rows)
        lines.append(
            f"{name:<8} {cores:>5} {wall:>8.2f} {len(rows) / (wall * cores):>13.3f} "
            f"{busy / (wall * cores):>10.0%} {(wall * cores - busy) / len(rows):>13.3f} "
            f"{cpu / busy:>8.0%}  {extra}"
        )

    t = time.perf_counter()
    serial = list(run_local(spec, design, 1))
    record("serial", 1, time.perf_counter() - t, serial, "one local process")

    t = time.perf_counter()
    local = list(run_local(spec, design, workers))
    record("local", workers, time.perf_counter() - t, local, "incl. starting the processes")
    local_noop = _pool_noop(workers, noop)

    t = time.perf_counter()
    owned = ray_session(ray, **({"num_cpus": workers} if ray == "local" else {}))
    connect = time.perf_counter() - t
    try:
        cores = int(ray_mod.cluster_resources().get("CPU", workers))
        t = time.perf_counter()
        remote = list(run_ray(spec, design))
        record(
            "ray", cores, time.perf_counter() - t, remote, f"ray.init {connect:.1f} s not included"
        )
        ray_noop = _ray_noop(cores, noop)
    finally:
        if owned:
            ray_mod.shutdown()

    same = all(
        all(results[m][pid][k] == serial_row[k] for k in METRICS)
        for m in ("local", "ray")
        for pid, serial_row in results["serial"].items()
    )
    head = (
        f"ctbot-sweep bench: {len(design)} points x {n} samples (coarse phantom), "
        f"{platform.processor() or platform.machine()}, {default_workers()} usable cores, "
        f"Python {platform.python_version()}, load average {os.getloadavg()[0]:.1f} at the end\n"
        f"{'executor':<8} {'cores':>5} {'wall s':>8} {'points/s/core':>13} {'efficiency':>10} "
        f"{'overhead s/pt':>13} {'cpu/wall':>8}"
    )
    tail = (
        f"empty task overhead (core ms per task, {noop} tasks): local {local_noop * 1e3:.2f}, "
        f"ray {ray_noop * 1e3:.2f}\n"
        f"per point (serial): {sum(r['task_seconds'] for r in serial) / len(serial):.3f} s; "
        f"metrics identical across executors: {'yes' if same else 'NO'}"
    )
    return "\n".join([head, *lines, tail])


def _pool_noop(workers: int, count: int) -> float:
    """Core seconds per empty task through a warm local pool."""
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        list(pool.map(_noop, range(workers * 2)))  # start the processes
        t = time.perf_counter()
        list(pool.map(_noop, range(count)))
        return (time.perf_counter() - t) * workers / count


def _ray_noop(cores: int, count: int) -> float:
    """Core seconds per empty Ray task on the connected cluster (warm workers)."""
    import ray

    task = ray.remote(num_cpus=1)(_noop)
    ray.get([task.remote(i) for i in range(cores * 2)])
    t = time.perf_counter()
    ray.get([task.remote(i) for i in range(count)])
    return (time.perf_counter() - t) * cores / count
