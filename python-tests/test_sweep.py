"""ctbot.sweep: design spaces from TOML, local and Ray executors, resumable Parquet results."""

import copy
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import ray

import ctbot
from ctbot import sweep
from ctbot.sweep.evaluate import TIMING
from ctbot.sweep.spec import SpecError

# A closed 30 x 20 x 30 cm box, a user body mesh.
BOX_OBJ = (
    "v -0.15 -0.1 0.45\nv 0.15 -0.1 0.45\nv 0.15 0.1 0.45\nv -0.15 0.1 0.45\n"
    "v -0.15 -0.1 0.75\nv 0.15 -0.1 0.75\nv 0.15 0.1 0.75\nv -0.15 0.1 0.75\n"
    "f 1 3 2\nf 1 4 3\nf 5 6 7\nf 5 7 8\nf 1 2 6\nf 1 6 5\n"
    "f 2 3 7\nf 2 7 6\nf 3 4 8\nf 3 8 7\nf 4 1 5\nf 4 5 8\n"
)

COARSE = {
    "patient": {"kind": "mird", "organ_resolution": 0.006, "skin_resolution": 0.02},
    "sdf": {"step": 0.01},
}


def spec_doc(**parameters) -> dict:
    return {
        "sweep": {"best": 3, "best_outputs": 1},
        "scene": copy.deepcopy(COARSE),
        "workspace": {"n": 3000, "bin_radius": 0.01, "block": 512},
        "parameters": parameters,
    }


def write_spec(dir: Path, doc: dict, name: str = "spec.toml") -> Path:
    from ctbot.sweep import _toml

    path = dir / name
    path.write_text(_toml.dumps(doc))
    return path


def comparable(table) -> list[dict]:
    """The rows without the machine-dependent columns."""
    return [{k: v for k, v in r.items() if k not in TIMING} for r in table.to_pylist()]


@pytest.fixture(scope="module")
def body(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("bodies")
    (d / "box.obj").write_text(BOX_OBJ)
    return d


@pytest.fixture(scope="module")
def mixed_spec(body) -> sweep.Spec:
    """Two base heights x two bodies (the phantom and a user mesh) x two margins."""
    doc = spec_doc(
        **{
            "base.position[1]": {"min": -0.22, "max": -0.18, "steps": 2},
            "patient": {"values": ["mird", "box.obj"]},
            "workspace.margin": {"values": [0.0, 0.01]},
        }
    )
    return sweep.load_spec(write_spec(body, doc, "mixed.toml"))


@pytest.fixture(scope="module")
def local_run(mixed_spec, tmp_path_factory):
    out = tmp_path_factory.mktemp("local")
    summary = sweep.run(mixed_spec, out, workers=2, progress=False)
    return summary, sweep.load_results(out), out


@pytest.fixture(scope="module")
def ray_cluster():
    """A real Ray instance on this machine with two CPUs, for the module."""
    ray.init(
        num_cpus=2, include_dashboard=False, log_to_driver=False, object_store_memory=100 * 2**20
    )
    yield
    ray.shutdown()


def test_grid_design_order_and_types(mixed_spec):
    pts = mixed_spec.design()
    assert len(pts) == 8
    assert [p.index for p in pts] == list(range(8))
    assert len({p.point_id for p in pts}) == 8
    # The last parameter varies fastest.
    assert [p.values["workspace.margin"] for p in pts[:2]] == [0.0, 0.01]
    assert [p.values["patient"] for p in pts[:4]] == ["mird", "mird", "box.obj", "box.obj"]
    assert {p.values["base.position[1]"] for p in pts} == {-0.22, -0.18}
    p = pts[3]
    assert p.scene["base"]["position"][1] == -0.22
    assert p.scene["patient"]["kind"] == "mesh"
    assert p.scene["patient"]["path"].startswith("@mesh:")
    assert p.workspace == {"n": 3000, "bin_radius": 0.01, "block": 512, "margin": 0.01}
    # The phantom keeps the base scene's resolution.
    assert pts[0].scene["patient"] == COARSE["patient"]


def test_random_design_is_seeded_and_in_range(tmp_path):
    doc = spec_doc(
        **{
            "robot.tube_length": {"min": 0.5, "max": 0.7},
            "workspace.n": {"min": 1000, "max": 2000},
            "table.enabled": {"values": [True, False]},
        }
    )
    doc["sweep"].update(mode="random", points=12, seed=5)
    a = sweep.parse_spec(doc).design()
    assert [p.values for p in a] == [p.values for p in sweep.parse_spec(doc).design()]
    doc["sweep"]["seed"] = 6
    assert [p.values for p in a] != [p.values for p in sweep.parse_spec(doc).design()]
    assert len(a) == 12
    for p in a:
        assert 0.5 <= p.values["robot.tube_length"] <= 0.7
        assert p.scene["robot"]["tube_length"] == p.values["robot.tube_length"]
        assert isinstance(p.workspace["n"], int) and 1000 <= p.workspace["n"] <= 2000
        assert p.scene["table"]["enabled"] is p.values["table.enabled"]


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (
            {"parameters": {"robot.tube_lenght": {"values": [0.5]}}},
            "unknown parameter `robot.tube_lenght`",
        ),
        ({"parameters": {"gantry.radius": {"values": [0.5]}}}, "unknown parameter `gantry.radius`"),
        (
            {"parameters": {"workspace.threads": {"values": [1]}}},
            "unknown parameter `workspace.threads`",
        ),
        (
            {"parameters": {"bore.radius": {"min": 0.4, "max": 0.3, "steps": 3}}},
            "min (0.4) must be below max (0.3)",
        ),
        (
            {"parameters": {"bore.radius": {"min": 0.3, "max": 0.4}}},
            "parameters.bore.radius.steps is required",
        ),
        (
            {"parameters": {"bore.radius": {"min": 0.3, "max": 0.4, "steps": 1}}},
            "steps must be an integer >= 2",
        ),
        ({"parameters": {"bore.radius": {"values": []}}}, "values must be a non-empty list"),
        ({"parameters": {"bore.radius": {"values": ["wide"]}}}, "expected float, got 'wide'"),
        (
            {"parameters": {"bore.radius": {"min": 0.3, "max": float("inf"), "steps": 2}}},
            "is not a finite number",
        ),
        (
            {"parameters": {"table.enabled": {"min": 0, "max": 1, "steps": 2}}},
            "a bool setting takes values",
        ),
        (
            {"parameters": {"base.position": {"values": [0.1]}}},
            "is a list; name one of its elements",
        ),
        (
            {"parameters": {"base.position[3]": {"values": [0.1]}}},
            "unknown parameter `base.position[3]`",
        ),
        ({"parameters": {"patient.path": {"values": ["a.stl"]}}}, "sweep the body with `patient`"),
        ({"parameters": {"patient": {"values": ["missing.stl"]}}}, "missing.stl"),
        (
            {"parameters": {"patient": {"values": ["body.txt"]}}},
            "expected 'mird', 'none' or a .stl/.ply/.obj",
        ),
        (
            {"parameters": {"bore.radius": {"values": [0.3], "step": 2}}},
            "unknown key in parameters.bore.radius `step`",
        ),
        (
            {"sweep": {"mode": "random"}, "parameters": {"bore.radius": {"min": 0.3, "max": 0.4}}},
            "sweep.points is required",
        ),
        (
            {
                "sweep": {"mode": "random", "points": 3},
                "parameters": {"bore.radius": {"min": 0.3, "max": 0.4, "steps": 2}},
            },
            "steps applies to mode = 'grid'",
        ),
        ({"sweep": {"mode": "spiral"}}, "sweep.mode must be 'grid' or 'random'"),
        ({"sweep": {"rank_by": "happiness"}}, "unknown metric 'happiness'"),
        ({"sweep": {"threads": 0}}, "sweep.threads must be an integer >= 1"),
        ({"workspace": {"samples": 10}}, "unknown key in [workspace] `samples`"),
        ({"scene": {"gantry": {}}}, "unknown key in [scene] `gantry`"),
        ({"scene": {"bore": {"radius": "wide"}}}, "[scene]"),
        ({"sweeps": {}}, "unknown top-level table `sweeps`"),
    ],
)
def test_bad_specs_are_refused_with_the_key(change, message):
    doc = spec_doc(**{"bore.radius": {"values": [0.33]}})
    for k, v in change.items():
        doc[k] = v if k in ("parameters", "scene") else {**doc.get(k, {}), **v}
    with pytest.raises(SpecError) as e:
        sweep.parse_spec(doc)
    assert message in str(e.value)


def test_a_parameter_that_does_not_apply_to_a_body_is_refused(body):
    doc = spec_doc(
        **{
            "patient": {"values": ["mird", "box.obj"]},
            "patient.organ_resolution": {"values": [0.006]},
        }
    )
    with pytest.raises(
        SpecError, match="`patient.organ_resolution` does not apply for patient kind 'mesh'"
    ):
        sweep.parse_spec(doc, body / "spec.toml")


def test_base_scene_from_a_file_with_a_mesh_body(tmp_path):
    """`[scene] config` is relative to the spec, its mesh path to the scene file; inline
    sections override the file."""
    (tmp_path / "scenes").mkdir()
    (tmp_path / "scenes" / "box.obj").write_text(BOX_OBJ)
    (tmp_path / "scenes" / "lab.toml").write_text(
        '[bore]\nradius = 0.35\n[patient]\nkind = "mesh"\npath = "box.obj"\n'
        "[patient.options]\nscale = 1.1\n[table]\nenabled = false\n"
    )
    doc = spec_doc(**{"patient.options.scale": {"values": [0.9, 1.0]}})
    doc["scene"] = {"config": "scenes/lab.toml", "table": {"enabled": True}}
    spec = sweep.parse_spec(doc, tmp_path / "spec.toml")
    assert spec.base_scene["bore"]["radius"] == 0.35
    assert spec.base_scene["table"]["enabled"] is True
    assert spec.base_scene["patient"]["options"]["scale"] == 1.1
    assert spec.base_scene["patient"]["path"].startswith("@mesh:")
    assert list(spec.meshes.values()) == [BOX_OBJ.encode()]
    pts = spec.design()
    assert [p.scene["patient"]["options"]["scale"] for p in pts] == [0.9, 1.0]
    assert pts[0].scene["patient"]["options"]["units"] == "auto"
    from ctbot.sweep.evaluate import evaluate

    row = evaluate(spec, pts[1])
    assert row["status"] == "ok", row["error"]
    assert row["vertices"] > 0


def test_workers_need_no_copy_of_the_mesh_files(tmp_path):
    """The driver reads a body mesh once; the workers get its contents with the spec."""
    (tmp_path / "box.obj").write_text(BOX_OBJ)
    doc = spec_doc(**{"patient": {"values": ["box.obj"]}})
    spec = sweep.parse_spec(doc, tmp_path / "spec.toml")
    (tmp_path / "box.obj").unlink()
    s = sweep.run(spec, tmp_path / "out", workers=1, progress=False)
    assert (s.ran, s.failed) == (1, 0)
    row = sweep.load_results(tmp_path / "out").to_pylist()[0]
    assert row["status"] == "ok" and row["vertices"] > 0


def test_the_documented_example_spec_is_valid():
    spec = sweep.load_spec(Path(__file__).parents[1] / "docs" / "sweeps" / "placement.toml")
    assert len(spec.design()) == 45
    assert spec.workspace["n"] == 200_000


def test_spec_file_errors_name_the_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[sweep\nmode = 1\n")
    with pytest.raises(SpecError, match="bad.toml"):
        sweep.load_spec(bad)
    with pytest.raises(SpecError, match="cannot read"):
        sweep.load_spec(tmp_path / "absent.toml")


def test_local_run_records_every_point(local_run, mixed_spec):
    summary, table, _ = local_run
    assert (summary.points, summary.skipped, summary.ran, summary.failed) == (8, 0, 8, 0)
    assert table.num_rows == 8
    rows = table.to_pylist()
    assert [r["index"] for r in rows] == list(range(8))
    assert [r["point_id"] for r in rows] == [p.point_id for p in mixed_spec.design()]
    for r in rows:
        assert r["status"] == "ok" and r["error"] is None
        assert r["samples"] == 3000
        assert 0.0 <= r["colliding_share"] <= 1.0
        assert 0.0 <= r["over_lungs_reachable_share"] <= 1.0
        assert r["reachable_share"] == pytest.approx(r["vertices_reachable"] / r["vertices"])
    phantom = [r for r in rows if r["patient"] == "mird"]
    assert any(r["vertices_reachable"] > 0 for r in phantom)
    # A larger margin never frees a configuration.
    for a, b in zip(rows[::2], rows[1::2]):
        assert b["colliding_share"] >= a["colliding_share"]


def test_a_point_matches_a_direct_workspace_run(local_run, mixed_spec):
    """A row is the workspace analysis of the scene its point describes (here with two
    threads instead of the worker's one: the same numbers)."""
    from ctbot.sweep.evaluate import metrics
    from ctbot.sweep.spec import build_scene

    _, table, _ = local_run
    point = mixed_spec.design()[0]
    scene = build_scene(point.scene)
    np.testing.assert_allclose(scene.base_pose[:3, 3], [0.0, -0.22, 0.75])
    direct = ctbot.workspace(scene, threads=2, **point.workspace)
    row = table.to_pylist()[0]
    assert {k: row[k] for k in sweep.METRICS} == metrics(direct.summary)


def test_ray_gives_the_same_results(ray_cluster, local_run, mixed_spec, tmp_path):
    _, local_table, _ = local_run
    summary = sweep.run(mixed_spec, tmp_path, ray="local", progress=False)
    assert summary.mode == "ray" and summary.ran == 8 and summary.failed == 0
    remote = sweep.load_results(tmp_path)
    assert comparable(remote) == comparable(local_table)
    # The points ran in Ray's worker processes, not here.
    assert all(
        not r["worker"].endswith(f":{__import__('os').getpid()}") for r in remote.to_pylist()
    )


def test_rerun_skips_recorded_points(mixed_spec, tmp_path, local_run):
    first = sweep.run(mixed_spec, tmp_path, workers=2, limit=3, progress=False)
    assert (first.ran, first.skipped) == (3, 0)
    before = sweep.load_results(tmp_path).to_pylist()
    assert len(before) == 3
    calls = []
    second = sweep.run(mixed_spec, tmp_path, workers=2, progress=lambda d, t: calls.append((d, t)))
    assert (second.points, second.skipped, second.ran) == (8, 3, 5)
    assert calls[-1] == (5, 5)
    after = sweep.load_results(tmp_path).to_pylist()
    assert len(after) == 8
    # The recorded rows were kept as they were (same worker and timing: not rerun).
    by_id = {r["point_id"]: r for r in after}
    for r in before:
        assert by_id[r["point_id"]] == r
    assert comparable(sweep.load_results(tmp_path)) == comparable(local_run[1])
    third = sweep.run(mixed_spec, tmp_path, workers=2, progress=False)
    assert (third.skipped, third.ran) == (8, 0)


def test_unfinished_part_files_are_ignored(mixed_spec, tmp_path):
    sweep.run(mixed_spec, tmp_path, workers=1, limit=1, progress=False)
    results = tmp_path / "results"
    # What a crash in the middle of a flush leaves: a hidden temporary file.
    (results / ".part-99999999999999999999-1.parquet.tmp").write_bytes(b"PAR1 half written")
    assert sweep.load_results(tmp_path).num_rows == 1
    s = sweep.run(mixed_spec, tmp_path, workers=2, limit=1, progress=False)
    assert (s.skipped, s.ran) == (1, 1)
    assert sweep.load_results(tmp_path).num_rows == 2


def test_a_failing_point_is_recorded_and_the_sweep_goes_on(body, tmp_path):
    (body / "open.obj").write_text("v 0 0 0\nv 0.3 0 0\nv 0 0.3 0\nf 1 2 3\n")
    doc = spec_doc(
        **{
            "patient": {"values": ["mird", "open.obj"]},
            "workspace.bin_radius": {"values": [0.01, -1.0]},
        }
    )
    spec = sweep.load_spec(write_spec(body, doc, "failing.toml"))
    s = sweep.run(spec, tmp_path, workers=2, progress=False)
    assert (s.ran, s.failed) == (4, 3)
    rows = sweep.load_results(tmp_path).to_pylist()
    ok = [r for r in rows if r["status"] == "ok"]
    assert len(ok) == 1 and ok[0]["patient"] == "mird" and ok[0]["workspace.bin_radius"] == 0.01
    assert ok[0]["samples"] == 3000
    bad = {(r["patient"], r["workspace.bin_radius"]): r for r in rows if r["status"] == "error"}
    assert bad[("mird", -1.0)]["error"].startswith("InvalidInputError: bin_radius must be positive")
    assert bad[("open.obj", 0.01)]["error"].startswith("CollisionError:")
    assert bad[("open.obj", 0.01)]["samples"] is None
    # A rerun skips the failures too; retry_failed runs them again.
    assert sweep.run(spec, tmp_path, workers=2, progress=False).ran == 0
    again = sweep.run(spec, tmp_path, workers=2, retry_failed=True, progress=False)
    assert (again.skipped, again.ran, again.failed) == (1, 3, 3)
    assert sweep.load_results(tmp_path).num_rows == 4


def die_on_index_1(index, values):
    """A task whose worker process dies on design point 1 (as on a crash in native code)."""
    import os

    from ctbot.sweep.evaluate import local_task

    if index == 1:
        os._exit(3)
    return local_task(index, values)


def test_a_dying_worker_fails_only_its_point(mixed_spec):
    from ctbot.sweep.executors import run_local

    points = mixed_spec.design()[:4]
    rows = {r["index"]: r for r in run_local(mixed_spec, points, 2, task=die_on_index_1)}
    assert sorted(rows) == [0, 1, 2, 3]
    assert rows[1]["status"] == "error"
    assert rows[1]["error"].startswith("RuntimeError: the worker process died running this point")
    assert all(rows[i]["status"] == "ok" for i in (0, 2, 3))


def test_report_plots_and_best_points(local_run, mixed_spec):
    _, table, out = local_run
    files = sweep.report(mixed_spec, out)
    names = {f.name for f in files}
    for key in ("base.position_1", "patient", "workspace.margin"):
        assert f"coverage_{key}.png" in names
    assert {"best.png", "placements.png", "best.csv"} <= names
    for f in files:
        if f.suffix == ".png":
            assert f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    lines = (out / "best.csv").read_text().splitlines()
    assert lines[0].startswith(
        "rank,point_id,base.position[1],patient,workspace.margin,over_lungs_reachable_share"
    )
    shares = [float(line.split(",")[5]) for line in lines[1:]]
    assert len(shares) == 3 and shares == sorted(shares, reverse=True)
    assert shares[0] == max(r["over_lungs_reachable_share"] for r in table.to_pylist())
    # The best point's full workspace outputs, computed again here: the same numbers.
    import json

    best_id = lines[1].split(",")[1]
    row = next(r for r in table.to_pylist() if r["point_id"] == best_id)
    summary = json.loads((out / "best" / "1" / "summary.json").read_text())
    for k in ("colliding", "vertices_reachable", "over_lungs_reachable_share"):
        assert summary[k] == row.get(k, summary[k])
    assert summary["vertices_reachable"] == row["vertices_reachable"]
    assert (out / "best" / "1" / "heatmap_front.png").exists()
    assert (
        ctbot.Scene.from_toml(out / "best" / "1" / "scene.toml").base_pose[1, 3]
        == row["base.position[1]"]
    )


def test_cli_dry_run_and_errors(body, tmp_path):
    spec = write_spec(
        body, spec_doc(**{"bore.radius": {"min": 0.32, "max": 0.36, "steps": 3}}), "cli.toml"
    )

    def run(*a):
        return subprocess.run(
            [sys.executable, "-m", "ctbot.sweep", *a], capture_output=True, text=True
        )

    r = run(str(spec), "--dry-run")
    assert r.returncode == 0, r.stderr
    assert "bore.radius=0.34" in r.stdout and r.stdout.strip().endswith("3 design points")
    bad = write_spec(tmp_path, spec_doc(**{"bore.raduis": {"values": [0.3]}}), "bad.toml")
    r = run(str(bad))
    assert r.returncode == 2
    assert "error:" in r.stderr and "unknown parameter `bore.raduis`" in r.stderr
    r = run(str(spec), "--workers", "0")
    assert r.returncode == 2 and "--workers must be at least 1" in r.stderr


def test_ctbot_sweep_forwards_to_the_module(body):
    from test_sim_session import ctbot_binary

    spec = write_spec(
        body, spec_doc(**{"bore.radius": {"min": 0.32, "max": 0.36, "steps": 3}}), "fwd.toml"
    )
    env = dict(os.environ, CTBOT_PYTHON=sys.executable)
    r = subprocess.run(
        [str(ctbot_binary()), "sweep", str(spec), "--dry-run"],
        capture_output=True,
        text=True,
        env=env,
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().endswith("3 design points")
    r = subprocess.run(
        [str(ctbot_binary()), "sweep", str(spec), "--workers", "0"],
        capture_output=True,
        text=True,
        env=env,
    )
    assert r.returncode == 2 and "--workers must be at least 1" in r.stderr


def test_cli_runs_reports_and_resumes(body, tmp_path):
    doc = spec_doc(**{"workspace.bin_radius": {"values": [0.01, -1.0]}})
    doc["sweep"]["best_outputs"] = 0
    spec = write_spec(body, doc, "cli-run.toml")
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "ctbot.sweep", str(spec), "--out", str(out), "--workers", "1"]
    r = subprocess.run(cmd, capture_output=True, text=True)
    assert r.returncode == 1, r.stderr  # one point failed
    assert "2 points: 0 already recorded, 2 run (local), 1 failed" in r.stdout
    assert "sweep: 100%" in r.stderr  # the progress bar
    assert (out / "coverage_workspace.bin_radius.png").exists()
    assert (out / "best.csv").read_text().count("\n") == 2  # header + the successful point
    r = subprocess.run(cmd + ["--quiet", "--no-report"], capture_output=True, text=True)
    assert r.returncode == 0 and "2 already recorded, 0 run" in r.stdout
    assert r.stderr == ""


CRASH_AFTER_FIRST_ROW = """
import os, signal, sys
from ctbot import sweep

spec = sweep.load_spec(sys.argv[1])
# The driver and its workers die at once (SIGKILL: no cleanup) after the first result.
sweep.run(spec, sys.argv[2], workers=1, flush_rows=1,
          progress=lambda done, total: os.killpg(0, signal.SIGKILL))
"""


def test_a_killed_run_keeps_its_results_and_resumes(body, tmp_path):
    doc = spec_doc(**{"workspace.margin": {"values": [0.0, 0.005, 0.01, 0.02]}})
    spec_file = write_spec(body, doc, "crash.toml")
    out = tmp_path / "out"
    r = subprocess.run(
        [sys.executable, "-c", CRASH_AFTER_FIRST_ROW, str(spec_file), str(out)],
        start_new_session=True,
        capture_output=True,
    )
    assert r.returncode == -9
    before = sweep.load_results(out).to_pylist()
    assert len(before) == 1 and before[0]["status"] == "ok"
    s = sweep.run(sweep.load_spec(spec_file), out, workers=2, progress=False)
    assert (s.points, s.skipped, s.ran, s.failed) == (4, 1, 3, 0)
    after = sweep.load_results(out).to_pylist()
    assert len(after) == 4
    assert next(r for r in after if r["point_id"] == before[0]["point_id"]) == before[0]
    assert [p.name for p in (out / "results").iterdir()] == [sweep.ResultStore(out).parts()[0].name]


def test_ray_address_comes_from_the_flag_then_the_environment(monkeypatch):
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    assert sweep.ray_address() is None
    assert sweep.ray_address("auto") == "auto"
    monkeypatch.setenv("RAY_ADDRESS", "head:6379")
    assert sweep.ray_address() == "head:6379"
    assert sweep.ray_address("ray://other:10001") == "ray://other:10001"


def test_scene_toml_writer_round_trips():
    import math
    import tomllib

    from ctbot.sweep import _toml

    doc = {
        "robot": {
            "tube_length": 0.6,
            "needle_gauge": 18,
            "model": {"joints": [{"kind": "prismatic", "dh": {"a": 0.0, "d": -1e-06}}] * 2},
            "mixing": [[1.0, 0.0], [-0.35, 1e16]],
        },
        "patient": {"kind": "mesh", "path": 'C:\\bodies\\"ct" é.stl', "options": {"scale": 1.5}},
        "bore": {"enabled": False, "outer_radius": math.inf, "axis_xy": [0.0, -0.0]},
        "a key": {"x.y": 1},
    }
    assert tomllib.loads(_toml.dumps(doc)) == doc


def _closed_port() -> int:
    """A loopback port nothing listens on."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_ray_addresses_are_parsed_with_their_default_ports():
    from ctbot.sweep.connect import CLIENT_PORT, GCS_PORT, head_endpoint

    assert head_endpoint("local") is None and head_endpoint("auto") is None
    assert head_endpoint("head") == ("head", GCS_PORT)
    assert head_endpoint("head:7000") == ("head", 7000)
    assert head_endpoint("ray://head") == ("head", CLIENT_PORT)
    assert head_endpoint("[::1]:6380") == ("::1", 6380)
    for bad in ["head:notaport", "head:70000", "ray://", "head/path", ""]:
        with pytest.raises(ValueError, match="bad Ray address"):
            head_endpoint(bad)


def test_an_unreachable_ray_address_fails_at_once_with_the_address(body, monkeypatch):
    from ctbot.sweep.connect import check_reachable

    address = f"127.0.0.1:{_closed_port()}"
    with pytest.raises(RuntimeError, match=f"cannot reach the Ray cluster at {address}"):
        check_reachable(address)
    monkeypatch.setenv("CTBOT_RAY_CONNECT_TIMEOUT", "soon")
    with pytest.raises(ValueError, match="CTBOT_RAY_CONNECT_TIMEOUT"):
        check_reachable(address)
    monkeypatch.delenv("CTBOT_RAY_CONNECT_TIMEOUT")
    # The command line: exit status 2 and the error, instead of Ray's retries.
    spec = write_spec(body, spec_doc(**{"bore.radius": {"values": [0.33]}}), "unreachable.toml")
    r = subprocess.run(
        [sys.executable, "-m", "ctbot.sweep", str(spec), "--ray", address, "--no-report"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2, r.stderr
    assert f"error: cannot reach the Ray cluster at {address}" in r.stderr
    assert "Connection refused" in r.stderr
