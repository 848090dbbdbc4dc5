"""The breathing patient from the command line: `ctbot procedure --breathing` (gated and
tracked, and `--no-gating`) writes the issue's fields and a recording the `mcap` package
reads; the replay of a breathing run reproduces its decisions; `ctbot surrogate` follows
a tracked marker sent by pyigtl (an independent OpenIGTLink peer) and a UDP stream; bad
flags are refused."""

import json
import math
import socket
import threading
import time

import numpy as np
import pytest
from mcap.reader import make_reader

from test_procedure import KEYS, run
from test_slicer_igtl import free_port

BREATHING = {"gated_duty_cycle", "time_waited_s", "max_lateral_force_n", "target_motion_mm", "breathing"}


@pytest.fixture(scope="module")
def gated(tmp_path_factory):
    d = tmp_path_factory.mktemp("breath")
    r = run("procedure", "--breathing", "--seed", "3", "--keep-scans", "--report", str(d))
    assert "breathing: target motion" in r.stdout, r.stdout + r.stderr
    return d


def test_a_gated_run_records_the_breath(gated):
    rec = json.loads((gated / "procedure.json").read_text())
    assert KEYS | BREATHING <= set(rec)
    b = rec["breathing"]
    assert b["gating"] and rec["converged"]
    # The lower-lobe target moves more than 10 mm cranio-caudally.
    assert rec["target_motion_mm"] > 10.0
    assert 0.05 < rec["gated_duty_cycle"] < 0.8 and rec["time_waited_s"] > 0.0
    assert 0.0 < rec["max_lateral_force_n"] <= 1.0 + 1e-9
    # The model from the end-expiration and inhale scans; its truth check.
    m = b["model"]
    assert m["inhale_surrogate"] > m["exhale_surrogate"] + 0.5
    assert np.linalg.norm(np.subtract(m["inhale_target_lps_mm"], m["exhale_target_lps_mm"])) > 10.0
    assert b["model_error_mm"] < 1.0
    kinds = [e["kind"] for e in b["events"]]
    assert kinds.count("breath_hold") >= 2 + rec["check_scans"] and "insert_held" in kinds
    assert kinds.count("insert_held") == b["inserts_held"]
    # Every check scan with tracking was referred back by the model's shift.
    assert all(c["breath_shift_mm"] is not None for c in rec["checkpoints"])
    assert rec["tip_to_target_mm"] < 2.7
    # The dose: the planning scan, the two model scans and the check scans.
    planning = 6.0 * 157 * 0.25
    checks = sum(c["scan"]["dlp_mgy_cm"] for c in rec["checkpoints"])
    assert rec["dlp_mgy_cm"] > planning + checks


def test_the_recording_plots_the_surrogate_the_gate_and_the_target(gated):
    rec = json.loads((gated / "procedure.json").read_text())
    topics = {}
    with open(gated / "breathing.mcap", "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
            topics.setdefault(channel.topic, []).append((message.log_time, json.loads(message.data)))
    assert set(topics) == {"/breathing/surrogate", "/breathing/gate", "/breathing/target", "/breathing/events"}
    gate = [m["open"] for _, m in topics["/breathing/gate"]]
    assert set(gate) == {0, 1}
    z = [m["z"] for _, m in topics["/breathing/target"]]
    assert max(z) - min(z) == pytest.approx(rec["target_motion_mm"], abs=1.0)
    # 25 Hz over the run, in time order.
    times = [t for t, _ in topics["/breathing/surrogate"]]
    assert times == sorted(times)
    assert len(times) == pytest.approx(25 * rec["duration_s"], rel=0.05)
    events = [m["kind"] for _, m in topics["/breathing/events"]]
    assert events == [e["kind"] for e in rec["breathing"]["events"]]


def test_the_replay_of_a_breathing_run_reproduces_its_decisions(gated):
    r = run("replay", str(gated / "procedure.json"))
    assert "0 decision(s) and 0 depth(s) differing" in r.stdout, r.stdout + r.stderr


def test_without_gating_the_same_seed_waits_for_nothing(tmp_path):
    run("procedure", "--breathing", "--no-gating", "--seed", "3", "--quiet", "--report", str(tmp_path))
    rec = json.loads((tmp_path / "procedure.json").read_text())
    assert BREATHING <= set(rec) and not rec["breathing"]["gating"]
    assert rec["time_waited_s"] == 0.0 and rec["breathing"]["model"] is None
    assert rec["breathing"]["inserts_held"] == 0
    assert all("breath_shift_mm" not in c for c in rec["checkpoints"])
    # The still patient's loop on a breathing one: the needle lands where the lung was.
    assert rec["tip_to_target_mm"] > 2.0


def test_bad_breathing_flags_are_refused(tmp_path):
    bad = tmp_path / "trace.csv"
    bad.write_text("t_s,value\n0,0\n0.1,zero\n")
    for args, msg in [
        (["procedure", "--no-gating", "--report", str(tmp_path / "a")], "--breathing"),
        (["procedure", "--breathing", "--trace", str(tmp_path / "missing.csv"), "--report", str(tmp_path / "b")],
         "missing.csv"),
        (["procedure", "--breathing", "--trace", str(bad), "--report", str(tmp_path / "c")], "trace.csv"),
        (["surrogate", "--source", "serial:/dev/ttyS0"], "expected igtl"),
        (["surrogate", "--source", "udp:127.0.0.1:0", "--for", "0"], "--for"),
    ]:
        r = run(*args, check=False)
        assert r.returncode != 0 and msg in r.stderr, (args, r.stderr)
    # Refused before any work: no report written.
    assert not (tmp_path / "c" / "procedure.json").exists()


def breath(t: float) -> float:
    """A regular breath: 4 s period, cos^6, 0 at end-expiration, 1 at inhale."""
    return math.sin(math.pi * t / 4.0) ** 6


def test_ctbot_surrogate_follows_a_marker_sent_by_pyigtl(tmp_path):
    import pyigtl

    port = free_port()
    server = pyigtl.OpenIGTLinkServer(port=port, local_server=True)
    out = tmp_path / "surrogate.json"
    import subprocess
    from test_sim_session import REPO, ctbot_binary

    proc = subprocess.Popen(
        [str(ctbot_binary()), "surrogate", "--source", f"igtl:127.0.0.1:{port}", "--device", "Marker",
         "--for", "60", "--json", str(out)],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 30
        while not server.is_connected():
            assert time.time() < deadline and proc.poll() is None, proc.stderr.read() if proc.poll() else ""
            time.sleep(0.05)
        t0 = 1.7e9
        for i in range(50 * 40):
            t = i / 50.0
            m = np.eye(4)
            m[:3, 3] = [10.0, -80.0 - 6.0 * breath(t), 600.0]  # the chest rises: anterior is -y
            server.send_message(pyigtl.TransformMessage(m, timestamp=t0 + t, device_name="Marker"), wait=False)
            if i % 50 == 0:
                server.send_message(pyigtl.StringMessage("tracking", device_name="Status"), wait=False)
                time.sleep(0.02)
        time.sleep(1.0)
    finally:
        server.stop()
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 0, stderr
    r = json.loads(out.read_text())
    assert r["samples"] >= 1900 and r["cycles"] >= 8, r
    assert r["period_s"] == pytest.approx(4.0, abs=0.1)
    assert r["amplitude"] == pytest.approx(6.0, rel=0.05)
    assert len(r["openings"]) >= r["cycles"] - 3
    assert "gate open" in stdout


def test_ctbot_surrogate_reads_a_udp_stream(tmp_path):
    port = free_port()
    out = tmp_path / "udp.json"
    import subprocess
    from test_sim_session import REPO, ctbot_binary

    proc = subprocess.Popen(
        [str(ctbot_binary()), "surrogate", "--source", f"udp:127.0.0.1:{port}", "--for", "8", "--quiet",
         "--json", str(out)],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(1.0)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def send():
        for i in range(0, 25 * 40, 5):
            lines = "".join(f"{(i + k) / 25.0},{0.5 * breath((i + k) / 25.0)}\n" for k in range(5))
            tx.sendto(lines.encode(), ("127.0.0.1", port))
            time.sleep(0.002)

    threading.Thread(target=send).start()
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 0, stderr
    r = json.loads(out.read_text())
    assert r["samples"] == 1000 and r["cycles"] >= 8, r
    assert r["period_s"] == pytest.approx(4.0, abs=0.1) and r["amplitude"] == pytest.approx(0.5, rel=0.05)
