"""Reads a session recording written by the Rust recorder with the Python `mcap` package.

The file comes from the Rust example `write_sample_mcap` (crates/teleop-host/examples):

- If the environment variable CTBOT_WRITE_SAMPLE_MCAP names an executable (e.g. the
  prebuilt `target/debug/examples/write_sample_mcap`), it is run as `EXE OUT.mcap`.
- Otherwise the test runs `cargo run -q -p teleop-host --example write_sample_mcap -- OUT`
  from the repository root (the parent of this directory).

Requirements: `pip install mcap pytest` (the `mcap` package brings its zstd/lz4 readers).
Run: `pytest python-tests/test_mcap_read.py`.
"""

import json
import os
import subprocess
from pathlib import Path

import pytest
from mcap.reader import make_reader

REPO = Path(__file__).resolve().parent.parent

# Messages per topic written by write_sample_mcap (10 loop steps).
EXPECTED_COUNTS = {
    "/input/reading": 10,
    "/input/event": 4,
    "/teleop/target_pose": 10,
    "/robot/tip_pose": 10,
    "/tf": 20,
    "/joints/commanded": 10,
    "/joints/measured": 10,
    "/motors/commanded": 10,
    "/motors/measured": 10,
    "/collision/distances": 5,
    "/faults": 1,
    "/board/status": 2,
    "/loop/timing": 10,
    "/scene": 1,
    "/log": 2,
    "/teleop/cycle": 10,
    "/session/info": 1,
    "/ct/registration": 1,
}

EXPECTED_SCHEMAS = {
    "/tf": "foxglove.FrameTransform",
    "/teleop/target_pose": "foxglove.PoseInFrame",
    "/robot/tip_pose": "foxglove.PoseInFrame",
    "/scene": "foxglove.SceneUpdate",
    "/log": "foxglove.Log",
    "/input/reading": "ctbot.InputReading",
    "/joints/commanded": "ctbot.JointState",
    "/loop/timing": "ctbot.LoopTiming",
}


def _write_sample(out: Path) -> dict:
    exe = os.environ.get("CTBOT_WRITE_SAMPLE_MCAP")
    if exe:
        cmd = [exe, str(out)]
    else:
        cmd = ["cargo", "run", "-q", "-p", "teleop-host", "--example", "write_sample_mcap", "--", str(out)]
    res = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=1800)
    assert res.returncode == 0, f"{cmd} failed:\n{res.stderr}"
    return json.loads(res.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def sample(tmp_path_factory):
    out = tmp_path_factory.mktemp("mcap") / "sample.mcap"
    counts = _write_sample(out)
    return out, counts


def test_summary_channels_and_schemas(sample):
    path, reported = sample
    assert reported == EXPECTED_COUNTS
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None, "finished file has a summary"
        topics = {c.topic: c for c in summary.channels.values()}
        assert set(topics) == set(EXPECTED_COUNTS)
        for topic, ch in topics.items():
            assert ch.message_encoding == "json"
            schema = summary.schemas[ch.schema_id]
            assert schema.encoding == "jsonschema"
            assert json.loads(schema.data)["type"] == "object"
        for topic, name in EXPECTED_SCHEMAS.items():
            assert summary.schemas[topics[topic].schema_id].name == name
        stats = summary.statistics
        assert stats.message_count == sum(EXPECTED_COUNTS.values())
        by_topic = {topics_id: n for topics_id, n in stats.channel_message_counts.items()}
        for topic, ch in topics.items():
            assert by_topic.get(ch.id, 0) == EXPECTED_COUNTS[topic], topic


def test_messages_decode_as_foxglove_json(sample):
    path, _ = sample
    counts = {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            msg = json.loads(message.data)
            if channel.topic == "/tf":
                assert msg["parent_frame_id"] == "base"
                assert msg["child_frame_id"] in ("frame6_target", "needle_tip")
                assert set(msg["translation"]) == {"x", "y", "z"}
                assert set(msg["rotation"]) == {"x", "y", "z", "w"}
                assert set(msg["timestamp"]) == {"sec", "nsec"}
                q = msg["rotation"]
                norm = sum(q[k] ** 2 for k in "xyzw")
                assert abs(norm - 1.0) < 1e-9
            elif channel.topic == "/robot/tip_pose":
                assert msg["frame_id"] == "base"
                assert set(msg["pose"]) == {"position", "orientation"}
            elif channel.topic == "/scene":
                entity = msg["entities"][0]
                assert entity["id"] == "bore"
                assert len(entity["cylinders"]) == 1
                assert len(entity["cubes"]) == 1
                assert len(entity["triangles"][0]["points"]) == 3
            elif channel.topic == "/log":
                assert msg["level"] in (2, 4)
            elif channel.topic == "/joints/commanded":
                assert len(msg["q"]) == 7
            elif channel.topic == "/ct/registration":
                assert msg["nominal"] is False and msg["points"] == 3
                assert msg["tre_loo_mm"] is None
                assert set(msg["base_from_lps"]) == {"position", "orientation"}
    assert counts == EXPECTED_COUNTS


def test_tip_pose_at_zero_matches_the_paper(sample):
    # Paper check value: at q = 0 the tip is at (-0.0557, 0, 0.3024) m.
    path, _ = sample
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(topics=["/robot/tip_pose"]):
            p = json.loads(message.data)["pose"]["position"]
            assert abs(p["x"] + 0.0557) < 1e-9
            assert abs(p["y"]) < 1e-9
            assert abs(p["z"] - 0.3024) < 1e-9
            break
        else:
            pytest.fail("no tip pose message")
