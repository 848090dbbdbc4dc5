"""A sweep run: the points not yet recorded, sent to an executor, recorded as they finish."""

from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Optional, Union

from .executors import default_workers, run_local, run_ray
from .spec import Spec
from .store import Buffer, ResultStore, schema

Progress = Union[bool, Callable[[int, int], object]]


@dataclass
class RunSummary:
    """What one run did: design size, points skipped as already recorded, points run,
    of them failed, wall time (s), the executor ("local" or "ray") and the output."""

    points: int
    skipped: int
    ran: int
    failed: int
    seconds: float
    mode: str
    out: Path


def ray_address(ray: Optional[str] = None) -> Optional[str]:
    """The Ray address the command line uses: the argument, else $RAY_ADDRESS, else
    None (local processes)."""
    return ray or os.environ.get("RAY_ADDRESS") or None


def run(
    spec: Spec,
    out: Union[str, os.PathLike],
    ray: Optional[str] = None,
    workers: Optional[int] = None,
    retry_failed: bool = False,
    limit: Optional[int] = None,
    progress: Progress = True,
    flush_rows: int = 16,
    flush_seconds: float = 5.0,
) -> RunSummary:
    """Runs the design points of `spec` not yet recorded in `out/results/`.

    `ray`: a Ray address ("local", "auto", "ray://head:10001"; `ray_address()` reads
    $RAY_ADDRESS) runs the points as Ray tasks, None runs them in `workers` local
    processes (default: the cores over `spec.threads`). `retry_failed` reruns recorded
    failures; `limit` stops after that many new points. `progress`: a bar on stderr,
    False, or `f(done, total)`.
    Results are flushed every `flush_rows` rows or `flush_seconds` s.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    store = ResultStore(out)
    design = spec.design()
    done = store.done(include_failed=not retry_failed)
    todo = [p for p in design if p.point_id not in done]
    if limit is not None:
        todo = todo[:limit]
    address = ray or None
    mode = "ray" if address else "local"
    start = time.perf_counter()
    failed = 0
    if todo:
        rows = (
            run_ray(spec, todo, address)
            if address
            else run_local(spec, todo, workers or min(default_workers(spec.threads), len(todo)))
        )
        values = {p.point_id: p.values for p in todo}
        buffer = Buffer(store, schema(spec), flush_rows, flush_seconds)
        bar = _bar(progress, len(todo))
        try:
            for row in rows:
                row.update(values[row["point_id"]])
                buffer.add(row)
                failed += row["status"] != "ok"
                bar(1, failed)
        finally:
            buffer.flush()
            bar(0, failed, close=True)
            rows.close()
        store.compact()
    skipped = sum(p.point_id in done for p in design)
    return RunSummary(
        len(design), skipped, len(todo), failed, time.perf_counter() - start, mode, out
    )


def _bar(progress: Progress, total: int) -> Callable[..., None]:
    """A progress reporter `(advance, failed, close=False)`: tqdm when installed, else
    a line on stderr; a callable gets `(done, total)`."""
    count = [0]
    if callable(progress):

        def call(n: int, failed: int, close: bool = False) -> None:
            count[0] += n
            if n:
                progress(count[0], total)

        return call
    if not progress:
        return lambda n, failed, close=False: None
    try:
        from tqdm import tqdm
    except ImportError:
        tqdm = None
    if tqdm is not None:
        t = tqdm(total=total, unit="point", desc="sweep", file=sys.stderr, dynamic_ncols=True)

        def step(n: int, failed: int, close: bool = False) -> None:
            if n:
                t.update(n)
                t.set_postfix(failed=failed, refresh=False)
            if close:
                t.close()

        return step

    def line(n: int, failed: int, close: bool = False) -> None:
        count[0] += n
        sys.stderr.write(f"\rsweep: {count[0]}/{total} points ({failed} failed)")
        if close:
            sys.stderr.write("\n")
        sys.stderr.flush()

    return line


def best(table: Any, spec: Spec) -> list[dict[str, Any]]:
    """The `spec.best` successful rows with the highest `spec.rank_by`, best first
    (ties by design order)."""
    rows = [r for r in table.to_pylist() if r["status"] == "ok" and r[spec.rank_by] is not None]
    rows.sort(key=lambda r: (-r[spec.rank_by], r["index"]))
    return rows[: spec.best]
