"""The hand-written stub (`ctbot/__init__.pyi`) against the built module: mypy's stubtest
imports `ctbot` and compares every class, function, signature and constant with the
stub, so a binding added, renamed or re-signed without its stub fails here."""

import subprocess
import sys


def test_the_stub_matches_the_built_module(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "mypy.stubtest", "ctbot", "--cache-dir", str(tmp_path / "cache")],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stdout[-6000:] + r.stderr[-2000:]
    assert "Success" in r.stdout, r.stdout
