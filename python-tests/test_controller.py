"""ctbot.Controller against the real hps-controller binary with its mock FPGA plant."""

import os
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

import ctbot

REPO = Path(__file__).resolve().parent.parent
KEY = "00112233445566778899aabbccddeeff" * 2


def daemon_binary() -> Path:
    exe = os.environ.get("HPS_CONTROLLER_BIN")
    if exe:
        return Path(exe)
    path = REPO / "target" / "debug" / "hps-controller"
    if not path.exists():
        subprocess.run(["cargo", "build", "-q", "-p", "hps-controller"], cwd=REPO, check=True)
    return path


@pytest.fixture()
def daemon(tmp_path):
    # Timeouts relaxed for a shared CI machine, as in tests/tests/controller.rs; the exact
    # values are tested in simulated time by the hps-controller crate.
    key_file = tmp_path / "psk.hex"
    key_file.write_text(KEY)
    key_file.chmod(0o600)
    cfg = tmp_path / "hps.toml"
    cfg.write_text(
        f'[server]\nbind = "127.0.0.1:0"\nkey_file = "{key_file}"\n\n[rt]\npolicy = "off"\noverrun_streak_limit = 0\n\n'
        "[control]\nstall_fault_ms = 250.0\ncomm_timeout_ms = 200.0\n\n[mock]\nwatchdog_timeout_ms = 250.0\n"
    )
    addr_file = tmp_path / "addr"
    proc = subprocess.Popen(
        [str(daemon_binary()), "--config", str(cfg), "--fpga", "mock", "--addr-file", str(addr_file)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    deadline = time.time() + 20
    while not (addr_file.exists() and addr_file.read_text()):
        assert proc.poll() is None, proc.stderr.read().decode()
        assert time.time() < deadline, "daemon did not start"
        time.sleep(0.02)
    yield addr_file.read_text().strip()
    proc.terminate()
    proc.wait(timeout=10)


def test_arm_move_read_status_disarm(daemon):
    model = ctbot.Model()
    q = np.array([0.002, -0.001, 0.02, 0.01, -0.01, 0.01, 0.001])
    want = model.counts_from_joints(q)
    with ctbot.Controller(daemon, KEY) as c:
        assert c.role == "commander"
        c.arm()
        # The board refuses large steps between setpoints: ramp there.
        for f in np.linspace(0.0, 1.0, 150):
            c.send_joints(f * q)
            time.sleep(0.002)
        deadline = time.time() + 10
        while True:
            c.send_joints(q)
            s = c.status()
            err = np.abs(np.array(s["position"][:7]) - want)
            if np.all(err < 50):
                break
            assert s["state"] in ("Enabled", "Active"), s
            assert time.time() < deadline, f"did not reach the setpoint: {err}"
        assert s["state"] == "Active"
        assert s["fault"] == "None"
        c.disarm()
        for _ in range(20):
            s = c.status()
            if s["state"] == "Disabled":
                break
        assert s["state"] == "Disabled"
        assert s["pwm"] == [0] * 8
        assert not s["outputs_enabled"]


def test_wrong_key_is_refused(daemon):
    with pytest.raises(ctbot.LinkError):
        ctbot.Controller(daemon, "ffeeddccbbaa99887766554433221100" * 2)


def test_second_client_only_observes(daemon):
    with ctbot.Controller(daemon, KEY) as first, ctbot.Controller(daemon, KEY) as second:
        assert first.role == "commander"
        assert second.role == "observer"
        with pytest.raises(ctbot.LinkError):
            second.arm()
        # The statuses queued since the observer's handshake may predate the loop's
        # first cycle with the lease on a busy machine: read them for up to 2 s.
        deadline = time.time() + 2.0
        while not second.status()["lease_held"]:
            assert time.time() < deadline, "the observer never saw the commander's lease"


def test_bad_arguments(daemon):
    with ctbot.Controller(daemon, KEY) as c:
        with pytest.raises(ctbot.InvalidInputError):
            c.send_joints([0, 0, float("nan"), 0, 0, 0, 0])
        with pytest.raises(ctbot.InvalidInputError):
            c.send_counts([1, 2, 3])
    with pytest.raises(ctbot.InvalidInputError):
        ctbot.Controller(daemon, KEY, role="pilot")
    with pytest.raises(ctbot.LinkError):
        ctbot.Controller("127.0.0.1:1", KEY, timeout=0.5)
