"""The design space of a sweep: what a spec file says, validated, and its design points.

A spec is a TOML file (docs/SWEEPS.md)::

    [sweep]
    mode = "grid"                     # or "random" (then points and seed)
    [scene]
    config = "scene.toml"             # optional base scene; inline sections override it
    [workspace]
    n = 50000                         # ctbot.workspace settings of every point
    [parameters]
    "base.position[1]" = { min = -0.24, max = -0.16, steps = 5 }
    "robot.tube_length" = { values = [0.55, 0.60, 0.65] }
    patient = { values = ["mird", "bodies/small.stl"] }

A parameter key is a path into the scene configuration (the collision crate's sections
`bore`, `table`, `patient`, `robot`, `base`, `sdf`; `[i]` indexes an array), `patient`
(the body: "mird", "none" or a mesh file) or `workspace.n` / `.margin` / `.bin_radius` /
`.block`. Every key is checked against the resolved scene configuration, so a misspelt
key is an error before anything runs.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
import os
import re
import tempfile
import tomllib
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any, Iterator, Optional, Union

import numpy as np

from .. import CtbotError, Scene
from . import _toml

SCENE_SECTIONS = ("bore", "table", "patient", "robot", "base", "sdf")
#: ctbot.workspace settings a spec may set (and sweep), with their types.
WORKSPACE_KEYS: dict[str, type] = {"n": int, "margin": float, "bin_radius": float, "block": int}
#: The metrics of one design point (columns of the results, from the workspace summary)
#: with their types.
METRICS: dict[str, type] = {
    "over_lungs_reachable_share": float,
    "over_lungs_mean_directions": float,
    "max_directions": int,
    "reachable_share": float,
    "colliding_share": float,
    "colliding_self": int,
    "colliding_bore": int,
    "colliding_table": int,
    "colliding_patient": int,
    "free_near_skin": int,
    "samples": int,
    "vertices": int,
    "vertices_reachable": int,
    "vertices_over_lungs": int,
    "vertices_over_lungs_reachable": int,
}
MESH_PREFIX = "@mesh:"
_SWEEP_KEYS = ("mode", "points", "seed", "rank_by", "best", "best_outputs", "threads")
_TOP_KEYS = ("sweep", "scene", "workspace", "parameters")
_SEGMENT = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)((?:\[\d+\])*)$")
_MESH_SUFFIXES = (".stl", ".ply", ".obj")
# A closed 0.3 m box: the cheapest body that shows the resolved `[patient]` of a mesh.
_PROBE_BOX = (
    "v -0.15 -0.1 0\nv 0.15 -0.1 0\nv 0.15 0.1 0\nv -0.15 0.1 0\n"
    "v -0.15 -0.1 0.3\nv 0.15 -0.1 0.3\nv 0.15 0.1 0.3\nv -0.15 0.1 0.3\n"
    "f 1 3 2\nf 1 4 3\nf 5 6 7\nf 5 7 8\nf 1 2 6\nf 1 6 5\n"
    "f 2 3 7\nf 2 7 6\nf 3 4 8\nf 3 8 7\nf 4 1 5\nf 4 5 8\n"
)


class SpecError(CtbotError):
    """A sweep spec was refused: the message names the file and the offending key."""


Value = Union[bool, int, float, str]


@dataclass(frozen=True)
class Parameter:
    """One swept setting: its key, its parsed path and its levels or range."""

    key: str
    path: tuple[Union[str, int], ...]
    kind: type
    values: Optional[tuple[Value, ...]] = None
    low: Optional[float] = None
    high: Optional[float] = None
    steps: Optional[int] = None

    def grid(self) -> tuple[Value, ...]:
        """The levels of a grid sweep."""
        if self.values is not None:
            return self.values
        assert self.low is not None and self.high is not None and self.steps is not None
        levels = np.linspace(self.low, self.high, self.steps)
        if self.kind is int:
            return tuple(dict.fromkeys(int(round(x)) for x in levels))
        return tuple(round(float(x), 12) for x in levels)  # 0.34, not 0.33999999999999997

    def draw(self, rng: np.random.Generator) -> Value:
        """One value of a random sweep."""
        if self.values is not None:
            return self.values[int(rng.integers(len(self.values)))]
        assert self.low is not None and self.high is not None
        if self.kind is int:
            return int(rng.integers(int(self.low), int(self.high) + 1))
        return float(rng.uniform(self.low, self.high))


@dataclass(frozen=True)
class Point:
    """One design point: its place in the design, its parameter values and its id.

    `point_id` hashes everything that determines the result (the full scene
    configuration, mesh contents and workspace settings), so a rerun recognises it.
    """

    index: int
    values: dict[str, Value]
    point_id: str
    scene: dict = field(repr=False)
    workspace: dict = field(repr=False)


@dataclass
class Spec:
    """A validated sweep spec (see the module docstring and docs/SWEEPS.md)."""

    path: Optional[Path]
    mode: str
    points: int
    seed: int
    rank_by: str
    best: int
    best_outputs: int
    threads: int
    #: The base scene configuration, every non-patient key resolved by the Rust side.
    base_scene: dict
    #: ctbot.workspace settings shared by every point (before the swept ones).
    workspace: dict
    parameters: list[Parameter]
    #: Body meshes by content digest (shared with the workers).
    meshes: dict[str, bytes] = field(repr=False)
    #: Every key of `[patient]` per body kind, with a value of its type.
    patient_schemas: dict[str, dict] = field(repr=False)
    #: The mesh reference of each mesh body named by the `patient` parameter.
    bodies: dict[str, str] = field(default_factory=dict, repr=False)

    def design(self) -> list[Point]:
        """Every design point, in design order (grid: the last parameter varies fastest;
        random: `points` draws from a generator seeded with `seed`). Repeated points are
        listed once. Raises SpecError when a parameter does not apply to a point (e.g.
        `patient.organ_resolution` with a mesh body)."""
        if not self.parameters:
            combos: Iterator[tuple[Value, ...]] = iter([()])
        elif self.mode == "grid":
            combos = itertools.product(*(p.grid() for p in self.parameters))
        else:
            rng = np.random.default_rng(self.seed)
            combos = (tuple(p.draw(rng) for p in self.parameters) for _ in range(self.points))
        out: dict[str, Point] = {}
        for values in combos:
            point = self.point(len(out), dict(zip((p.key for p in self.parameters), values)))
            out.setdefault(point.point_id, point)
        return list(out.values())

    def _fail(self, msg: str) -> SpecError:
        return SpecError(f"{self.path or 'spec'}: {msg}")

    def point(self, index: int, values: dict[str, Value]) -> Point:
        """The design point with these parameter values (what a worker rebuilds from the
        shared spec and a task's values)."""
        scene = copy.deepcopy(self.base_scene)
        workspace = dict(self.workspace)
        if "patient" in values:
            scene["patient"] = self.body(str(values["patient"]))
        for p in self.parameters:
            if p.key == "patient":
                continue
            if p.path[0] == "workspace":
                workspace[str(p.path[1])] = values[p.key]
            else:
                _assign(scene, p.path, values[p.key], p.key, self._schema_of(scene), self._fail)
        blob = json.dumps({"scene": scene, "workspace": workspace}, sort_keys=True)
        point_id = hashlib.sha256(blob.encode()).hexdigest()[:16]
        return Point(index, values, point_id, scene, workspace)

    def _schema_of(self, scene: dict) -> dict:
        return {**scene, "patient": self.patient_schemas[scene["patient"]["kind"]]}

    def body(self, body: str) -> dict:
        """The `[patient]` section of a body: "mird" (with the base scene's phantom
        settings), "none" or a mesh file (relative to the spec; its contents join
        `meshes`, its options are the defaults)."""
        if body == self.base_scene["patient"]["kind"] and body != "mesh":
            return copy.deepcopy(self.base_scene["patient"])  # e.g. the base's resolution
        if body in ("mird", "none"):
            return {"kind": body}
        section = copy.deepcopy(self.patient_schemas["mesh"])
        if body not in self.bodies:  # read once, by the driver; workers find it here
            self.bodies[body] = _mesh_ref(Path(body), self.path, self.meshes, self._fail)
        section["path"] = self.bodies[body]
        return section


def load_spec(path: Union[str, os.PathLike]) -> Spec:
    """Reads and validates a spec file; raises SpecError naming the problem."""
    p = Path(path)
    return parse_spec(_read_toml(p, lambda m: SpecError(f"{p}: {m}")), p)


def _read_toml(path: Path, fail) -> dict:
    try:
        return tomllib.loads(path.read_text())
    except OSError as e:
        raise fail(f"cannot read: {e.strerror}") from None
    except tomllib.TOMLDecodeError as e:
        raise fail(str(e)) from None


def parse_spec(doc: dict, path: Union[str, os.PathLike, None] = None) -> Spec:
    """Validates a spec given as a dict (the parsed TOML); relative paths are relative to
    the directory of `path` (the spec file's name; default: the working directory)."""
    path = Path(path) if path is not None else None
    where = str(path) if path else "spec"

    def fail(msg: str) -> SpecError:
        return SpecError(f"{where}: {msg}")

    _known(doc, _TOP_KEYS, "top-level table", fail)
    sweep = _table(doc, "sweep", fail)
    _known(sweep, _SWEEP_KEYS, "key in [sweep]", fail)
    mode = sweep.get("mode", "grid")
    if mode not in ("grid", "random"):
        raise fail(f"sweep.mode must be 'grid' or 'random', got {mode!r}")
    if mode == "grid" and "points" in sweep:
        raise fail("sweep.points applies to mode = 'random' (a grid has every combination)")
    points = _int(sweep, "points", 0 if mode == "grid" else None, 1, fail, "sweep")
    seed = _int(sweep, "seed", 0, 0, fail, "sweep")
    rank_by = sweep.get("rank_by", "over_lungs_reachable_share")
    if rank_by not in METRICS:
        raise fail(
            f"sweep.rank_by: unknown metric {rank_by!r} (expected one of {', '.join(METRICS)})"
        )
    best = _int(sweep, "best", 5, 1, fail, "sweep")
    best_outputs = _int(sweep, "best_outputs", 1, 0, fail, "sweep")
    threads = _int(sweep, "threads", 1, 1, fail, "sweep")

    ws = _table(doc, "workspace", fail)
    _known(ws, tuple(WORKSPACE_KEYS), "key in [workspace]", fail)
    workspace = {k: _typed(v, WORKSPACE_KEYS[k], f"workspace.{k}", fail) for k, v in ws.items()}

    meshes: dict[str, bytes] = {}
    schemas = _patient_schemas()
    base = _base_scene(_table(doc, "scene", fail), path, meshes, schemas, fail)
    spec = Spec(
        path,
        mode,
        points,
        seed,
        rank_by,
        best,
        best_outputs,
        threads,
        base,
        workspace,
        [],
        meshes,
        schemas,
    )
    for key, decl in _table(doc, "parameters", fail).items():
        spec.parameters.append(_parameter(key, decl, spec, fail))
    if mode == "random" and not spec.parameters:
        raise fail("mode = 'random' needs at least one parameter")
    spec.design()  # every key resolves for every point
    return spec


def _parameter(key: str, decl: Any, spec: Spec, fail) -> Parameter:
    """Parses one `[parameters]` entry: its path, its type (from the resolved scene
    configuration) and its levels or range."""
    if not isinstance(decl, dict):
        raise fail(
            f"parameters.{key} must be a table: {{ values = [...] }} "
            "or {{ min = .., max = .., steps = .. }}"
        )
    _known(decl, ("values", "min", "max", "steps"), f"key in parameters.{key}", fail)
    path = _parse_path(key, fail)
    if path == ("patient",):
        kind: type = str
    elif path[0] == "workspace":
        if len(path) != 2 or path[1] not in WORKSPACE_KEYS:
            known = ", ".join("workspace." + k for k in WORKSPACE_KEYS)
            raise fail(f"unknown parameter `{key}` (workspace settings: {known})")
        kind = WORKSPACE_KEYS[str(path[1])]
    elif path[0] in SCENE_SECTIONS:
        if path[:2] in (("patient", "kind"), ("patient", "path")):
            raise fail(
                f"parameter `{key}`: sweep the body with `patient` "
                "(values 'mird', 'none' or mesh files)"
            )
        if path[0] == "patient":
            schemas = [s for s in spec.patient_schemas.values() if _lookup(s, path[1:]) is not None]
            leaf = _lookup(schemas[0], path[1:]) if schemas else None
        else:
            leaf = _lookup(spec.base_scene, path)
        if leaf is None:
            raise fail(f"unknown parameter `{key}`: the scene configuration has no such key")
        if isinstance(leaf, (dict, list)):
            if isinstance(leaf, dict):
                raise fail(f"parameter `{key}` is a table; name one of its keys: {', '.join(leaf)}")
            raise fail(f"parameter `{key}` is a list; name one of its elements, e.g. {key}[0]")
        kind = type(leaf)
    else:
        sections = ", ".join(SCENE_SECTIONS)
        raise fail(
            f"unknown parameter `{key}` (a key is `patient` or starts with one of {sections}, "
            "workspace)"
        )
    if "values" in decl:
        if len(decl) != 1:
            raise fail(f"parameters.{key}: give either values or min/max, not both")
        vals = decl["values"]
        if not isinstance(vals, list) or not vals:
            raise fail(f"parameters.{key}.values must be a non-empty list")
        levels = tuple(_typed(v, kind, f"parameters.{key}", fail) for v in vals)
        if path == ("patient",):
            for b in levels:
                spec.body(str(b))
        return Parameter(key, path, kind, values=levels)
    if kind not in (int, float):
        raise fail(f"parameters.{key}: a {kind.__name__} setting takes values = [...], not a range")
    if "min" not in decl or "max" not in decl:
        raise fail(f"parameters.{key}: a range needs both min and max")
    low = float(_typed(decl["min"], float, f"parameters.{key}.min", fail))
    high = float(_typed(decl["max"], float, f"parameters.{key}.max", fail))
    if not low < high:
        raise fail(f"parameters.{key}: min ({low}) must be below max ({high})")
    if kind is int and not (float(low).is_integer() and float(high).is_integer()):
        raise fail(f"parameters.{key}: an integer setting needs integer min and max")
    steps = None
    if spec.mode == "grid":
        steps = _int(decl, "steps", None, 2, fail, f"parameters.{key}")
    elif "steps" in decl:
        raise fail(
            f"parameters.{key}.steps applies to mode = 'grid' (random draws from [min, max])"
        )
    return Parameter(key, path, kind, low=float(low), high=float(high), steps=steps)


def _parse_path(key: str, fail) -> tuple[Union[str, int], ...]:
    path: list[Union[str, int]] = []
    for seg in key.split("."):
        m = _SEGMENT.match(seg)
        if not m:
            raise fail(
                f"parameter `{key}`: bad key syntax at `{seg}` (expected name, name[i], a.b[i].c)"
            )
        path.append(m.group(1))
        path.extend(int(i) for i in re.findall(r"\[(\d+)\]", m.group(2)))
    return tuple(path)


def _lookup(doc: Any, path: tuple) -> Any:
    for seg in path:
        if isinstance(seg, int):
            if not isinstance(doc, list) or seg >= len(doc):
                return None
        elif not isinstance(doc, dict) or seg not in doc:
            return None
        doc = doc[seg]
    return doc


def _assign(doc: dict, path: tuple, value: Any, key: str, schema: dict, fail) -> None:
    """Sets `doc[path] = value` where `schema` (a document with every key) has the path;
    missing tables and arrays are copied from the schema."""
    node, sch = doc, schema
    for seg in path[:-1]:
        sch = _lookup(sch, (seg,))
        if sch is None:
            break
        if isinstance(seg, str) and seg not in node:
            node[seg] = copy.deepcopy(sch)
        node = node[seg]
    leaf = _lookup(sch, path[-1:]) if sch is not None else None
    if isinstance(leaf, list) and isinstance(value, list) and len(value) == len(leaf):
        node[path[-1]] = [_typed(v, type(x), key, fail) for v, x in zip(value, leaf)]
        return
    if leaf is None or isinstance(leaf, (dict, list)):
        # The whole scene's schema (a point's parameter) or a [patient] schema (the base).
        section = schema["patient"] if path[0] == "patient" and "patient" in schema else schema
        kind = section.get("kind")
        extra = f" for patient kind '{kind}'" if kind else ""
        raise fail(f"`{key}` does not apply{extra}: the scene configuration has no such key")
    node[path[-1]] = _typed(value, type(leaf), key, fail)


def _known(d: dict, allowed: tuple[str, ...], what: str, fail) -> None:
    for k in d:
        if k not in allowed:
            raise fail(f"unknown {what} `{k}` (expected one of {', '.join(allowed)})")


def _table(doc: dict, key: str, fail) -> dict:
    t = doc.get(key, {})
    if not isinstance(t, dict):
        raise fail(f"`{key}` must be a table")
    return t


def _int(d: dict, key: str, default: Optional[int], least: int, fail, section: str) -> int:
    if key not in d:
        if default is None:
            raise fail(f"{section}.{key} is required")
        return default
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, int) or v < least:
        raise fail(f"{section}.{key} must be an integer >= {least}, got {v!r}")
    return v


def _typed(v: Any, kind: type, key: str, fail) -> Value:
    """`v` as a value of the setting's type (an int is fine for a float setting)."""
    if kind is float and isinstance(v, (int, float)) and not isinstance(v, bool):
        if not math.isfinite(v):
            raise fail(f"{key}: {v!r} is not a finite number")
        return float(v)
    if kind is int and isinstance(v, int) and not isinstance(v, bool):
        return v
    if kind is int and isinstance(v, float) and v.is_integer():
        return int(v)
    if kind in (bool, str) and isinstance(v, kind):
        return v
    raise fail(f"{key}: expected {kind.__name__}, got {v!r}")


def _mesh_ref(p: Path, base: Optional[Path], meshes: dict[str, bytes], fail) -> str:
    """Reads a body mesh (relative to `base`'s directory) into `meshes` and returns the
    content-addressed reference that stands for its path in the shared configuration."""
    full = p if p.is_absolute() or base is None else base.parent / p
    if full.suffix.lower() not in _MESH_SUFFIXES:
        raise fail(f"patient {str(p)!r}: expected 'mird', 'none' or a .stl/.ply/.obj mesh file")
    try:
        data = full.read_bytes()
    except OSError as e:
        raise fail(f"patient mesh {full}: {e.strerror}") from None
    digest = hashlib.sha256(data).hexdigest()[:20]
    meshes[digest] = data
    return f"{MESH_PREFIX}{digest}{full.suffix.lower()}"


def _base_scene(scene: dict, path: Optional[Path], meshes: dict, schemas: dict, fail) -> dict:
    """The base scene: `[scene] config` (relative to the spec), then the inline sections,
    then every non-patient default filled in by the Rust side."""
    _known(scene, ("config", *SCENE_SECTIONS), "key in [scene]", fail)
    sections: list[tuple[dict, Optional[Path]]] = []
    if "config" in scene:
        cfg = Path(scene["config"])
        if not cfg.is_absolute() and path is not None:
            cfg = path.parent / cfg
        file_doc = _read_toml(cfg, lambda m: fail(f"scene.config {cfg}: {m}"))
        file_doc = file_doc.get("scene", file_doc)
        file_doc.pop("workspace", None)
        _known(file_doc, SCENE_SECTIONS, f"section of {cfg}", fail)
        sections.append((file_doc, cfg))
    sections.append(({k: v for k, v in scene.items() if k != "config"}, path))
    base: dict = {}
    patient: dict = {"kind": "mird"}
    for doc, origin in sections:
        for name, body in doc.items():
            if not isinstance(body, dict):
                raise fail(f"scene.{name} must be a table")
            if name == "patient":
                body = copy.deepcopy(body)
                if body.get("kind", patient["kind"]) != patient["kind"]:
                    patient = {}
                if body.get("kind", patient.get("kind")) == "mesh" and "path" in body:
                    body["path"] = _mesh_ref(Path(body["path"]), origin, meshes, fail)
                patient.update(body)
            else:
                _merge(base.setdefault(name, {}), body)
    kind = patient.get("kind")
    if kind not in schemas:
        raise fail(f"scene.patient.kind must be 'mird', 'mesh' or 'none', got {kind!r}")
    if kind == "mesh" and "path" not in patient:
        raise fail("scene.patient: kind = 'mesh' needs a path")
    base["patient"] = {"kind": "none"}
    try:
        resolved = tomllib.loads(build_scene(base).config_toml())
    except CtbotError as e:
        raise fail(f"[scene]: {e}") from None
    # A mesh starts from the full defaults (its path is data); the phantom keeps only the
    # keys given, the Rust side fills the rest.
    section = copy.deepcopy(schemas["mesh"]) if kind == "mesh" else {"kind": kind}
    for k, v in patient.items():
        if k not in ("kind", "path"):
            _assign_tree(section, (k,), v, "scene.patient", schemas[kind], fail)
    if kind == "mesh":
        section["path"] = patient["path"]
    resolved["patient"] = section
    return resolved


def _assign_tree(doc: dict, path: tuple, value: Any, prefix: str, schema: dict, fail) -> None:
    """`_assign` for every leaf of a (possibly nested) table of settings."""
    if isinstance(value, dict):
        for k, v in value.items():
            _assign_tree(doc, (*path, k), v, prefix, schema, fail)
    else:
        _assign(doc, path, value, ".".join([prefix, *map(str, path)]), schema, fail)


def _merge(into: dict, other: dict) -> None:
    for k, v in other.items():
        if isinstance(v, dict) and isinstance(into.get(k), dict):
            _merge(into[k], v)
        else:
            into[k] = copy.deepcopy(v)


def build_scene(doc: dict, meshes: Optional[dict[str, str]] = None) -> Scene:
    """Builds the scene of a configuration dict; a mesh reference in `[patient] path` is
    replaced by its local file from `meshes` (digest -> path)."""
    doc = copy.deepcopy(doc)
    ref = doc.get("patient", {}).get("path")
    if isinstance(ref, str) and ref.startswith(MESH_PREFIX):
        digest = ref[len(MESH_PREFIX) :].split(".")[0]
        if meshes is None or digest not in meshes:
            raise SpecError(f"the body mesh {ref} was not shared with this worker")
        doc["patient"]["path"] = meshes[digest]
    with tempfile.TemporaryDirectory(prefix="ctbot-sweep-") as d:
        f = Path(d) / "scene.toml"
        f.write_text(_toml.dumps(doc))
        return Scene(config=f)


@lru_cache(maxsize=1)
def _patient_schemas() -> dict[str, dict]:
    """Every key of `[patient]` per body kind, read from the Rust side through two small
    probe scenes (a coarse phantom and a box mesh): the mesh values are its defaults; the
    phantom's are only types (its sections are left to the Rust defaults)."""
    coarse = {"sdf": {"step": 0.05}, "bore": {"enabled": False}, "table": {"enabled": False}}
    mird = {"kind": "mird", "organ_resolution": 0.05, "skin_resolution": 0.05}
    out = {"none": {"kind": "none"}}
    out["mird"] = tomllib.loads(build_scene({**coarse, "patient": mird}).config_toml())["patient"]
    with tempfile.TemporaryDirectory(prefix="ctbot-sweep-") as d:
        box = Path(d) / "box.obj"
        box.write_text(_PROBE_BOX)
        mesh = {"kind": "mesh", "path": str(box)}
        out["mesh"] = tomllib.loads(build_scene({**coarse, "patient": mesh}).config_toml())[
            "patient"
        ]
    out["mesh"]["path"] = ""
    return out
