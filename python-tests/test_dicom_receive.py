"""`ctbot receive` against independent DICOM clients: pynetdicom's StoreSCU and dcmtk's
storescu send a CT series; it is stored per series, owner-only, loads and plans the same
as the original; bad input is refused and the node lives on."""

import json
import os
import re
import shutil
import signal
import stat
import subprocess
from pathlib import Path

import numpy as np
import pydicom
import pytest
from pydicom.uid import ExplicitVRLittleEndian, ImplicitVRLittleEndian, generate_uid
from pynetdicom import AE
from pynetdicom.sop_class import CTImageStorage, MRImageStorage, Verification

import ctbot
from test_sim_session import REPO, ctbot_binary

TARGET = "-85,-30,570"


class Node:
    """A running `ctbot receive`, its port and the series lines it printed."""

    def __init__(self, out: Path, *extra: str):
        self.out = out
        self.proc = subprocess.Popen(
            [str(ctbot_binary()), "receive", "--port", "0", "--bind", "127.0.0.1",
             "--ae-title", "CTBOT", "--out", str(out), *extra],
            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )
        line = self.proc.stderr.readline()
        m = re.search(r"listening on 127\.0\.0\.1:(\d+)", line)
        assert m, line
        self.port = int(m.group(1))

    def series_line(self) -> str:
        return self.proc.stdout.readline().strip()

    def stop(self) -> tuple[str, str]:
        self.proc.send_signal(signal.SIGTERM)
        out, err = self.proc.communicate(timeout=30)
        assert self.proc.returncode == 0, err
        return out, err


@pytest.fixture(scope="module")
def series(tmp_path_factory) -> Path:
    """The project's synthetic CT series (explicit VR little endian files)."""
    d = tmp_path_factory.mktemp("src")
    ctbot.write_synthetic_ct(d, spacing_mm=2.5)
    return d / "series"


def reencoded_implicit(src: Path, dst: Path) -> list[Path]:
    """The series re-encoded by pydicom in implicit VR little endian, as a new series."""
    dst.mkdir()
    uid = generate_uid()
    out = []
    for f in sorted(src.glob("*.dcm")):
        ds = pydicom.dcmread(f)
        ds.SeriesInstanceUID = uid
        ds.SOPInstanceUID = generate_uid()
        ds.file_meta.MediaStorageSOPInstanceUID = ds.SOPInstanceUID
        ds.file_meta.TransferSyntaxUID = ImplicitVRLittleEndian
        p = dst / f.name
        ds.save_as(p, enforce_file_format=True)
        out.append(p)
    return out


def pynetdicom_store(port: int, files: list[Path], calling: str = "PYNET") -> list[int]:
    """The C-STORE statuses of `files` in one association. pynetdicom's association
    reactor can take a fast response off the queue before `send_c_store` waits for it (it
    logs "Received unexpected C-STORE service message" and the call times out with no
    status, aborting); on a loaded machine that happens, so the association is tried again
    (at most three times), as a scanner's operator would."""
    for _ in range(3):
        ae = AE(ae_title=calling)
        ae.dimse_timeout = 10
        ae.add_requested_context(CTImageStorage, [ExplicitVRLittleEndian, ImplicitVRLittleEndian])
        assoc = ae.associate("127.0.0.1", port, ae_title="CTBOT")
        assert assoc.is_established
        codes = []
        for f in files:
            rsp = assoc.send_c_store(pydicom.dcmread(f))
            if "Status" not in rsp:
                break
            codes.append(rsp.Status)
        else:
            assoc.release()
            return codes
    pytest.fail("no C-STORE response in three associations")


def store_one(port: int, ds) -> int:
    """The C-STORE status of one data set (retried as in `pynetdicom_store`)."""
    for _ in range(3):
        ae = AE(ae_title="PYNET")
        ae.dimse_timeout = 10
        ae.add_requested_context(CTImageStorage, [ExplicitVRLittleEndian])
        a = ae.associate("127.0.0.1", port, ae_title="CTBOT")
        assert a.is_established
        rsp = a.send_c_store(ds)
        if "Status" in rsp:
            a.release()
            return rsp.Status
    pytest.fail("no C-STORE response in three associations")


def plans(ct: Path, out: Path) -> list[dict]:
    subprocess.run(
        [str(ctbot_binary()), "plan", "--ct", str(ct), "--target", TARGET, "--json", str(out), "-k", "2"],
        cwd=REPO, check=True, capture_output=True, timeout=600,
    )
    return json.loads(out.read_text())["plans"]


def check_stored(original: list[Path], stored: Path):
    got = sorted(stored.glob("*.dcm"))
    assert len(got) == len(original)
    assert stat.S_IMODE(stored.stat().st_mode) == 0o700
    by_uid = {pydicom.dcmread(f).SOPInstanceUID: f for f in original}
    for f in got:
        assert stat.S_IMODE(f.stat().st_mode) == 0o600
        a = pydicom.dcmread(f)
        b = pydicom.dcmread(by_uid[a.SOPInstanceUID])
        assert f.name == f"{a.SOPInstanceUID}.dcm"
        np.testing.assert_array_equal(a.pixel_array, b.pixel_array)
        assert a.ImagePositionPatient == b.ImagePositionPatient


def test_pynetdicom_and_dcmtk_series_are_stored_and_plan_the_same(series, tmp_path):
    if shutil.which("storescu") is None:
        pytest.fail("dcmtk's storescu is not installed (scripts/test installs the dcmtk package)")
    node = Node(tmp_path / "recv")
    src = sorted(series.glob("*.dcm"))
    # C-ECHO first.
    ae = AE(ae_title="PYNET")
    ae.add_requested_context(Verification)
    a = ae.associate("127.0.0.1", node.port, ae_title="CTBOT")
    assert a.is_established and a.send_c_echo().Status == 0
    a.release()
    # pynetdicom, explicit VR files.
    assert pynetdicom_store(node.port, src) == [0] * len(src)
    uid = pydicom.dcmread(src[0]).SeriesInstanceUID
    line = node.series_line()
    assert line.startswith(f"series {uid} from PYNET: {len(src)} instance(s)"), line
    check_stored(src, tmp_path / "recv" / uid)
    # dcmtk, the implicit VR copy, proposing implicit VR only.
    imp = reencoded_implicit(series, tmp_path / "implicit")
    r = subprocess.run(
        ["storescu", "-xi", "-aet", "DCMTK", "-aec", "CTBOT", "127.0.0.1", str(node.port), *map(str, imp)],
        capture_output=True, text=True, timeout=120,
    )
    assert r.returncode == 0, r.stderr
    uid2 = pydicom.dcmread(imp[0]).SeriesInstanceUID
    line = node.series_line()
    assert line.startswith(f"series {uid2} from DCMTK: {len(imp)} instance(s)"), line
    check_stored(imp, tmp_path / "recv" / uid2)
    node.stop()
    # What was received plans exactly as the original.
    want = plans(series, tmp_path / "orig.json")
    assert want
    assert plans(tmp_path / "recv" / uid, tmp_path / "a.json") == want
    assert plans(tmp_path / "recv" / uid2, tmp_path / "b.json") == want


def test_bad_input_is_refused_and_the_node_lives_on(series, tmp_path):
    node = Node(tmp_path / "recv", "--allow", "PYNET", "--allow", "DCMTK")
    src = sorted(series.glob("*.dcm"))
    # An unknown calling AE title: the association is rejected.
    ae = AE(ae_title="STRANGER")
    ae.add_requested_context(CTImageStorage)
    assert ae.associate("127.0.0.1", node.port, ae_title="CTBOT").is_rejected
    # A context the node does not serve is not accepted.
    ae = AE(ae_title="PYNET")
    ae.add_requested_context(MRImageStorage)
    a = ae.associate("127.0.0.1", node.port, ae_title="CTBOT")
    # The node rejects the context in negotiation; pynetdicom then aborts, having nothing
    # to use.
    assert not a.accepted_contexts
    assert [c.abstract_syntax for c in a.rejected_contexts] == [MRImageStorage]
    if a.is_established:
        a.release()
    # Malformed data sets get failure statuses: no pixel data; no series UID.
    no_pixels = pydicom.dcmread(src[0])
    del no_pixels.PixelData
    no_series = pydicom.dcmread(src[1])
    del no_series.SeriesInstanceUID
    for ds in (no_pixels, no_series):
        status = store_one(node.port, ds)
        assert status >= 0xA000, hex(status)
    # dcmtk's storescu of a truncated file: it refuses to send it or the node refuses it.
    cut = tmp_path / "cut.dcm"
    data = src[2].read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    r = subprocess.run(
        ["storescu", "-aet", "DCMTK", "-aec", "CTBOT", "127.0.0.1", str(node.port), str(cut)],
        capture_output=True, text=True, timeout=60,
    )
    assert r.returncode != 0 or "Failed" in r.stdout + r.stderr
    # The node lives on: the good series goes in.
    assert pynetdicom_store(node.port, src) == [0] * len(src)
    uid = pydicom.dcmread(src[0]).SeriesInstanceUID
    assert node.series_line().startswith(f"series {uid} from PYNET")
    _, err = node.stop()
    assert "STRANGER" in err
    # Nothing of the refused instances was written.
    stored = [p for p in (tmp_path / "recv").rglob("*") if p.is_file()]
    assert len(stored) == len(src)


def test_once_exits_after_the_first_series(series, tmp_path):
    node = Node(tmp_path / "recv", "--once")
    src = sorted(series.glob("*.dcm"))
    assert pynetdicom_store(node.port, src) == [0] * len(src)
    assert node.proc.wait(timeout=30) == 0
    assert node.proc.stdout.read().startswith("series ")


def test_bad_configuration_is_an_error(tmp_path):
    r = subprocess.run(
        [str(ctbot_binary()), "receive", "--port", "0", "--ae-title", "THIS_TITLE_IS_TOO_LONG", "--out", str(tmp_path)],
        cwd=REPO, capture_output=True, text=True, timeout=60,
    )
    assert r.returncode != 0 and "AE title" in r.stderr
    assert not os.listdir(tmp_path)


def test_a_teleop_session_runs_the_node_of_its_config(series, tmp_path):
    """`[dicom] enabled = true`: the session's node takes the scanner's series while the
    session runs, and announces it."""
    from test_sim_session import SCRIPT
    from test_slicer_igtl import free_port

    script = tmp_path / "input.txt"
    # The node lives as long as the session: 15 s of script leave room for a retried
    # association on a loaded machine (3.2 s did not, once).
    long_script = SCRIPT.replace("3.2   end", "15.0  end")
    assert long_script != SCRIPT
    script.write_text(long_script)
    port = free_port()
    proc = subprocess.Popen(
        [str(ctbot_binary()), "--set", "dicom.enabled=true", "--set", f'dicom.address="127.0.0.1:{port}"',
         "--set", f'dicom.directory="{tmp_path / "recv"}"', "--set", 'dicom.allowed_calling=["PYNET"]',
         "teleop", "--mode", "sim", "--input", f"script:{script}", "--no-record"],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    seen = []
    while not any("DICOM storage node" in x for x in seen):
        seen.append(proc.stderr.readline())
        assert seen[-1] and len(seen) < 50, seen
    assert f"DICOM storage node CTBOT on 127.0.0.1:{port}" in seen[-1], seen
    src = sorted(series.glob("*.dcm"))
    assert pynetdicom_store(port, src) == [0] * len(src)
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err[-3000:]
    uid = pydicom.dcmread(src[0]).SeriesInstanceUID
    assert f"DICOM: series {uid} from PYNET: {len(src)} instance(s)" in err
    assert len(list((tmp_path / "recv" / uid).glob("*.dcm"))) == len(src)
    # A bad [dicom] section is refused before the session starts.
    r = subprocess.run(
        [str(ctbot_binary()), "--set", 'dicom.ae_title="WAY_TOO_LONG_AE_TITLE"', "teleop", "--mode", "sim",
         "--input", f"script:{script}", "--no-record"],
        cwd=REPO, capture_output=True, text=True, timeout=120,
    )
    assert r.returncode != 0 and "dicom.ae_title" in r.stderr
