"""3D Slicer's side of the OpenIGTLink workflow, played by pyigtl against `ctbot teleop
--mode sim --igtl` (the real board daemon with its mock FPGA): connect, start up, send the
calibration and a target, move to it, receive the needle stream (rate, values against
ctbot.Model's FK), malformed messages, emergency and stop; and a CT session (a synthetic
chest CT) whose TARGETING the imaging planner answers and whose scan comes as IMAGE.

A second, raw-socket reader (struct + pyigtl's CRC-64) records every message with its
arrival time, including the STATUS messages pyigtl does not parse."""

import re
import socket
import struct
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pyigtl
import pytest
from pyigtl.messages import CRC64

import ctbot
from conftest import coarse_scene_kwargs
from test_sim_session import ctbot_binary

REPO = Path(__file__).resolve().parent.parent
HEADER = struct.Struct("> H 12s 20s II Q Q")
# The demo's target in the scene frame (right upper lobe, between ribs 8 and 9), m.
RUL_TARGET = np.array([-0.085, -0.03, 0.570])
# The CT frame of this test: the scene frame shifted by this much (m).
CT_OFFSET = np.array([0.05, -0.12, 0.40])


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_ctbot(*args: str) -> subprocess.Popen:
    """Starts the host binary with `args`; its output is kept for the checks."""
    return subprocess.Popen(
        [str(ctbot_binary()), *args], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def wait_listening(proc: subprocess.Popen, port: int, timeout: float = 120.0) -> None:
    """Waits until the host process accepts connections on `port` (it fails if it exits)."""
    until = time.time() + timeout
    while True:
        assert proc.poll() is None, proc.communicate()[1][-3000:]
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
            return
        except OSError:
            assert time.time() < until, f"nothing listened on port {port}"
            time.sleep(0.05)


def frame(type_name: str, device: str, body: bytes, version: int = 1, crc=None) -> bytes:
    c = CRC64(body) if crc is None else crc
    return HEADER.pack(version, type_name.encode(), device.encode(), 0, 0, len(body), c) + body


def string_body(text: str) -> bytes:
    b = text.encode()
    return struct.pack("> H H", 106, len(b)) + b


class RawReader:
    """Reads every message of one connection on a thread: (arrival s, type, device,
    header timestamp s, decoded body)."""

    def __init__(self, sock: socket.socket):
        self.sock = sock
        self.messages = []
        self.closed = False
        self.lock = threading.Lock()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _recv(self, n: int) -> bytes:
        b = b""
        while len(b) < n:
            chunk = self.sock.recv(n - len(b))
            if not chunk:
                raise EOFError
            b += chunk
        return b

    def _run(self):
        try:
            while True:
                h = self._recv(HEADER.size)
                version, t, dev, sec, frac, size, crc = HEADER.unpack(h)
                body = self._recv(size)
                arrived = time.time()
                assert version == 1
                assert CRC64(body) == crc, "CRC-64 mismatch"
                t = t.rstrip(b"\0").decode()
                dev = dev.rstrip(b"\0").decode()
                stamp = sec + frac / 2**32
                with self.lock:
                    self.messages.append((arrived, t, dev, stamp, decode(t, body)))
        except (EOFError, OSError):
            self.closed = True

    def snapshot(self):
        with self.lock:
            return list(self.messages)

    def wait(self, pred, timeout=60.0):
        until = time.time() + timeout
        seen = 0
        while time.time() < until:
            msgs = self.snapshot()
            for m in msgs[seen:]:
                if pred(m):
                    return m
            seen = len(msgs)
            time.sleep(0.01)
        raise AssertionError(f"no such message within {timeout} s; last: {self.snapshot()[-5:]}")

    def status(self, device, timeout=60.0, after=0.0):
        return self.wait(lambda m: m[1] == "STATUS" and m[2] == device and m[0] >= after, timeout)

    def close(self):
        self.sock.close()


def decode(t: str, body: bytes):
    if t == "TRANSFORM":
        v = struct.unpack("> 12f", body)
        m = np.eye(4)
        m[:3, :3] = np.array(v[:9]).reshape(3, 3).T
        m[:3, 3] = v[9:]
        return m
    if t == "STATUS":
        code, sub, name = struct.unpack("> H q 20s", body[:30])
        return code, name.rstrip(b"\0").decode(), body[30:].split(b"\0")[0].decode()
    if t == "STRING":
        enc, n = struct.unpack("> H H", body[:4])
        return body[4 : 4 + n].decode()
    if t == "POINT":
        return [struct.unpack("> 64s 32s 4B 3f f 20s", body[i : i + 136])[6:9] for i in range(0, len(body), 136)]
    return body


@pytest.fixture(scope="module")
def host(tmp_path_factory):
    d = tmp_path_factory.mktemp("igtl")
    script = d / "idle.txt"
    script.write_text("# ctbot input script v1\n0.0 motion 0 0 0 0 0 0\n")
    port = free_port()
    proc = start_ctbot(
        "teleop",
        "--mode",
        "sim",
        "--input",
        f"script:{script}",
        "--no-record",
        "--duration",
        "400",
        "--igtl",
        f"127.0.0.1:{port}",
    )
    wait_listening(proc, port)
    yield port, proc
    if proc.poll() is None:
        proc.terminate()
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err[-3000:]
    assert f"OpenIGTLink server on 127.0.0.1:{port}" in err
    # The client that never read was dropped, not waited for.
    assert "OpenIGTLink: 1 client(s) dropped because they did not read" in err, err[-2000:]


@pytest.fixture(scope="module")
def scene_base():
    return ctbot.Scene(**coarse_scene_kwargs()).base_pose


def calibration_mm(base: np.ndarray) -> np.ndarray:
    """robot_from_ct with the translation in mm: p_robot = inv(B) (p_ct + offset)."""
    shift = np.eye(4)
    shift[:3, 3] = CT_OFFSET
    t = np.linalg.inv(base) @ shift
    t[:3, 3] *= 1e3
    return t


def test_the_slicer_workflow_in_sim(host, scene_base):
    port, proc = host
    model = ctbot.Model()
    reader = RawReader(socket.create_connection(("127.0.0.1", port), timeout=10))
    # A client that never reads stays connected all along; it must not hold anyone up.
    stuck = socket.socket()
    stuck.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    stuck.connect(("127.0.0.1", port))
    # ... and floods the host with malformed messages, each answered with a STATUS error it
    # never reads, so its unsent answers pile up and it is dropped.
    try:
        stuck.sendall(frame("STRING", "CMD_X", string_body("STOP"), crc=1) * 40000)
    except OSError:
        pass  # dropped while sending
    client = pyigtl.OpenIGTLinkClient("127.0.0.1", port)
    try:
        # Before any command: the robot state and the stream in the robot frame.
        st = reader.status("ROBOT")
        assert "phase=IDLE" in st[4][2] and "frame=ROBOT" in st[4][2]

        client.send_message(pyigtl.StringMessage("START_UP", device_name="CMD_0001"))
        ack = client.wait_for_message("ACK_0001", timeout=30)
        assert ack is not None and ack.string == "START_UP"
        assert reader.status("START_UP", timeout=60)[4][0] == 1

        calib = calibration_mm(scene_base)
        client.send_message(pyigtl.StringMessage("CALIBRATION", device_name="CMD_0002"))
        client.wait_for_message("ACK_0002", timeout=30)
        client.send_message(pyigtl.TransformMessage(calib, device_name="CLB_0002"))
        ack = client.wait_for_message("ACK_0002", timeout=30)
        assert ack is not None and np.allclose(ack.matrix, calib, atol=1e-3)
        ok = reader.wait(lambda m: m[1] == "STATUS" and m[2] == "CALIBRATION" and m[4][0] == 1, 30)
        assert "CT frame" in ok[4][2]

        target_ct_mm = (RUL_TARGET - CT_OFFSET) * 1e3
        client.send_message(pyigtl.StringMessage("TARGETING", device_name="CMD_0003"))
        client.wait_for_message("ACK_0003", timeout=30)
        tgt = np.eye(4)
        tgt[:3, 3] = target_ct_mm
        client.send_message(pyigtl.TransformMessage(tgt, device_name="TGT_0003"))
        st = reader.status("TARGET", timeout=300)
        code, name, text = st[4]
        assert (code, name) == (1, "REACHABLE"), text
        q_pre = np.array([float(x) for x in re.search(r"q_pre=\[([^\]]*)\]", text).group(1).split(",")])
        depth = float(re.search(r"depth_mm=([-0-9.]+)", text).group(1))
        assert 10 < depth < 150
        plan = reader.wait(lambda m: m[1] == "POINT" and m[2] == "PLAN", 10)[4]
        # The plan's target point comes back in the CT frame.
        assert np.allclose(plan[1], target_ct_mm, atol=0.05)

        t_move = time.time()
        client.send_message(pyigtl.StringMessage("MOVE_TO_TARGET", device_name="CMD_0004"))
        client.wait_for_message("ACK_0004", timeout=30)
        st = reader.status("MOVE_TO_TARGET", timeout=300, after=t_move)
        assert st[4][0] == 1, st[4]

        # The stream over the next two seconds: rate and values against FK (CT frame, mm).
        t0 = time.time()
        time.sleep(2.0)
        tips = [m for m in reader.snapshot() if m[2] == "NeedleTip" and m[0] >= t0]
        bases = [m for m in reader.snapshot() if m[2] == "NeedleBase" and m[0] >= t0]
        span = tips[-1][0] - tips[0][0]
        assert (len(tips) - 1) / span >= 30.0, f"{len(tips)} tips in {span:.2f} s"
        assert len(bases) >= len(tips) - 1
        ct_from_robot = np.linalg.inv(calib)
        tip_fk = model.fk(q_pre)
        tip_fk[:3, 3] *= 1e3
        base_fk = model.fk_all(q_pre)[5]
        base_fk[:3, 3] *= 1e3
        for got, fk in ((tips[-1][4], tip_fk), (bases[-1][4], base_fk)):
            want = ct_from_robot @ fk
            assert np.linalg.norm(got[:3, 3] - want[:3, 3]) < 0.5  # mm: measured joints
            assert np.allclose(got[:3, :3], want[:3, :3], atol=2e-3)
        # pyigtl parses the same stream.
        m = client.wait_for_message("NeedleTip", timeout=5)
        assert m is not None and np.linalg.norm(m.matrix[:3, 3] - tips[-1][4][:3, 3]) < 0.5
        st = reader.status("ROBOT", after=t0)[4]
        assert "armed=true" in st[2] and "frame=CT" in st[2] and "phase=MOVE_TO_TARGET" in st[2]

        # Malformed messages from a third client: STATUS errors, the host goes on.
        bad = socket.create_connection(("127.0.0.1", port), timeout=10)
        bad_reader = RawReader(bad)
        bad.sendall(frame("STRING", "CMD_0005", string_body("STOP"), crc=12345))
        assert bad_reader.status("ERROR", 10)[4][0] == 9  # checksum
        bad.sendall(frame("FOO", "X", b"abc"))
        assert bad_reader.wait(lambda m: m[1] == "STATUS" and m[4][0] == 12, 10)
        bad.sendall(frame("TRANSFORM", "TGT_0006", b"\0" * 47))
        assert bad_reader.wait(lambda m: m[1] == "STATUS" and m[4][0] == 10, 10)
        bad.sendall(frame("STRING", "CMD_0007", string_body("FLY")))
        assert bad_reader.wait(lambda m: m[1] == "STATUS" and "unknown command" in m[4][2], 10)
        bad.sendall(HEADER.pack(1, b"STRING", b"CMD_0008", 0, 0, 2**40, 0))
        assert bad_reader.wait(lambda m: m[1] == "STATUS" and m[4][0] == 8, 10)
        deadline = time.time() + 10
        while not bad_reader.closed and time.time() < deadline:
            time.sleep(0.05)
        assert bad_reader.closed, "a stream that cannot be resynchronised is closed"
        assert proc.poll() is None
        n = len(reader.snapshot())
        time.sleep(0.5)
        assert len(reader.snapshot()) > n, "the stream goes on"

        # Emergency: stops, and refuses everything but START_UP.
        client.send_message(pyigtl.StringMessage("EMERGENCY", device_name="CMD_0009"))
        assert reader.status("EMERGENCY", 30)[4][0] == 3
        t1 = time.time()
        client.send_message(pyigtl.StringMessage("MOVE_TO_TARGET", device_name="CMD_0010"))
        assert reader.status("MOVE_TO_TARGET", 30, after=t1)[4][0] == 3
        st = reader.wait(
            lambda m: m[1] == "STATUS" and m[2] == "ROBOT" and "armed=false" in m[4][2] and m[0] >= t1, 30
        )
        assert st[4][0] == 3 and "phase=EMERGENCY" in st[4][2]

        client.send_message(pyigtl.StringMessage("STOP", device_name="CMD_0011"))
        assert reader.status("STOP", 30)[4][0] == 3  # still in emergency
        t2 = time.time()
        client.send_message(pyigtl.StringMessage("START_UP", device_name="CMD_0012"))
        assert reader.status("START_UP", 60, after=t2)[4][0] == 1
        client.send_message(pyigtl.StringMessage("STOP", device_name="CMD_0013"))
        assert reader.wait(lambda m: m[1] == "STATUS" and m[2] == "STOP" and m[0] >= t2 and m[4][0] == 1, 30)
        reader.wait(lambda m: m[1] == "STATUS" and m[2] == "ROBOT" and "armed=false" in m[4][2] and m[0] >= t2, 30)
        assert not reader.closed
    finally:
        client.stop()
        reader.close()
        stuck.close()


def test_a_ct_session_targets_with_the_imaging_planner_and_sends_its_scan(tmp_path):
    """`ctbot teleop --mode sim --igtl` on a synthetic chest CT (no registration: the
    nominal placement is the CT frame, LPS mm): TARGETING answers with the imaging
    planner's numbers, START_UP and GET_IMAGE send the scan as IMAGE, which pyigtl reads
    with the scan's geometry and voxels, and MOVE_TO_TARGET flies the imaging plan."""
    affine = ctbot.write_synthetic_ct(tmp_path, spacing_mm=2.5)
    hu, _ = ctbot.load_ct(tmp_path / "ct.nrrd")
    cfg = tmp_path / "ct.toml"
    cfg.write_text(
        f'[scene.patient]\nkind = "ct"\npath = "{tmp_path / "ct.nrrd"}"\ntarget_lps_mm = [-85.0, -30.0, 570.0]\n'
    )
    script = tmp_path / "idle.txt"
    script.write_text("# ctbot input script v1\n0.0 motion 0 0 0 0 0 0\n")
    port = free_port()
    proc = start_ctbot(
        "teleop", "--mode", "sim", "-c", str(cfg), "--input", f"script:{script}", "--no-record",
        "--duration", "120", "--igtl", f"127.0.0.1:{port}",
    )
    wait_listening(proc, port, timeout=180)
    reader = RawReader(socket.create_connection(("127.0.0.1", port), timeout=10))
    client = pyigtl.OpenIGTLinkClient("127.0.0.1", port)
    try:
        st = reader.status("ROBOT")[4][2]
        assert "frame=CT" in st and "ct_from=nominal" in st and "planner=ct" in st, st

        # START_UP sends the scan to every client: pyigtl reads it.
        client.send_message(pyigtl.StringMessage("START_UP", device_name="CMD_0001"))
        image = client.wait_for_message("CT", timeout=60)
        assert image is not None and image.world_coordinate_system == "lps"
        assert image.image.shape == hu.shape
        np.testing.assert_allclose(image.ijk_to_world_matrix, affine, atol=1e-3)
        # HU rounded half away from zero, as int16.
        want = np.clip(np.trunc(hu + np.copysign(0.5, hu)), -32768, 32767).astype(np.int16)
        np.testing.assert_array_equal(image.image, want)

        # GET_IMAGE: the scan again, to the asking client only.
        t0 = time.time()
        reader.sock.sendall(frame("GET_IMAGE", "CT", b""))
        got = reader.wait(lambda m: m[1] == "IMAGE" and m[2] == "CT" and m[0] >= t0, 60)
        m = pyigtl.ImageMessage()
        m.unpack({"header_version": 1, "message_type": "IMAGE", "device_name": "CT", "timestamp": got[3]}, got[4])
        np.testing.assert_allclose(m.ijk_to_world_matrix, affine, atol=1e-3)
        assert m.image.shape == hu.shape

        # TARGETING without CALIBRATION: the target in LPS mm, planned on the scan.
        client.send_message(pyigtl.StringMessage("TARGETING", device_name="CMD_0002"))
        client.wait_for_message("ACK_0002", timeout=30)
        t1 = time.time()
        tgt = np.eye(4)
        tgt[:3, 3] = [-85.0, -30.0, 570.0]
        client.send_message(pyigtl.TransformMessage(tgt, device_name="TGT_0002"))
        code, name, text = reader.status("TARGET", timeout=120, after=t1)[4]
        reply_s = time.time() - t1
        assert (code, name) == (1, "REACHABLE"), text
        assert text.startswith("reachable; planner=ct; ") and "placement=nominal" in text, text
        tried = int(re.search(r"directions_tried=(\d+)", text).group(1))
        feasible = int(re.search(r"directions_feasible=(\d+)", text).group(1))
        assert 0 < feasible <= tried
        entry = np.array([float(x) for x in re.search(r"entry_lps_mm=\[([^\]]*)\]", text).group(1).split(",")])
        depth = float(re.search(r"depth_mm=([-0-9.]+)", text).group(1))
        assert abs(np.linalg.norm(entry - tgt[:3, 3]) - depth) < 0.2
        plan = reader.wait(lambda m: m[1] == "POINT" and m[2] == "PLAN" and m[0] >= t1, 10)[4]
        assert np.allclose(plan[1], tgt[:3, 3], atol=0.05)
        print(f"TARGETING -> REACHABLE in {reply_s:.2f} s")

        # MOVE_TO_TARGET flies the imaging plan through the loop: the measured tip stops
        # the standoff (10 mm) before the skin entry, on the line to the target.
        assert reader.status("START_UP", timeout=60)[4][0] == 1
        t2 = time.time()
        client.send_message(pyigtl.StringMessage("MOVE_TO_TARGET", device_name="CMD_0003"))
        st = reader.status("MOVE_TO_TARGET", timeout=120, after=t2)
        assert st[4][0] == 1, st[4]
        t3 = time.time()
        tip = reader.wait(lambda m: m[2] == "NeedleTip" and m[0] > t3, 10)[4][:3, 3]
        assert abs(np.linalg.norm(tip - entry) - 10.0) < 1.0, (tip, entry)
        assert abs(np.linalg.norm(tip - tgt[:3, 3]) - (depth + 10.0)) < 1.0, (tip, depth)
    finally:
        client.stop()
        reader.close()
        if proc.poll() is None:
            proc.terminate()
        proc.communicate(timeout=60)
