"""`ctbot plan` on the thorax phantom: the structures it finds in the CT, the needle's tube
kept out of them, the explanation it prints and writes, the patient's position, and its
refusals of bad input."""

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

import ctbot
from test_sim_session import ctbot_binary

# A left-lung target whose shortest path, without the structures, enters beside the
# sternum through the ITA corridor and the edge of the mediastinum.
TARGET = "80,-40,560"


def run(*args: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "RUST_BACKTRACE"}
    return subprocess.run([str(ctbot_binary()), "plan", *args], capture_output=True, text=True,
                          timeout=600, env=env)


@pytest.fixture(scope="module")
def thorax(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("thorax")
    ctbot.write_synthetic_ct(d, 2.5, thorax=True)
    return d


@pytest.fixture(scope="module")
def planned(thorax, tmp_path_factory) -> tuple[dict, str, Path]:
    out = tmp_path_factory.mktemp("plan")
    r = run("--ct", str(thorax / "series"), f"--target={TARGET}", "--json", str(out / "plan.json"),
            "--mrk", str(out / "plan.mrk.json"), "--report", str(out / "report"))
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads((out / "plan.json").read_text()), r.stdout, out


@pytest.fixture(scope="module")
def unaware(thorax, tmp_path_factory) -> tuple[dict, Path]:
    out = tmp_path_factory.mktemp("plain")
    r = run("--ct", str(thorax / "series"), f"--target={TARGET}", "--no-anatomy", "--json",
            str(out / "plan.json"), "--report", str(out / "report"))
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads((out / "plan.json").read_text()), out


def test_the_phantom_writes_its_vessel_tree(thorax):
    branches = json.loads((thorax / "vessels.json").read_text())
    d = np.array([b["diameter_mm"] for b in branches])
    assert len(branches) > 100 and d.max() == pytest.approx(10.0) and d.min() >= 1.5
    assert ((d >= 3.0).sum() >= 20) and (((d >= 1.5) & (d < 3.0)).sum() >= 20)


def test_the_structures_found_in_the_ct_are_checked_with_the_needles_tube(planned):
    res, stdout, _ = planned
    auto = {o["name"]: o for o in res["organs_at_risk"] if o["automatic"]}
    # (On 2.5 mm voxels the 1 mm fissure is not seen and the finest vessel scale, 1.5 mm,
    # puts every vessel in the >= 3 mm class; the Rust tests find both at 1.25 mm.)
    for name in ("airways", "mediastinum", "vessels >= 3 mm", "bullae", "ITA corridor",
                 "intercostal bundles"):
        assert name in auto and auto[name]["voxels"] > 0, name
    assert auto["vessels >= 3 mm"]["rule"] == "hard" and auto["vessels >= 3 mm"]["clearance_mm"] == 2.0
    assert auto["emphysema"]["rule"] == "soft"
    r = res["needle_radius_mm"]
    assert r == pytest.approx(1.27 / 2, abs=0.01)  # 18G from the robot geometry
    for p in res["plans"]:
        for name, o in auto.items():
            if o["rule"] == "hard" and name in p["clearances_mm"]:
                assert p["clearances_mm"][name] >= r + o["clearance_mm"] - 1e-6, (name, p["clearances_mm"])
        assert not p["crosses_fissure"]
        assert 0.0 <= p["risk"]["pneumothorax"] < 1.0 and 0.0 <= p["risk"]["haemorrhage"] < 1.0
    assert res["rejected"]["structures"]["mediastinum"] > 0
    assert "structures found in the CT: airways" in stdout


def test_without_the_structures_the_path_runs_beside_the_sternum(planned, unaware):
    res, _, _ = planned
    plain, _ = unaware
    assert [o for o in plain["organs_at_risk"] if o["automatic"]] == []
    near_midline = abs(plain["plans"][0]["entry_lps_mm"][0])
    lateral = abs(res["plans"][0]["entry_lps_mm"][0])
    # Without them the shortest path enters within the parasternal band; with them the
    # planner goes lateral of it.
    assert near_midline < 50.0 < lateral, (near_midline, lateral)


def test_plan_prints_a_table_of_the_alternatives_and_writes_the_markups_line(planned):
    res, stdout, out = planned
    assert "entry (LPS mm)" in stdout and "PTX" in stdout and "bleed" in stdout
    rows = [l for l in stdout.splitlines() if l.strip()[:2].strip().isdigit() and "|" in l]
    assert len(rows) == len(res["plans"])
    assert "structures in the way" in stdout and "mediastinum" in stdout
    doc = json.loads((out / "plan.mrk.json").read_text())
    line = doc["markups"][0]
    assert line["type"] == "Line" and line["coordinateSystem"] == "LPS"
    np.testing.assert_allclose(line["controlPoints"][0]["position"], res["plans"][0]["entry_lps_mm"])
    np.testing.assert_allclose(line["controlPoints"][1]["position"], res["plans"][0]["target_lps_mm"])
    assert line["measurements"][0]["value"] == pytest.approx(res["plans"][0]["depth_mm"])


def coloured(png: Path) -> int:
    """Pixels that are neither grey (the CT) nor the report's bone/needle/marker colours."""
    a = np.asarray(Image.open(png).convert("RGB")).astype(int)
    grey = (a[..., 0] == a[..., 1]) & (a[..., 1] == a[..., 2])
    fixed = np.zeros(grey.shape, bool)
    for c in ([0, 255, 0], [255, 255, 0], [0, 255, 255], [255, 255, 255]):
        fixed |= (a == c).all(-1)
    bone = a[..., 0] == 255
    return int((~grey & ~fixed & ~bone).sum())


def test_the_report_overlays_the_structures(planned, unaware):
    _, _, out = planned
    _, plain = unaware
    for view in ("axial", "sagittal", "coronal"):
        assert coloured(out / "report" / f"{view}.png") > coloured(plain / "report" / f"{view}.png") + 100, view


def test_another_position_is_named_when_the_path_needs_it(thorax):
    # Prone, the anterior paths come from below: the planner says which position has one.
    r = run("--ct", str(thorax / "series"), f"--target={TARGET}", "--position", "prone", "--quiet")
    assert r.returncode != 0
    assert "with the patient supine a path passes every image check" in r.stderr


def test_bad_input_is_refused_with_the_reason(thorax, tmp_path):
    r = run("--ct", str(thorax / "series"), f"--target={TARGET}", "--position", "sideways")
    assert r.returncode != 0 and "supine" in r.stderr and "prone" in r.stderr
    missing = tmp_path / "no-such-seg.dcm"
    r = run("--ct", str(thorax / "series"), f"--target={TARGET}", "--organ-at-risk", f"{missing}:Aorta")
    assert r.returncode != 0 and "no-such-seg.dcm" in r.stderr
    not_seg = thorax / "series" / sorted(os.listdir(thorax / "series"))[0]
    r = run("--ct", str(thorax / "series"), f"--target={TARGET}", "--organ-at-risk", str(not_seg))
    assert r.returncode != 0 and "expected a DICOM SEG or RTSTRUCT" in r.stderr
