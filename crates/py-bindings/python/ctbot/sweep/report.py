"""What a sweep shows: coverage against each parameter, the best placements (PNG, CSV)
and the full workspace outputs (heat maps, cones) of the best points."""

from __future__ import annotations

import csv
import re
from pathlib import Path
from typing import Any

from .. import workspace
from . import _toml
from .evaluate import mesh_file
from .spec import MESH_PREFIX, Parameter, Spec, build_scene


def slug(key: str) -> str:
    """A file-name form of a parameter key: base.position[1] -> base.position_1."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", key).strip("_")


def write_report(table: Any, spec: Spec, out: Path, best_rows: list[dict]) -> list[Path]:
    """Writes coverage_<parameter>.png per parameter, best.png, placements.png and
    best.csv into `out` and returns their paths."""
    from matplotlib.figure import Figure

    ok = [r for r in table.to_pylist() if r["status"] == "ok"]
    files = []
    for p in spec.parameters:
        fig = Figure(figsize=(6.4, 6.0), layout="constrained")
        top, bottom = fig.subplots(2, 1, sharex=True)
        for ax, metric in ((top, spec.rank_by), (bottom, "colliding_share")):
            _coverage(ax, p, ok, metric)
        bottom.set_xlabel(p.key)
        fig.suptitle(f"{spec.rank_by} against {p.key} ({len(ok)} points)")
        path = out / f"coverage_{slug(p.key)}.png"
        fig.savefig(path, dpi=110)
        files.append(path)
    files.append(_best_png(best_rows, spec, out / "best.png"))
    files.append(_placements_png(ok, spec, best_rows, out / "placements.png"))
    files.append(_best_csv(best_rows, spec, out / "best.csv"))
    return files


def _coverage(ax: Any, p: Parameter, rows: list[dict], metric: str) -> None:
    """Every point's metric against the parameter, with the largest and the mean per level
    of a grid or value list."""
    xs = [r[p.key] for r in rows]
    ys = [r[metric] for r in rows]
    numeric = p.kind in (int, float)
    if not numeric:
        levels = list(p.values or ())
        pos = {v: i for i, v in enumerate(levels)}
        ax.set_xticks(range(len(levels)), [str(v) for v in levels], rotation=20)
        xs = [pos[x] for x in xs]
    ax.scatter(xs, ys, s=14, alpha=0.6, label="points")
    if p.values is not None or p.steps is not None:
        groups: dict[Any, list[float]] = {}
        for x, y in zip(xs, ys):
            groups.setdefault(x, []).append(y)
        lx = sorted(groups)
        ax.plot(lx, [max(groups[x]) for x in lx], "-o", ms=3, label="max per level")
        ax.plot(lx, [sum(groups[x]) / len(groups[x]) for x in lx], "--", label="mean per level")
    ax.set_ylabel(metric)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)


def _label(row: dict, spec: Spec) -> str:
    parts = []
    for p in spec.parameters:
        v = row[p.key]
        parts.append(f"{p.key}={v:.4g}" if isinstance(v, float) else f"{p.key}={v}")
    return ", ".join(parts) or row["point_id"]


def _best_png(rows: list[dict], spec: Spec, path: Path) -> Path:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8, 1.2 + 0.45 * max(1, len(rows))), layout="constrained")
    ax = fig.subplots()
    labels = [f"#{i + 1}  {_label(r, spec)}" for i, r in enumerate(rows)]
    ax.barh(range(len(rows)), [r[spec.rank_by] for r in rows])
    ax.set_yticks(range(len(rows)), labels, fontsize=7)
    ax.invert_yaxis()
    ax.set_xlabel(spec.rank_by)
    ax.set_title(f"best {len(rows)} design points")
    fig.savefig(path, dpi=110)
    return path


def _placements_png(rows: list[dict], spec: Spec, best_rows: list[dict], path: Path) -> Path:
    """Where each point puts the robot's base (the DH base origin), coloured by the rank
    metric, the best ones numbered: looking along the bore (x, y) with the bore circle
    and the table top, and from the side (z, y)."""
    from matplotlib.figure import Figure
    from matplotlib.patches import Circle, Rectangle

    by_id = {p.point_id: p for p in spec.design()}
    pos = [by_id[r["point_id"]].scene["base"]["position"] for r in rows]
    val = [r[spec.rank_by] for r in rows]
    base = spec.base_scene
    fig = Figure(figsize=(10, 4.8), layout="constrained")
    front, side = fig.subplots(1, 2)
    bore, table = base["bore"], base["table"]
    cx, cy = bore["axis_xy"]
    front.add_patch(Circle((cx, cy), bore["radius"], fill=False, color="0.4", label="bore"))
    w = table["half_width"]
    front.add_patch(
        Rectangle((-w, table["y_top"]), 2 * w, table["y_bottom"] - table["y_top"], color="0.8")
    )
    for ax, (i, j), label in ((front, (0, 1), "x (m)"), (side, (2, 1), "z (m)")):
        sc = ax.scatter([p[i] for p in pos], [p[j] for p in pos], c=val, cmap="viridis", s=24)
        ranks: dict[tuple[float, float], list[str]] = {}
        for rank, r in enumerate(best_rows, start=1):
            p = by_id[r["point_id"]].scene["base"]["position"]
            ranks.setdefault((p[i], p[j]), []).append(str(rank))
        for xy, names in ranks.items():  # best points at one place share a label
            ax.annotate(",".join(names), xy, textcoords="offset points", xytext=(4, 4))
        ax.set_xlabel(label)
        ax.set_ylabel("y (m, + posterior)")
        ax.invert_yaxis()  # anterior (the patient's front, y < 0) up
        ax.grid(alpha=0.3)
    front.set_aspect("equal")
    front.set_xlim(cx - 1.1 * bore["radius"], cx + 1.1 * bore["radius"])
    front.set_ylim(cy + 1.1 * bore["radius"], cy - 1.1 * bore["radius"])
    front.set_title("base positions, along the bore")
    side.set_title("from the side")
    fig.colorbar(sc, ax=side, label=spec.rank_by)
    fig.savefig(path, dpi=110)
    return path


def _best_csv(rows: list[dict], spec: Spec, path: Path) -> Path:
    cols = ["rank", "point_id", *(p.key for p in spec.parameters), spec.rank_by]
    cols += [
        c
        for c in ("over_lungs_mean_directions", "reachable_share", "colliding_share")
        if c not in cols
    ]
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for i, r in enumerate(rows):
            w.writerow([i + 1] + [r[c] for c in cols[1:]])
    return path


def write_best_outputs(spec: Spec, rows: list[dict], out: Path) -> list[Path]:
    """Reruns the workspace analysis of the first `spec.best_outputs` rows in this
    process (deterministic: the same metrics) and writes its outputs (heat map PLY and
    PNGs, cones, summary.json, vertices.csv) and the point's scene.toml into
    `out/best/<rank>/`."""
    by_id = {p.point_id: p for p in spec.design()}
    dirs = []
    for rank, row in enumerate(rows[: spec.best_outputs], start=1):
        point = by_id[row["point_id"]]
        d = out / "best" / str(rank)
        d.mkdir(parents=True, exist_ok=True)
        scene_doc = point.scene
        ref = scene_doc.get("patient", {}).get("path")
        if isinstance(ref, str) and ref.startswith(MESH_PREFIX):
            digest, _, suffix = ref[len(MESH_PREFIX) :].partition(".")
            body = d / f"body.{suffix}"
            body.write_bytes(mesh_file(digest, "." + suffix, spec.meshes).read_bytes())
            scene_doc = {
                **scene_doc,
                "patient": {**scene_doc["patient"], "path": str(body.resolve())},
            }
        (d / "scene.toml").write_text(_toml.dumps(scene_doc))
        ws = workspace(build_scene(scene_doc), **point.workspace)
        ws.write_outputs(d)
        dirs.append(d)
    return dirs
