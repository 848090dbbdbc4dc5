"""`ctbot procedure` and `ctbot locate-needle` from the command line: the report files and
their keys, the check scans kept as DICOM (read by pydicom), the needle found in them and
not in the planning scan, a procedure on a CT with a label map written by pynrrd, and
bad flags refused before any work."""

import json
import subprocess
import time
from pathlib import Path

import nrrd
import numpy as np
import pydicom
import pytest

import ctbot
from test_sim_session import REPO, ctbot_binary

KEYS = {"tip_to_target_mm", "check_scans", "dlp_mgy_cm", "effective_dose_msv", "duration_s", "checkpoints"}


def run(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(ctbot_binary()), *args], cwd=REPO, capture_output=True, text=True, timeout=900, check=check
    )


@pytest.fixture(scope="module")
def one_run(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("proc")
    r = run("procedure", "--seed", "3", "--keep-scans", "--report", str(d))
    assert "tip-to-target" in r.stdout, r.stdout + r.stderr
    return d


def test_one_procedure_writes_its_record(one_run):
    rec = json.loads((one_run / "procedure.json").read_text())
    assert KEYS <= set(rec)
    assert rec["check_scans"] >= 2 and len(rec["checkpoints"]) == rec["check_scans"]
    # Dose: the planning scan's DLP plus every check scan's, and the chest factor.
    planning = 6.0 * 157 * 0.25
    assert rec["dlp_mgy_cm"] == pytest.approx(planning + sum(c["scan"]["dlp_mgy_cm"] for c in rec["checkpoints"]))
    assert rec["effective_dose_msv"] == pytest.approx(rec["dlp_mgy_cm"] * 0.014)
    last = rec["checkpoints"][-1]
    assert last["confirmation"] and last["decision"]["action"] == "done"
    for c in rec["checkpoints"]:
        assert c["detection"]["found"]
        assert {"lateral_offset_mm", "angle_deg", "predicted_miss_mm", "remaining_mm"} <= set(c["deviation"])
        # The localisation against the simulator's truth.
        assert c["true_localisation_error_mm"] < 1.0
    assert rec["tip_to_target_mm"] < 2.7


def test_check_scans_are_dicom_and_locate_needle_finds_the_needle(one_run, tmp_path):
    rec = json.loads((one_run / "procedure.json").read_text())
    c = rec["checkpoints"][0]
    d = one_run / "scans" / "received" / c["scan"]["series_uid"]
    files = sorted(d.glob("*.dcm"))
    assert len(files) == c["scan"]["slices"]
    ds = pydicom.dcmread(files[0])
    assert ds.Modality == "CT" and ds.Rows == 512 and float(ds.SliceThickness) == 1.25
    out = tmp_path / "needle.json"
    run("locate-needle", "--ct", str(d), "--json", str(out))
    n = json.loads(out.read_text())
    assert {"found", "tip_lps_mm", "axis", "entry_lps_mm", "confidence", "elapsed_s"} <= set(n)
    assert n["found"] and abs(np.linalg.norm(n["axis"]) - 1.0) < 1e-9
    # The same tip as the procedure's own localisation (which had the plan as prior).
    np.testing.assert_allclose(n["tip_lps_mm"], c["detection"]["tip_lps_mm"], atol=1e-6)
    # The axis points from the entry toward the tip.
    v = np.subtract(n["tip_lps_mm"], n["entry_lps_mm"])
    assert np.dot(v, n["axis"]) > 0
    # The planning scan (bone, couch, no needle): nothing found.
    planning = one_run / "scans" / "received" / "1.2.826.0.1.3680043.10.1291.3.1"
    run("locate-needle", "--ct", str(planning), "--json", str(out))
    assert json.loads(out.read_text())["found"] is False


def test_runs_and_comparison(tmp_path):
    run("procedure", "--runs", "3", "--compare", "--quiet", "--report", str(tmp_path))
    r = json.loads((tmp_path / "runs.json").read_text())
    for key in ("", "_without_correction"):
        runs = r["runs" + key]
        assert len(runs) == 3 and all(KEYS <= set(x) for x in runs)
        s = r["summary" + key]
        tt = sorted(x["tip_to_target_mm"] for x in runs)
        assert s["tip_to_target_mm"]["median"] == pytest.approx(tt[1])
        assert s["tip_to_target_mm"]["p90"] == pytest.approx(tt[2])
        assert s["check_scans"]["median"] >= 2
    # Without correction nothing is re-aimed or re-inserted.
    assert all(x["reinsertions"] == 0 and x["adjustments"] == 0 for x in r["runs_without_correction"])
    assert all(c["decision"]["action"] in ("observe", "done") for x in r["runs_without_correction"] for c in x["checkpoints"])
    # The same seeds give the same runs.
    run("procedure", "--runs", "1", "--seed", "2", "--quiet", "--report", str(tmp_path / "again"))
    again = json.loads((tmp_path / "again" / "procedure.json").read_text())
    assert again["tip_to_target_mm"] == pytest.approx(r["runs"][1]["tip_to_target_mm"], abs=1e-9)


def test_procedure_on_a_ct_with_a_target_label(tmp_path):
    ctbot.write_synthetic_ct(tmp_path, spacing_mm=2.5)
    data, header = nrrd.read(str(tmp_path / "ct.nrrd"))
    origin = np.asarray(header["space origin"])
    dirs = np.asarray(header["space directions"])
    ijk = np.stack(np.meshgrid(*[np.arange(n) for n in data.shape], indexing="ij"), -1)
    lps = origin + ijk @ dirs
    labels = (np.linalg.norm(lps - [-85.0, -30.0, 570.0], axis=-1) <= 5.0).astype(np.uint8) * 2
    hdr = {k: header[k] for k in ("space", "space directions", "space origin")}
    nrrd.write(str(tmp_path / "labels.nrrd"), labels, hdr)
    r = run("procedure", "--ct", str(tmp_path / "ct.nrrd"), "--target-label", str(tmp_path / "labels.nrrd"),
            "--label", "2", "--quiet", "--report", str(tmp_path / "out"))
    rec = json.loads((tmp_path / "out" / "procedure.json").read_text())
    np.testing.assert_allclose(rec["planned_target_lps_mm"], [-85.0, -30.0, 570.0], atol=0.6)
    assert rec["checkpoints"][-1]["detection"]["found"], r.stderr


def test_bad_flags_are_refused(tmp_path):
    for args, msg in [
        (["procedure", "--runs", "0", "--report", str(tmp_path / "a")], "--runs"),
        (["procedure", "--target-label", "x.nrrd", "--report", str(tmp_path / "b")], "--ct"),
        (["procedure", "--slice-mm", "20", "--report", str(tmp_path / "c")], "--slice-mm"),
        (["locate-needle", "--ct", str(tmp_path / "missing.nrrd"), "--json", str(tmp_path / "n.json")], "missing"),
    ]:
        r = run(*args, check=False)
        assert r.returncode != 0 and msg in r.stderr, (args, r.stderr)
    assert not (tmp_path / "n.json").exists()


def test_replay_reproduces_the_detections_and_decisions(one_run, tmp_path):
    r = run("replay", str(one_run / "procedure.json"))
    assert "0 decision(s) and 0 depth(s) differing" in r.stdout
    # A record whose decision was changed is caught.
    rec = json.loads((one_run / "procedure.json").read_text())
    rec["checkpoints"][0]["decision"] = {"action": "observe"}
    bad = one_run / "tampered.json"
    bad.write_text(json.dumps(rec))
    r = run("replay", str(bad), check=False)
    assert r.returncode != 0 and "differs" in r.stderr
    # Without the scans beside it, the replay says what is missing.
    alone = tmp_path / "procedure.json"
    alone.write_text((one_run / "procedure.json").read_text())
    r = run("replay", str(alone), check=False)
    assert r.returncode != 0 and "--keep-scans" in r.stderr


def test_3d_slicer_sees_each_checkpoint(tmp_path):
    """pyigtl as 3D Slicer (`ctbot procedure --igtl`): the check scan as IMAGE, the needle as TRANSFORM, the path as
    POINT and the decision as STRING; the last ones match the record's confirmation."""
    import pyigtl
    from test_slicer_igtl import free_port, start_ctbot, wait_listening

    port = free_port()
    proc = start_ctbot("procedure", "--seed", "4", "--igtl", f"127.0.0.1:{port}", "--wait", "120",
                       "--quiet", "--report", str(tmp_path))
    wait_listening(proc, port)
    client = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=port)
    got = {}
    try:
        while "done" not in getattr(got.get("Decision"), "string", ""):
            for m in client.get_latest_messages():
                got[m.device_name] = m
            assert proc.poll() is None, proc.communicate()[1][-2000:]
            time.sleep(0.05)
    finally:
        client.stop()
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    rec = json.loads((tmp_path / "procedure.json").read_text())
    last = rec["checkpoints"][-1]
    needle = got["Needle"].matrix
    np.testing.assert_allclose(needle[:3, 3], last["detection"]["tip_lps_mm"], atol=1e-3)
    np.testing.assert_allclose(needle[:3, 2], last["detection"]["axis"], atol=1e-5)
    pts = dict(zip(got["Path"].names, np.asarray(got["Path"].positions)))
    np.testing.assert_allclose(pts["target"], last["target_lps_mm"], atol=1e-3)
    np.testing.assert_allclose(pts["tip"], last["detection"]["tip_lps_mm"], atol=1e-3)
    img = got["CheckScan"]
    assert img.image.shape == (last["scan"]["slices"], 512, 512)
    assert img.ijk_to_world_matrix[2, 3] == pytest.approx(last["scan"]["z_range_mm"][0], abs=1e-3)


def test_foxglove_sees_each_checkpoint(tmp_path):
    """A Foxglove WebSocket client (`ctbot procedure --live`): the scene (needle, plan,
    target, corrected path) as foxglove.SceneUpdate in the frame `ct` (LPS, m), and every
    checkpoint's record, equal to procedure.json's."""
    from test_foxglove_live import listen
    from test_slicer_igtl import free_port, start_ctbot, wait_listening

    port = free_port()
    proc = start_ctbot("procedure", "--seed", "6", "--live", f"127.0.0.1:{port}", "--wait", "120",
                       "--quiet", "--report", str(tmp_path))
    wait_listening(proc, port)
    channels, got = listen(port, "foxglove.sdk.v1")
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    assert {c["topic"] for c in channels.values()} == {"/procedure/scene", "/procedure/checkpoint"}
    rec = json.loads((tmp_path / "procedure.json").read_text())
    cps = [m for _, m in got["/procedure/checkpoint"]]
    assert cps == rec["checkpoints"]
    scenes = [m for _, m in got["/procedure/scene"]]
    assert len(scenes) == len(cps)
    ents = {e["id"]: e for e in scenes[-1]["entities"]}
    assert set(ents) == {"needle", "plan", "corrected_path", "target"}
    assert all(e["frame_id"] == "ct" for e in ents.values())
    # The needle's inner cylinder ends at the tip found (mm -> m).
    cyl = ents["needle"]["cylinders"][1]
    q = cyl["pose"]["orientation"]
    x, y, z, w = q["x"], q["y"], q["z"], q["w"]
    zaxis = np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])
    c = np.array([cyl["pose"]["position"][k] for k in "xyz"])
    end = c + zaxis * cyl["size"]["z"] / 2
    np.testing.assert_allclose(end * 1e3, cps[-1]["detection"]["tip_lps_mm"], atol=1e-3)
    t = ents["target"]["cubes"][0]["pose"]["position"]
    np.testing.assert_allclose([t[k] * 1e3 for k in "xyz"], cps[-1]["target_lps_mm"], atol=1e-6)


def untimed(x):
    """`x` without the fields that measure the computer's time."""
    if isinstance(x, dict):
        return {k: untimed(v) for k, v in x.items() if k not in ("elapsed_s", "transfer_s", "compute_s")}
    if isinstance(x, list):
        return [untimed(v) for v in x]
    return x


def test_procedure_batches_as_a_sweep_locally_and_on_ray(tmp_path):
    """`ctbot sweep` of a [procedure] spec: seed chunks as tasks on local processes and on
    a local Ray cluster give the runs `ctbot procedure --runs` gives for the same seeds."""
    import sys

    spec = tmp_path / "proc.toml"
    spec.write_text("[procedure]\nruns = 3\nseed = 7\nchunk = 2\n")
    env = {**__import__("os").environ, "CTBOT_BIN": str(ctbot_binary())}
    direct = tmp_path / "direct"
    run("procedure", "--runs", "3", "--seed", "7", "--quiet", "--report", str(direct))
    want = json.loads((direct / "runs.json").read_text())
    for mode in (["--local", "--workers", "2"], ["--ray", "local"]):
        out = tmp_path / mode[1]
        r = subprocess.run([sys.executable, "-m", "ctbot.sweep", str(spec), "--out", str(out), "--quiet", *mode],
                           cwd=REPO, env=env, capture_output=True, text=True, timeout=900)
        assert r.returncode == 0, r.stderr[-3000:]
        got = json.loads((out / "runs.json").read_text())
        assert set(got) == set(want)
        for key in want:
            if key.startswith("runs"):
                assert [x["seed"] for x in got[key]] == [7, 8, 9]
                for a, b in zip(got[key], want[key]):
                    assert a["tip_to_target_mm"] == b["tip_to_target_mm"]
                    assert untimed(a["checkpoints"]) == untimed(b["checkpoints"])
            else:
                assert got[key] == want[key]
    # A bad spec is refused with the key named, before any work.
    spec.write_text("[procedure]\nruns = 0\n")
    r = subprocess.run([sys.executable, "-m", "ctbot.sweep", str(spec), "--out", str(tmp_path / "bad")],
                       cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "runs must be an integer >= 1" in r.stderr
    assert not (tmp_path / "bad").exists()
