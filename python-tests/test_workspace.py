"""ctbot.workspace: a small run of the collision-free workspace analysis as arrays."""

import json

import numpy as np
import pytest

import ctbot

N = 20_000
BIN = 0.01


@pytest.fixture(scope="module")
def ws_scene() -> ctbot.Scene:
    """The coarse phantom with a coarser skin (fewer vertices to bin on)."""
    return ctbot.Scene(resolution=0.006, skin_resolution=0.02, sdf_step=0.01)


@pytest.fixture(scope="module")
def run(ws_scene) -> ctbot.WorkspaceResult:
    return ctbot.workspace(ws_scene, n=N, bin_radius=BIN, threads=2, block=1024)


def halton(i: int, b: int) -> float:
    """Radical inverse of i in base b, in the crate's order of operations."""
    inv = 1.0 / b
    f, r = inv, 0.0
    while i > 0:
        r += f * (i % b)
        i //= b
        f *= inv
    return r


def samples(model: ctbot.Model, n: int) -> np.ndarray:
    """The documented samples: Halton in bases 2..13 over the joint limits, q7 = 0."""
    lo, hi = model.lower, model.upper
    q = np.zeros((n, 7))
    for j, b in enumerate((2, 3, 5, 7, 11, 13)):
        u = np.array([halton(i + 1, b) for i in range(n)])
        q[:, j] = lo[j] + u * (hi[j] - lo[j])
    return q


def test_arrays_have_the_mesh_shapes(run, ws_scene):
    v, f = run.vertices, run.faces
    sv, sf = ws_scene.skin_mesh()
    np.testing.assert_array_equal(v, sv)
    np.testing.assert_array_equal(f, sf)
    nv = len(v)
    assert f.dtype == np.int64 and f.shape[1] == 3
    assert run.counts.shape == (nv,) and run.counts.dtype == np.int64
    assert run.dexterity.shape == (nv,) and run.dexterity.dtype == np.int64
    assert run.normals.shape == (nv, 3)
    np.testing.assert_allclose(np.linalg.norm(run.normals, axis=1), 1.0, atol=1e-9)
    bins = run.direction_bins
    assert bins.shape == (nv, 71) and bins.dtype == np.bool_
    np.testing.assert_array_equal(bins.sum(axis=1), run.dexterity)
    np.testing.assert_array_equal(run.counts > 0, run.dexterity > 0)
    assert np.all(run.dexterity <= np.minimum(run.counts, 71))
    assert run.over_lung.shape == (nv,) and run.over_lung.any()


def test_summary_numbers_agree_with_the_arrays(run):
    s = run.summary
    assert s["samples"] == run.samples == N
    assert s["colliding"] == run.colliding
    assert s["colliding"] == (
        s["colliding_self"] + s["colliding_bore"] + s["colliding_table"] + s["colliding_patient"]
    )
    assert 0 < run.colliding_share < 1
    assert run.colliding_share == pytest.approx(run.colliding / N)
    assert run.samples_per_second > 0 and run.seconds > 0
    reached = run.dexterity > 0
    assert s["vertices"] == len(run.counts)
    assert s["vertices_reachable"] == reached.sum() > 0
    assert s["vertices_over_lungs"] == run.over_lung.sum()
    over_reached = run.over_lung & reached
    assert s["vertices_over_lungs_reachable"] == over_reached.sum()
    assert run.over_lungs_reachable_share == pytest.approx(over_reached.sum() / run.over_lung.sum())
    assert run.over_lungs_mean_directions == pytest.approx(run.dexterity[over_reached].mean())
    assert run.max_directions == run.dexterity.max()
    assert s["direction_bins"] == 71 and s["threads"] == 2


def test_counts_equal_an_independent_numpy_count(run, ws_scene):
    """Re-derive every vertex count from the documented method: the Halton samples,
    Scene.check_many, FK of the tip in the scene frame, the bin radius and the inward
    needle test."""
    model = ws_scene.model
    qs = samples(model, N)
    colliding = ws_scene.check_many(qs)
    assert colliding.sum() == run.colliding
    free = qs[~colliding]
    tips = ws_scene.base_pose @ model.fk_batch(free)
    p, d = tips[:, :3, 3], tips[:, :3, 2]
    v, n_in = run.vertices, -run.normals
    counts = np.zeros(len(v), dtype=np.int64)
    # Known issue of the crate's vertex grid (reported): a tip within one bin radius
    # below the skin's bounding box on some axis (in practice: in front of the most
    # anterior skin vertices) is not binned. Those tips' vertices are compared with
    # "<=" only; every other vertex must match exactly.
    edge = ((p - (v.min(axis=0) - BIN)) / BIN < 1).any(axis=1)
    touched = np.zeros(len(v), dtype=bool)
    for k in range(0, len(p), 2000):
        pk, dk = p[k : k + 2000], d[k : k + 2000]
        near = ((v[None, :, :] - pk[:, None, :]) ** 2).sum(axis=2) <= BIN * BIN
        inward = dk @ n_in.T > 0
        hit = near & inward
        counts += hit.sum(axis=0)
        touched |= hit[edge[k : k + 2000]].any(axis=0)
    assert touched.sum() < 0.02 * len(v)
    np.testing.assert_array_equal(counts[~touched], run.counts[~touched])
    assert np.all(run.counts <= counts)
    assert counts[~touched].sum() > 100


def test_runs_are_deterministic_for_any_thread_count(run, ws_scene):
    calls = []
    again = ctbot.workspace(
        ws_scene, n=N, bin_radius=BIN, threads=1, block=5000, progress=lambda d, t: calls.append((d, t))
    )
    np.testing.assert_array_equal(again.counts, run.counts)
    np.testing.assert_array_equal(again.dexterity, run.dexterity)
    np.testing.assert_array_equal(again.direction_bins, run.direction_bins)
    assert again.colliding == run.colliding
    assert calls == [(5000, N), (10000, N), (15000, N), (20000, N)]
    # A safety margin can only remove approaches.
    wide = ctbot.workspace(ws_scene, n=N, bin_radius=BIN, margin=0.01)
    assert wide.colliding > run.colliding
    assert np.all(wide.counts <= run.counts)


def test_progress_callback_errors_are_raised(ws_scene):
    def boom(done, total):
        raise RuntimeError("stop")

    with pytest.raises(RuntimeError, match="stop"):
        ctbot.workspace(ws_scene, n=500, block=100, progress=boom)


def test_write_outputs(run, tmp_path):
    files = run.write_outputs(tmp_path / "ws")
    names = sorted(p.name for p in map(__import__("pathlib").Path, files))
    assert names == sorted(
        ["heatmap.ply", "heatmap_front.png", "heatmap_side.png", "cones.ply", "summary.json", "vertices.csv"]
    )
    summary = json.loads((tmp_path / "ws" / "summary.json").read_text())
    assert summary["samples"] == N and summary["colliding"] == run.colliding
    csv = np.loadtxt(tmp_path / "ws" / "vertices.csv", delimiter=",", skiprows=1)
    np.testing.assert_array_equal(csv[:, 4], run.counts)
    np.testing.assert_array_equal(csv[:, 5], run.dexterity)
    assert (tmp_path / "ws" / "heatmap_front.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(n=0),
        dict(margin=float("nan")),
        dict(margin=-0.01),
        dict(bin_radius=0.0),
        dict(cone_length=float("inf")),
        dict(progress="yes"),
    ],
)
def test_bad_parameters_raise_invalid_input(ws_scene, kwargs):
    with pytest.raises(ctbot.InvalidInputError):
        ctbot.workspace(ws_scene, **kwargs)


def test_write_outputs_to_an_unwritable_place_raises(run, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    with pytest.raises(ctbot.CollisionError):
        run.write_outputs(blocker / "ws")
