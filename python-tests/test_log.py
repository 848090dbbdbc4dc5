"""ctbot.read_log: a session recording read into per-channel arrays without the Rust CLI."""

import numpy as np
import pytest

import ctbot
from test_mcap_read import EXPECTED_COUNTS, _write_sample


@pytest.fixture(scope="module")
def sample(tmp_path_factory):
    out = tmp_path_factory.mktemp("log") / "sample.mcap"
    _write_sample(out)
    return out


def test_channels_and_counts(sample):
    log = ctbot.read_log(sample)
    assert log.truncated is None
    assert log.session["mode"] == "sim" and log.session["start_q"] == [0.0] * 7
    assert set(log.topics) == set(EXPECTED_COUNTS)
    for topic, n in EXPECTED_COUNTS.items():
        assert len(log[topic]) == n, topic
    assert "/joints/commanded" in log and "/nope" not in log


def test_numeric_fields_become_arrays(sample):
    log = ctbot.read_log(sample)
    ch = log["/joints/commanded"]
    assert ch.schema == "ctbot.JointState"
    t = ch.time
    assert t.shape == (10,) and np.all(np.diff(t) > 0)
    msg = ch.messages[0]
    field = next(k for k, v in msg.items() if isinstance(v, list) and len(v) == 7)
    q = ch.field(field)
    assert q.shape == (10, 7) and q.dtype == np.float64
    np.testing.assert_allclose(q[0], msg[field])
    tip = log["/robot/tip_pose"]
    x = tip.field("pose.position.x")
    assert x.shape == (10,)
    assert x[0] == pytest.approx(tip.messages[0]["pose"]["position"]["x"])


def test_errors(sample, tmp_path):
    log = ctbot.read_log(sample)
    with pytest.raises(ctbot.LogError):
        log["/nope"]
    with pytest.raises(ctbot.LogError):
        log["/log"].field("message")
    with pytest.raises(ctbot.InvalidInputError):
        ctbot.read_log(tmp_path / "missing.mcap")
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file at all")
    with pytest.raises(ctbot.LogError):
        ctbot.read_log(bad)


def test_ct_registration_channel(sample):
    ch = ctbot.read_log(sample)["/ct/registration"]
    assert ch.schema == "ctbot.CtRegistration"
    msg = ch.messages[0]
    assert msg["nominal"] is False and msg["points"] == 3 and msg["tre_loo_mm"] is None
    assert msg["fre_mm"] == pytest.approx(0.4)
    assert ch.field("base_from_lps.orientation.w")[0] == pytest.approx(1.0)
