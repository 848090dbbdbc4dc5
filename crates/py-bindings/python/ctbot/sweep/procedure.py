"""Batches of simulated procedures as a sweep (docs/PROCEDURE.md, docs/SWEEPS.md).

A spec with a `[procedure]` table runs seeded `ctbot procedure` batches: the seeds are
cut into chunks, each chunk is one task that runs the host binary (`ctbot procedure
--runs K --seed S --quiet`) in a private folder, on local worker processes or as Ray
tasks, and the runs are joined in seed order into `OUT/runs.json`, the same file (and the
same numbers, for the same seeds) as `ctbot procedure --runs N --seed S` writes:

```toml
[procedure]
runs = 100          # seeds seed .. seed + runs - 1
seed = 1
chunk = 10          # seeds per task
compare = true      # also every seed without correction
slice_mm = 1.25     # check-scan slices
# binary = "/path/to/ctbot"   # default: $CTBOT_BIN, then `ctbot` on PATH
```

On a Ray cluster every node needs the binary at the same path.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import tempfile
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

from .spec import SpecError

KEYS = ("runs", "seed", "chunk", "compare", "slice_mm", "binary")


@dataclass(frozen=True)
class ProcedureSpec:
    """A validated `[procedure]` table."""

    runs: int
    seed: int
    chunk: int
    compare: bool
    slice_mm: float
    binary: str

    def chunks(self) -> list[tuple[int, int, bool]]:
        """The tasks: (first seed, runs, with correction), corrected ones first."""
        out = []
        for correct in [True, False] if self.compare else [True]:
            for s in range(self.seed, self.seed + self.runs, self.chunk):
                out.append((s, min(self.chunk, self.seed + self.runs - s), correct))
        return out


def parse(table: Any, where: str) -> ProcedureSpec:
    """The `[procedure]` table of a spec, checked (SpecError names the key)."""

    def fail(msg: str) -> SpecError:
        return SpecError(f"{where}: [procedure] {msg}")

    if not isinstance(table, dict):
        raise fail("must be a table")
    unknown = sorted(set(table) - set(KEYS))
    if unknown:
        raise fail(f"unknown key(s) {unknown}; known: {list(KEYS)}")

    def integer(key: str, default: int, least: int) -> int:
        v = table.get(key, default)
        if not isinstance(v, int) or isinstance(v, bool) or v < least:
            raise fail(f"{key} must be an integer >= {least}, got {v!r}")
        return v

    runs = integer("runs", 100, 1)
    seed = integer("seed", 1, 0)
    chunk = integer("chunk", 10, 1)
    compare = table.get("compare", False)
    if not isinstance(compare, bool):
        raise fail(f"compare must be true or false, got {compare!r}")
    slice_mm = table.get("slice_mm", 1.25)
    if not isinstance(slice_mm, (int, float)) or not 0.5 <= slice_mm <= 10:
        raise fail(f"slice_mm must be in [0.5, 10], got {slice_mm!r}")
    binary = table.get("binary") or os.environ.get("CTBOT_BIN") or shutil.which("ctbot")
    if not binary or not Path(binary).is_file():
        raise fail(
            f"the ctbot binary {binary!r} was not found: set binary, $CTBOT_BIN or put ctbot on PATH"
        )
    return ProcedureSpec(runs, seed, chunk, compare, float(slice_mm), str(binary))


def run_chunk(binary: str, seed: int, runs: int, correct: bool, slice_mm: float) -> list[dict]:
    """One task: `runs` procedures from `seed` by the host binary; their records."""
    with tempfile.TemporaryDirectory(prefix="ctbot-proc-") as d:
        args = [binary, "procedure", "--runs", str(runs), "--seed", str(seed), "--quiet",
                "--slice-mm", str(slice_mm), "--report", d]
        if not correct:
            args.append("--no-correction")
        r = subprocess.run(args, capture_output=True, text=True)
        if r.returncode != 0:
            raise RuntimeError(f"seeds {seed}..{seed + runs - 1}: {r.stderr.strip()[-2000:]}")
        name = "procedure.json" if runs == 1 else "runs.json"
        data = json.loads((Path(d) / name).read_text())
        return [data] if runs == 1 else data["runs"]


def _rank(v: list[float], q: float) -> float:
    """Nearest-rank quantile, as `ctbot procedure` computes it."""
    s = sorted(v)
    return s[min(max(math.ceil(q * len(s)), 1), len(s)) - 1]


def summary(runs: list[dict]) -> dict:
    """The summary `ctbot procedure --runs` writes beside its runs."""

    def stat(key: str) -> dict:
        v = [r[key] for r in runs]
        return {"median": _rank(v, 0.5), "p90": _rank(v, 0.9)}

    scans = [float(r["check_scans"]) for r in runs]
    return {
        "tip_to_target_mm": stat("tip_to_target_mm"),
        "check_scans": {"median": _rank(scans, 0.5), "mean": sum(scans) / len(scans)},
        "effective_dose_msv": stat("effective_dose_msv"),
        "duration_s": stat("duration_s"),
        "within_2_7_mm": sum(r["tip_to_target_mm"] <= 2.7 for r in runs) / len(runs),
        "not_converged": sum(not r.get("converged", True) for r in runs),
    }


def run(
    spec: ProcedureSpec,
    out: Path,
    ray: Optional[str] = None,
    workers: Optional[int] = None,
    progress: bool = True,
) -> dict:
    """Runs the batch and writes `out/runs.json`; returns what it wrote."""
    out.mkdir(parents=True, exist_ok=True)
    tasks = spec.chunks()
    results: dict[tuple[int, bool], list[dict]] = {}
    if ray:
        from .executors import ray_session
        import ray as ray_mod

        owned = ray_session(ray)
        try:
            task = ray_mod.remote(run_chunk).options(num_cpus=1, max_retries=0)
            refs = {task.remote(spec.binary, s, n, c, spec.slice_mm): (s, c) for s, n, c in tasks}
            for i, ref in enumerate(refs):
                results[refs[ref]] = ray_mod.get(ref)
                if progress:
                    print(f"procedure chunks: {i + 1}/{len(tasks)}", flush=True)
        finally:
            if owned:
                ray_mod.shutdown()
    else:
        n = workers or max(1, (os.cpu_count() or 1) // 2)
        with ProcessPoolExecutor(max_workers=n) as pool:
            futs = {pool.submit(run_chunk, spec.binary, s, k, c, spec.slice_mm): (s, c) for s, k, c in tasks}
            for i, f in enumerate(as_completed(futs)):
                results[futs[f]] = f.result()
                if progress:
                    print(f"procedure chunks: {i + 1}/{len(tasks)}", flush=True)
    doc: dict[str, Any] = {}
    for correct in [True, False] if spec.compare else [True]:
        runs = [r for s, _, c in tasks if c == correct for r in results[(s, c)]]
        suffix = "" if correct or not spec.compare else "_without_correction"
        doc["runs" + suffix] = runs
        doc["summary" + suffix] = summary(runs)
    (out / "runs.json").write_text(json.dumps(doc, indent=2) + "\n")
    return doc
