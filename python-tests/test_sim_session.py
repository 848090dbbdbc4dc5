"""A session recorded by the host's sim mode (the real daemon with its mock FPGA) read
back with the Python `mcap` package and with ctbot.read_log."""

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

import ctbot

REPO = Path(__file__).resolve().parent.parent

SCRIPT = """# ctbot input script v1
0.0   key arm
0.6   key deadman
0.6   motion 0 0 0 0 0 0
0.8   motion 0 0.5 0 0 0 0
1.8   motion 0 0.51 0 0 0 0
2.6   motion 0 0 0 0 0 0
2.8   keyup deadman
3.2   end
"""


def ctbot_binary() -> Path:
    exe = REPO / "target" / "debug" / "ctbot"
    if not exe.exists():
        subprocess.run(["cargo", "build", "-q", "-p", "teleop-host", "--bin", "ctbot"], cwd=REPO, check=True)
    return exe


@pytest.fixture(scope="module")
def session_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("sim")
    script = d / "input.txt"
    script.write_text(SCRIPT)
    out = d / "rec"
    res = subprocess.run(
        [str(ctbot_binary()), "teleop", "--mode", "sim", "--input", f"script:{script}", "--out", str(out), "--json", "-"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    return out, res


@pytest.fixture(scope="module")
def session(session_run):
    out, res = session_run
    files = sorted(out.glob("*.mcap"))
    assert len(files) == 1, res.stdout
    return files[0]


def test_piped_status_is_plain_lines(session_run):
    """Standard error is a pipe here, not a terminal: the status line comes as plain lines
    (about one a second), with no cursor or erase escape codes."""
    _, res = session_run
    assert "\x1b[" not in res.stderr and "\r" not in res.stderr, repr(res.stderr[-500:])
    status = [line for line in res.stderr.splitlines() if " | gamma " in line]
    # A 3.2 s script: the lines at t = 0, 1, 2 and 3 s.
    assert 3 <= len(status) <= 5, res.stderr
    assert all(line.startswith("sim | ") for line in status), status


def test_json_results_on_stdout_and_the_summary_on_stderr(session_run, session):
    """`--json -`: standard output is the results as JSON alone; the summary for people
    moves to standard error and says the same."""
    _, res = session_run
    r = json.loads(res.stdout)
    assert r["recording"] == str(session)
    assert r["cycles"] > 1000, r
    assert r["board_state"] == "Disabled"
    acks = r["link_latency_s"]["acks"]
    assert acks > 0 and 0 < r["link_latency_s"]["p50"] <= r["link_latency_s"]["p99"] <= r["link_latency_s"]["max"]
    assert f"session {r['duration_s']:.1f} s, {r['cycles']} cycles" in res.stderr, res.stderr[-800:]
    assert r["dropped_commands"] == 0 and r["dropped_records"] == 0


def test_python_mcap_reads_the_sim_session(session):
    with open(session, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        assert topics["/tf"] == "foxglove.FrameTransform"
        assert topics["/robot/tip_pose"] == "foxglove.PoseInFrame"
        counts = summary.statistics.channel_message_counts
        by_topic = {c.topic: counts.get(c.id, 0) for c in summary.channels.values()}
        # 400 Hz for about 3 s.
        assert by_topic["/joints/commanded"] > 1000
        assert by_topic["/joints/measured"] > 300
        assert by_topic["/session/info"] == 1
        assert by_topic["/scene"] >= 2  # static geometry once, then the robot at 20 Hz
        for schema, channel, message in reader.iter_messages(topics=["/session/info"]):
            info = json.loads(message.data)
            assert info["mode"] == "sim"
            assert len(info["start_q"]) == 7


def test_scene_geometry_for_foxglove(session):
    log = ctbot.read_log(session)
    first = log["/scene"].messages[0]
    ids = {e["id"] for e in first["entities"]}
    assert ids == {"bore", "table", "patient"}
    patient = next(e for e in first["entities"] if e["id"] == "patient")
    assert len(patient["triangles"]) >= 7  # skin, lungs, ribs, spine, heart, scapulae
    robot = log["/scene"].messages[1]["entities"][0]
    assert robot["id"] == "robot" and len(robot["cylinders"]) == 9
    frames = {(m["parent_frame_id"], m["child_frame_id"]) for m in log["/tf"].messages[:200]}
    assert ("bore", "base") in frames and ("base", "needle_tip") in frames


def test_read_log_decodes_the_session_info(session):
    log = ctbot.read_log(session)
    info = log.session
    assert info["mode"] == "sim"
    assert len(info["start_q"]) == 7
    assert info["rate_hz"] == 400.0
    assert info["margin_m"] == 0.002


def test_read_log_sees_the_motion(session):
    log = ctbot.read_log(session)
    cmd = log["/joints/commanded"].field("q")
    meas = log["/joints/measured"].field("q")
    assert cmd.shape[1] == 7 and meas.shape[1] == 7
    tip = log["/robot/tip_pose"]
    y = tip.field("pose.position.y")
    # 0.5 of full scale on y for about 1.8 s at gamma 0.5 and 10 mm/s full scale, minus the
    # deadzone: a few millimetres along the base y axis.
    moved = y.max() - y[0]
    assert 0.002 < moved < 0.01, moved
    cycles = log["/teleop/cycle"]
    assert "FOLLOWING" in {m["status"] for m in cycles.messages}
    # The board followed: the last measured configuration is near the last command.
    np.testing.assert_allclose(meas[-1], cmd[-1], atol=2e-4)
