"""A running sim-mode session stopped by a signal: SIGKILL leaves a truncated recording
that `ctbot replay` and ctbot.read_log still read (at most about a second lost);
SIGTERM flushes and closes the file cleanly."""

import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

import ctbot
from test_sim_session import REPO, ctbot_binary

# Arm, hold the deadman and push along y for much longer than the test waits.
SCRIPT = """# ctbot input script v1
0.0   key arm
0.6   key deadman
0.6   motion 0 0 0 0 0 0
0.8   motion 0 0.5 0 0 0 0
60.0  end
"""


def run_until_recorded(tmp_path: Path, seconds_recorded: float):
    """Starts a session and returns (process, recording) once the recording holds at
    least `seconds_recorded` of loop cycles on disk."""
    script = tmp_path / "input.txt"
    script.write_text(SCRIPT)
    out = tmp_path / "rec"
    proc = subprocess.Popen(
        [str(ctbot_binary()), "teleop", "--mode", "sim", "--input", f"script:{script}", "--out", str(out)],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.stderr.read()[-3000:]
        files = sorted(out.glob("*.mcap")) if out.exists() else []
        if files:
            log = ctbot.read_log(files[0])
            if "/teleop/cycle" in log and len(log["/teleop/cycle"]) >= seconds_recorded * 400:
                return proc, files[0]
        time.sleep(0.2)
    proc.kill()
    pytest.fail("the session did not record in time")


def replay(path: Path):
    return subprocess.run([str(ctbot_binary()), "replay", str(path)], cwd=REPO, capture_output=True, text=True, timeout=600)


def session_log(path: Path) -> str:
    """The operator messages the session recorded (`/log`): refusals, drops, link events."""
    log = ctbot.read_log(path)
    if "/log" not in log:
        return "(no /log messages)"
    return "\n".join(m.get("message", str(m)) for m in log["/log"].messages())


def test_sigkill_leaves_a_readable_truncated_recording(tmp_path):
    proc, path = run_until_recorded(tmp_path, 2.0)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    log = ctbot.read_log(path)
    assert log.truncated is not None
    cycles = log["/teleop/cycle"]
    assert len(cycles) >= 800
    timing = log["/loop/timing"]
    # Complete chunks only (flushed at least every recording.flush_period_s <= 1 s of
    # session time): every message read is whole and the cycles are in order.
    its = timing.field("iteration")
    assert (its[1:] > its[:-1]).all()
    assert {"/joints/commanded", "/session/info", "/scene", "/tf"} <= set(log.topics)
    r = replay(path)
    assert r.returncode == 0, r.stdout + r.stderr + session_log(path)
    assert "reproduces the recorded commanded joints" in r.stdout


def test_sigterm_flushes_and_closes_the_recording(tmp_path):
    proc, path = run_until_recorded(tmp_path, 1.0)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err[-3000:]
    log = ctbot.read_log(path)
    assert log.truncated is None
    assert len(log["/teleop/cycle"]) >= 400
    assert "recording" in out
    r = replay(path)
    assert r.returncode == 0, r.stdout + r.stderr + session_log(path) + err[-3000:]
