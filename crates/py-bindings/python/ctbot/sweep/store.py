"""The results of a sweep: Parquet part files in `OUT/results/`, appended as points finish.

Each flush writes a new part (to a hidden temporary name, then renamed into place), so
a crash can lose only the rows not yet flushed and never damages a written part. A
point's latest row wins when a point appears twice (a retried failure). `compact`
merges the parts into one.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any, Iterable, Optional

try:
    import pyarrow as pa
    import pyarrow.parquet as pq
except ImportError as _missing:  # the sweep's optional dependency
    raise ImportError(
        "ctbot.sweep writes its results with pyarrow: pip install pyarrow "
        "(or install ctbot with its [sweep] extra)"
    ) from _missing

from .evaluate import TIMING
from .spec import METRICS, Spec

_ARROW = {bool: pa.bool_(), int: pa.int64(), float: pa.float64(), str: pa.string()}


def schema(spec: Spec) -> pa.Schema:
    """Columns of a spec's results: point_id, index, status, error, one column per
    parameter (named by its key), the metrics, the timing columns."""
    fields = [
        pa.field("point_id", pa.string(), nullable=False),
        pa.field("index", pa.int64()),
        pa.field("status", pa.string()),
        pa.field("error", pa.string()),
    ]
    fields += [pa.field(p.key, _ARROW[p.kind]) for p in spec.parameters]
    fields += [pa.field(m, _ARROW[kind]) for m, kind in METRICS.items()]
    fields += [pa.field(t, pa.float64()) for t in TIMING if t != "worker"]
    fields += [pa.field("worker", pa.string())]
    return pa.schema(fields)


class ResultStore:
    """The results directory of one sweep output directory."""

    def __init__(self, out: os.PathLike | str):
        self.dir = Path(out) / "results"

    def parts(self) -> list[Path]:
        """The written parts, oldest first."""
        if not self.dir.is_dir():
            return []
        return sorted(
            p for p in self.dir.iterdir() if p.suffix == ".parquet" and not p.name.startswith(".")
        )

    def read(self) -> Optional[pa.Table]:
        """Every point's latest row, in design order (None when nothing was written)."""
        parts = self.parts()
        if not parts:
            return None
        table = pa.concat_tables([pq.read_table(p) for p in parts], promote_options="default")
        last: dict[str, int] = {}
        for i, pid in enumerate(table.column("point_id").to_pylist()):
            last[pid] = i
        table = table.take(sorted(last.values()))
        return table.sort_by([("index", "ascending"), ("point_id", "ascending")])

    def done(self, include_failed: bool = True) -> set[str]:
        """Ids of the recorded points (only the successful ones unless include_failed)."""
        t = self.read()
        if t is None:
            return set()
        ids, status = t.column("point_id").to_pylist(), t.column("status").to_pylist()
        return {i for i, s in zip(ids, status) if include_failed or s == "ok"}

    def append(self, rows: Iterable[dict[str, Any]], spec_schema: pa.Schema) -> Optional[Path]:
        """Writes the rows (dicts, parameter values included) as a new part."""
        rows = list(rows)
        if not rows:
            return None
        self.dir.mkdir(parents=True, exist_ok=True)
        table = pa.Table.from_pylist(rows, schema=spec_schema)
        name = f"part-{time.time_ns():020d}-{os.getpid()}.parquet"
        tmp = self.dir / f".{name}.tmp"
        pq.write_table(table, tmp)
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        final = self.dir / name
        os.replace(tmp, final)
        return final

    def compact(self) -> None:
        """Replaces the parts by one holding every point's latest row."""
        parts = self.parts()
        if len(parts) < 2:
            return
        table = self.read()
        assert table is not None
        name = f"part-{time.time_ns():020d}-{os.getpid()}.parquet"
        tmp = self.dir / f".{name}.tmp"
        pq.write_table(table, tmp)
        os.replace(tmp, self.dir / name)
        for p in parts:  # a crash here leaves duplicates, which `read` resolves
            p.unlink()


class Buffer:
    """Rows waiting to be written: flushed at `rows` rows, or on arrival when the last
    flush is `seconds` old (so slow points are written one by one as they finish)."""

    def __init__(
        self, store: ResultStore, spec_schema: pa.Schema, rows: int = 16, seconds: float = 5.0
    ):
        self.store, self.schema = store, spec_schema
        self.limit, self.seconds = rows, seconds
        self.rows: list[dict[str, Any]] = []
        self.last = time.monotonic()

    def add(self, row: dict[str, Any]) -> None:
        """Adds a row; flushes when full or when the last flush is old enough."""
        self.rows.append(row)
        if len(self.rows) >= self.limit or time.monotonic() - self.last >= self.seconds:
            self.flush()

    def flush(self) -> None:
        """Writes the waiting rows as a part."""
        self.store.append(self.rows, self.schema)
        self.rows = []
        self.last = time.monotonic()
