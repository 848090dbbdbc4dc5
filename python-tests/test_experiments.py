"""ctbot.experiment: the twin's experiments write a report and return its dict."""

import json

import pytest

import ctbot


def test_loads_report_matches_the_returned_dict(tmp_path):
    r = ctbot.experiment("loads", tmp_path, size=200)
    d = tmp_path / "loads"
    assert {p.name for p in d.iterdir()} >= {"report.md", "result.json", "margin_q4_q5.png"}
    assert json.loads((d / "result.json").read_text()) == r
    assert r["paper_stiffness"] == 1.55
    assert r["min_margin"] > 0
    assert (d / "margin_q4_q5.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_rigid_ideal_robot_repeats_exactly(tmp_path):
    rigid = ctbot.experiment("repeatability", tmp_path, size=4, reps=2, compliance=0.0)
    assert rigid["paper_sd_mm"] == 2.43
    # Rigid: no compliance, friction has nothing to act on; the tracker still adds noise.
    assert rigid["sd_mm"] > 0
    assert len(rigid["per_pose"]) == 4


def test_unknown_experiment_is_refused(tmp_path):
    with pytest.raises(ctbot.CtbotError, match="unknown experiment"):
        ctbot.experiment("nope", tmp_path)
