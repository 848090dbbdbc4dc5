"""Design and placement sweeps: a design space from a TOML file, one workspace analysis
per design point, on local worker processes or a Ray cluster.

>>> from ctbot import sweep
>>> spec = sweep.load_spec("placement.toml")          # grid or random design, validated
>>> len(spec.design())                                 # the design points
>>> summary = sweep.run(spec, "placement-out")         # local processes; ray="auto" for Ray
>>> table = sweep.load_results("placement-out")        # pyarrow.Table, one row per point
>>> sweep.report(spec, "placement-out")                # PNG plots, best.csv, best/1/ heat maps

The same from the shell: ``python -m ctbot.sweep placement.toml --out placement-out``
(or ``ctbot-sweep``, ``ctbot sweep``). See docs/SWEEPS.md for the spec format, the
result columns and running on a multi-node Ray cluster.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Union

from .runner import RunSummary, best, ray_address, run
from .spec import METRICS, Parameter, Point, Spec, SpecError, load_spec, parse_spec
from .store import ResultStore

__all__ = [
    "METRICS",
    "Parameter",
    "Point",
    "ResultStore",
    "RunSummary",
    "Spec",
    "SpecError",
    "load_results",
    "load_spec",
    "parse_spec",
    "ray_address",
    "report",
    "run",
]


def load_results(out: Union[str, os.PathLike]):
    """The recorded rows of the sweep in `out` as a pyarrow.Table (latest row per
    point, design order), or None when nothing is recorded yet."""
    return ResultStore(out).read()


def report(spec: Spec, out: Union[str, os.PathLike], best_outputs: bool = True) -> list[Path]:
    """Writes the plots (coverage_<parameter>.png, best.png, placements.png), best.csv and, unless
    `best_outputs` is False, the workspace outputs of the `spec.best_outputs` best points
    (best/<rank>/) into `out`; returns the paths written."""
    from .report import write_best_outputs, write_report

    out = Path(out)
    table = load_results(out)
    if table is None:
        raise SpecError(f"{out}: no results recorded yet")
    top = best(table, spec)
    files = write_report(table, spec, out, top)
    if best_outputs:
        files += write_best_outputs(spec, top, out)
    return files
