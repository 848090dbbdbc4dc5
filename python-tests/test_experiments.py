"""ctbot.experiment: the twin's experiments write a report and return its dict."""

import json

import pytest

import ctbot


def test_loads_report_matches_the_returned_dict(tmp_path):
    r = ctbot.experiment("loads", tmp_path, size=200)
    d = tmp_path / "loads"
    assert {p.name for p in d.iterdir()} >= {"report.md", "result.json", "margin_q4_q5.png"}
    assert json.loads((d / "result.json").read_text()) == r
    # Each limit's margin is its capacity over the largest load the samples put on it (a
    # load that is zero up to rounding floored at 1e-12), and the smallest margin of any
    # sample is the smallest of the limits' margins.
    for row in r["rows"]:
        assert row["max_load"] > 0
        expected = row["capacity"] / max(row["max_load"], 1e-12)
        assert row["margin"] == pytest.approx(expected, rel=1e-12)
    assert r["min_margin"] == pytest.approx(min(row["margin"] for row in r["rows"]), rel=1e-12)
    assert r["min_margin"] > 0 and r["min_stiffness"] > 0
    assert len(r["heat"]) == r["heat_side"] ** 2
    assert (d / "margin_q4_q5.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_rigid_robot_repeats_to_the_tracker_noise(tmp_path):
    rigid = ctbot.experiment("repeatability", tmp_path / "a", size=4, reps=2, compliance=0.0)
    assert len(rigid["per_pose"]) == 4 and rigid["reps"] == 2
    # Pooled over poses of equal visits: the pooled variance is the mean of the poses'.
    for key in ("sd_mm", "sd_deg"):
        pooled = sum(p[key] ** 2 for p in rigid["per_pose"]) / 4
        assert rigid[key] ** 2 == pytest.approx(pooled, rel=1e-9)
    # Rigid: no compliance, friction and play have nothing to act on; what is left is the
    # tracker's noise per axis (the fitted OptiTrack's, in the report), so an expected sd of
    # sqrt(3) x that. With 4 x 3 degrees of freedom the 99.9 % band of the sd is 0.51 ..
    # 1.66 of it.
    noise = {"sd_mm": rigid["tracker_position_sd_mm"], "sd_deg": rigid["tracker_rotation_sd_deg"]}
    assert noise["sd_mm"] > 0 and noise["sd_deg"] > 0
    for key, per_axis in noise.items():
        floor = 3**0.5 * per_axis
        assert 0.51 * floor < rigid[key] < 1.66 * floor, (key, rigid[key])
    # Seeded: the same run gives the same numbers.
    again = ctbot.experiment("repeatability", tmp_path / "b", size=4, reps=2, compliance=0.0)
    assert again["sd_mm"] == rigid["sd_mm"] and again["per_pose"] == rigid["per_pose"]
    # The error budget: one row per source; without the tracker's noise a rigid robot
    # repeats to its encoder counts (a few micrometres), so the two tracker rows carry
    # the variance.
    rows = {r["source"]: r for r in rigid["budget"]["rows"]}
    assert rows["tracker position noise"]["without"][0] < 0.01
    assert rows["tracker position noise"]["share"][0] == pytest.approx(1.0, abs=1e-3)
    assert rows["tracker rotation noise"]["without"][1] < 0.01
    assert rows["tracker rotation noise"]["share"][1] == pytest.approx(1.0, abs=1e-3)
    assert (tmp_path / "a" / "repeatability" / "budget.png").read_bytes()[:8] == PNG
    skipped = ctbot.experiment("repeatability", tmp_path / "c", size=4, reps=2, budget=False)
    assert "budget" not in skipped


def test_unknown_experiment_is_refused(tmp_path):
    with pytest.raises(ctbot.CtbotError, match="unknown experiment"):
        ctbot.experiment("nope", tmp_path)


PNG = b"\x89PNG\r\n\x1a\n"
SIDES = ("anterior", "lateral", "posterior")


def check_coverage(rows, vertices_over_lungs=None):
    """A coverage table: one row per side and the total; the sides add up to it."""
    assert [r["side"] for r in rows] == [*SIDES, "all"]
    for r in rows:
        assert 0 <= r["reached"] <= r["vertices"]
        assert r["share"] == pytest.approx(r["reached"] / max(r["vertices"], 1))
        # Mean bins over the reached vertices is at least the mean over all of them.
        assert r["mean_directions"] >= r["mean_directions_all"] - 1e-12
        assert r["mean_directions"] <= 71
    total = rows[3]
    assert sum(r["vertices"] for r in rows[:3]) == total["vertices"]
    assert sum(r["reached"] for r in rows[:3]) == total["reached"]
    pairs = sum(r["mean_directions_all"] * r["vertices"] for r in rows[:3])
    assert pairs == pytest.approx(total["mean_directions_all"] * total["vertices"])
    if vertices_over_lungs is not None:
        assert total["vertices"] == vertices_over_lungs


def pairs(row):
    """The (vertex, bin) pairs a coverage row counts."""
    return round(row["mean_directions_all"] * row["vertices"])


def test_workspace_reports_both_protocols_by_side(tmp_path):
    r = ctbot.experiment("workspace", tmp_path, size=729)
    d = tmp_path / "workspace"
    assert json.loads((d / "result.json").read_text()) == r
    md = (d / "report.md").read_text()
    assert "| anterior |" in md and "| posterior |" in md
    for f in ("halton_map.png", "grid_map.png"):
        assert (d / f).read_bytes()[:8] == PNG
    assert r["paper_samples"] == 1_770_000
    halton, grid = r["runs"]
    assert (halton["protocol"], grid["protocol"]) == ("halton", "grid")
    assert halton["summary"]["samples"] == 729
    assert grid["summary"]["samples"] == 3**6
    for run in r["runs"]:
        s = run["summary"]
        assert json.loads((d / run["protocol"] / "summary.json").read_text()) == s
        check_coverage(run["coverage"], s["vertices_over_lungs"])
        assert run["coverage"][3]["reached"] == s["vertices_over_lungs_reachable"]
        assert s["colliding"] <= s["samples"]
    # Both protocols bin on the same skin.
    assert halton["coverage"][3]["vertices"] == grid["coverage"][3]["vertices"]


def test_cones_exact_map_contains_the_sampled_pairs(tmp_path):
    r = ctbot.experiment("cones", tmp_path, size=200_000, vertices=24)
    d = tmp_path / "cones"
    assert json.loads((d / "result.json").read_text()) == r
    assert "## Disagreement" in (d / "report.md").read_text()
    for f in ("exact_map.png", "sampled_map.png"):
        assert (d / f).read_bytes()[:8] == PNG
    assert (r["vertices"], r["bins"]) == (24, 71)
    assert r["vertices"] <= r["vertices_over_lungs"]
    exact, sampled = r["exact"], r["sampled"]
    check_coverage(exact, 24)
    check_coverage(sampled, 24)
    # The sampled analysis reached something on these vertices, so the containment is
    # not empty, and the exact map misses none of it.
    assert pairs(sampled[3]) > 0
    assert r["sampled_only"] == 0
    assert [x["sampled_only"] for x in r["disagreement"]] == [0, 0, 0]
    assert [x["side"] for x in r["disagreement"]] == list(SIDES)
    assert sum(x["exact_only"] for x in r["disagreement"]) == r["exact_only"]
    # Pairs: exact = sampled - sampled only + exact only, on every side.
    for e, s, x in zip(exact, sampled, r["disagreement"]):
        assert pairs(e) == pairs(s) - x["sampled_only"] + x["exact_only"]
        assert e["reached"] >= s["reached"]
    assert pairs(exact[3]) == pairs(sampled[3]) + r["exact_only"]


@pytest.mark.parametrize(
    ("name", "options", "message"),
    [
        ("cones", dict(bins=0), "bins must be at least 1"),
        ("cones", dict(bins=72), "bins must be at most 71, got 72"),
        ("cones", dict(vertices=0), "vertices must be at least 1"),
        ("workspace", dict(size=0), "size must be at least 1"),
        ("workspace", dict(bins=4), "option bins does not apply"),
        ("loads", dict(compliance=float("nan")), "compliance must be a finite scale"),
        ("repeatability", dict(size=65, reps=2), "1..=64 points"),
        ("nope", dict(), "unknown experiment"),
    ],
)
def test_bad_options_raise_a_clear_value_error(tmp_path, name, options, message):
    with pytest.raises(ValueError, match=message) as e:
        ctbot.experiment(name, tmp_path, **options)
    assert isinstance(e.value, ctbot.OptionError)
    assert isinstance(e.value, ctbot.InvalidInputError)
