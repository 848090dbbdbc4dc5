"""The command line: `ctbot-sweep SPEC.toml [options]` and `ctbot-sweep bench [options]`
(also `python -m ctbot.sweep ...` and `ctbot sweep ...`)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Optional, Sequence

from .. import CtbotError

EPILOG = """\
Ray: --ray local starts Ray on this machine; --ray auto (or $RAY_ADDRESS) joins a running
cluster (ray start --head on one node, ray start --address HEAD:6379 on the others).
A rerun with the same spec and --out skips the recorded points. See docs/SWEEPS.md.
The benchmark of the executors: ctbot-sweep bench --help."""


def _run_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="ctbot-sweep",
        description="Design and placement sweep: one workspace analysis per design point of SPEC "
        "(or, for a spec with a [procedure] table, seeded batches of simulated procedures).",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("spec", type=Path, help="the sweep spec (TOML)")
    p.add_argument(
        "--out", type=Path, help="output directory (default: SPEC without .toml + '-sweep')"
    )
    where = p.add_mutually_exclusive_group()
    where.add_argument(
        "--ray",
        metavar="ADDRESS",
        help="run as Ray tasks: 'local', 'auto' or a cluster address (default: $RAY_ADDRESS)",
    )
    where.add_argument(
        "--local", action="store_true", help="local worker processes even when RAY_ADDRESS is set"
    )
    p.add_argument(
        "--workers", type=int, help="local worker processes (default: cores / sweep.threads)"
    )
    p.add_argument(
        "--retry-failed", action="store_true", help="rerun the points recorded as failed"
    )
    p.add_argument("--limit", type=int, help="run at most this many new points")
    p.add_argument("--dry-run", action="store_true", help="list the design points and exit")
    p.add_argument(
        "--no-report", action="store_true", help="skip the plots and the best points' outputs"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def _bench_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="ctbot-sweep bench",
        description="Throughput per core and overhead per task of the local and the Ray "
        "executor, side by side.",
    )
    p.add_argument(
        "--workers", type=int, default=None, help="processes / Ray CPUs (default: all cores)"
    )
    p.add_argument("--points", type=int, default=8, help="design points per executor (default 8)")
    p.add_argument(
        "--n", type=int, default=20_000, help="workspace samples per point (default 20000)"
    )
    p.add_argument(
        "--noop", type=int, default=200, help="empty tasks for the overhead (default 200)"
    )
    p.add_argument(
        "--ray", metavar="ADDRESS", default="local", help="Ray cluster (default: start one here)"
    )
    return p


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point; returns the exit status (0 done, 1 some points failed, 2 bad input)."""
    args = list(sys.argv[1:] if argv is None else argv)
    try:
        if args[:1] == ["bench"]:
            from .bench import bench

            a = _bench_parser().parse_args(args[1:])
            print(bench(workers=a.workers, points=a.points, n=a.n, noop=a.noop, ray=a.ray))
            return 0
        return _sweep(_run_parser().parse_args(args))
    except (CtbotError, RuntimeError, ValueError, OSError) as e:
        print(f"ctbot-sweep: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(
            "ctbot-sweep: interrupted; the finished points are saved, rerun to resume",
            file=sys.stderr,
        )
        return 130


def _procedures(a: argparse.Namespace, table: object) -> int:
    """A `[procedure]` spec: seeded `ctbot procedure` batches (ctbot.sweep.procedure)."""
    from . import ray_address
    from .procedure import parse, run

    spec = parse(table, str(a.spec))
    if a.dry_run:
        for s, n, c in spec.chunks():
            print(f"seeds {s}..{s + n - 1} {'with' if c else 'without'} correction")
        return 0
    out = a.out or a.spec.with_name(a.spec.stem + "-sweep")
    address = None if a.local else ray_address(a.ray)
    doc = run(spec, out, ray=address, workers=a.workers, progress=not a.quiet)
    for key in ("summary", "summary_without_correction"):
        if key in doc:
            t = doc[key]["tip_to_target_mm"]
            print(f"{key}: tip-to-target median {t['median']:.2f} mm, p90 {t['p90']:.2f} mm, "
                  f"check scans median {doc[key]['check_scans']['median']:.0f}")
    print(f"{spec.runs} seeds -> {out / 'runs.json'}")
    return 0


def _sweep(a: argparse.Namespace) -> int:
    import tomllib

    from . import load_spec, ray_address, report, run

    for name in ("workers", "limit"):
        if getattr(a, name) is not None and getattr(a, name) < 1:
            raise ValueError(f"--{name} must be at least 1")
    try:
        doc = tomllib.loads(a.spec.read_text())
    except tomllib.TOMLDecodeError:
        doc = {}  # load_spec reports it with its position
    if "procedure" in doc:
        others = sorted(set(doc) - {"procedure"})
        if others:
            raise ValueError(f"{a.spec}: a [procedure] spec has no other sections, found {others}")
        return _procedures(a, doc["procedure"])
    spec = load_spec(a.spec)
    design = spec.design()
    if a.dry_run:
        for p in design:
            print(p.index, p.point_id, " ".join(f"{k}={v}" for k, v in p.values.items()))
        print(f"{len(design)} design points")
        return 0
    out = a.out or a.spec.with_name(a.spec.stem + "-sweep")
    address = None if a.local else ray_address(a.ray)
    s = run(
        spec,
        out,
        ray=address,
        workers=a.workers,
        retry_failed=a.retry_failed,
        limit=a.limit,
        progress=not a.quiet,
    )
    print(
        f"{s.points} points: {s.skipped} already recorded, {s.ran} run ({s.mode}), "
        f"{s.failed} failed, {s.seconds:.1f} s -> {out / 'results'}"
    )
    if not a.no_report:
        files = report(spec, out)
        print(f"report: {len(files)} files in {out}")
    return 1 if s.failed else 0


if __name__ == "__main__":
    sys.exit(main())
