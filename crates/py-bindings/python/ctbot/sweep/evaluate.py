"""One design point, evaluated in a worker: its scene, its workspace analysis, its row.

Runs the same in a local worker process, a Ray task or the calling process. A worker
gets the spec once (a local process at its start, a Ray worker from the object store)
and each task only its index and parameter values; it keeps the last scenes it built
(points that differ only in workspace settings share one) and writes the spec's body
meshes to a private directory once.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import socket
import tempfile
import time
import traceback
from collections import OrderedDict
from multiprocessing.util import Finalize
from pathlib import Path
from typing import Any

from .. import Scene, workspace
from .spec import MESH_PREFIX, METRICS, Point, Spec, Value, build_scene

#: Columns that depend on the machine and the moment, not on the design point.
TIMING = ("scene_seconds", "workspace_seconds", "task_seconds", "task_cpu_seconds", "worker")
_SCENES: "OrderedDict[str, Scene]" = OrderedDict()
_SCENE_CACHE = 2
_MESH_DIR: dict[str, Path] = {}
_SHARED: dict[str, Any] = {}


def evaluate(spec: Spec, point: Point) -> dict[str, Any]:
    """The result row of one point: its id, index, status ("ok" or "error"), error
    (None or "Type: message"), the metrics of `spec.METRICS` and the timing columns.
    Never raises for a failing point: the error is in the row."""
    threads = spec.threads
    start, cpu = time.perf_counter(), time.process_time()
    row: dict[str, Any] = {
        "point_id": point.point_id,
        "index": point.index,
        "status": "ok",
        "error": None,
    }
    row.update(dict.fromkeys(METRICS))
    row["scene_seconds"] = row["workspace_seconds"] = None
    try:
        scene = _scene(point.scene, spec.meshes)
        row["scene_seconds"] = time.perf_counter() - start
        t = time.perf_counter()
        ws = workspace(scene, threads=threads, **point.workspace)
        row["workspace_seconds"] = time.perf_counter() - t
        row.update(metrics(ws.summary))
    except Exception as e:  # a failing point is data, not the end of the sweep
        row["status"] = "error"
        row["error"] = describe(e)
    row["task_seconds"] = time.perf_counter() - start
    row["task_cpu_seconds"] = time.process_time() - cpu
    row["worker"] = f"{socket.gethostname()}:{os.getpid()}"
    return row


def worker_env(threads: int) -> dict[str, str]:
    """Environment of a worker process: the thread pool of the scene build matches the
    threads a point may use (read when the process first runs parallel code)."""
    return {"RAYON_NUM_THREADS": str(threads)}


def init_worker(spec: Spec) -> None:
    """Initializer of a local worker process: keeps the spec for `local_task` (see
    `worker_env`)."""
    os.environ.update(worker_env(spec.threads))
    _SHARED["spec"] = spec


def local_task(index: int, values: dict[str, Value]) -> dict[str, Any]:
    """A point in a local worker process (the spec came with `init_worker`)."""
    spec = _SHARED["spec"]
    return evaluate(spec, spec.point(index, values))


def ray_task(shared: list, index: int, values: dict[str, Value]) -> dict[str, Any]:
    """A point as a Ray task: `shared` holds the ObjectRef of the spec, read from the
    object store once per worker process."""
    ref = shared[0]
    if _SHARED.get("ref") != ref.hex():
        import ray

        _SHARED["spec"], _SHARED["ref"] = ray.get(ref), ref.hex()
    spec = _SHARED["spec"]
    return evaluate(spec, spec.point(index, values))


def metrics(summary: dict) -> dict[str, Any]:
    """The metrics columns from a workspace summary (`reachable_share` is derived:
    reached skin vertices over all skin vertices)."""
    out = {k: summary[k] for k in METRICS if k in summary}
    v = summary["vertices"]
    out["reachable_share"] = summary["vertices_reachable"] / v if v else 0.0
    return out


def describe(e: BaseException) -> str:
    """`Type: message` of an exception (the last frame too when the message is empty)."""
    msg = str(e).strip()
    if not msg:
        msg = traceback.format_exception_only(type(e), e)[-1].strip()
    return f"{type(e).__name__}: {msg}"


def error_row(point: Point, e: BaseException) -> dict[str, Any]:
    """The row of a point whose worker failed outside `evaluate` (e.g. it died)."""
    row: dict[str, Any] = {
        "point_id": point.point_id,
        "index": point.index,
        "status": "error",
        "error": describe(e),
    }
    row.update(dict.fromkeys(METRICS))
    row.update(dict.fromkeys(TIMING))
    return row


def _scene(doc: dict, meshes: dict[str, bytes]) -> Scene:
    key = hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()
    if key in _SCENES:
        _SCENES.move_to_end(key)
        return _SCENES[key]
    ref = doc.get("patient", {}).get("path")
    local = {}
    if isinstance(ref, str) and ref.startswith(MESH_PREFIX):
        digest, _, suffix = ref[len(MESH_PREFIX) :].partition(".")
        local[digest] = str(mesh_file(digest, "." + suffix, meshes))
    scene = build_scene(doc, local)
    _SCENES[key] = scene
    while len(_SCENES) > _SCENE_CACHE:
        _SCENES.popitem(last=False)
    return scene


def mesh_file(digest: str, suffix: str, meshes: dict[str, bytes]) -> Path:
    """The local file of a shared body mesh, written once per process."""
    if digest not in meshes:
        raise KeyError(f"the body mesh {digest} was not shared with this worker")
    if "dir" not in _MESH_DIR:
        _MESH_DIR["dir"] = Path(tempfile.mkdtemp(prefix="ctbot-sweep-meshes-"))
        # Removed when the process ends (a multiprocessing finalizer also runs in
        # pool workers, which skip atexit).
        Finalize(None, shutil.rmtree, args=(_MESH_DIR["dir"], True), exitpriority=0)
    path = _MESH_DIR["dir"] / f"{digest}{suffix}"
    if not path.exists():
        tmp = path.with_suffix(".tmp")
        tmp.write_bytes(meshes[digest])
        os.replace(tmp, path)
    return path
