"""The hand-written stub (`ctbot/__init__.pyi`) against the built module: mypy's stubtest
imports `ctbot` and compares every class, function, signature and constant with the
stub, so a binding added, renamed or re-signed without its stub fails here."""

import os
import subprocess
import sys
from pathlib import Path

# The packages the sweep imports (pyarrow, tqdm, ray) ship no type information.
CONFIG = Path(__file__).with_name("mypy-stubtest.ini")
ALLOWLIST = Path(__file__).with_name("stubtest-allowlist.txt")


def test_the_stub_matches_the_built_module(tmp_path):
    # stubtest takes no --cache-dir; mypy reads its cache directory from the environment.
    env = dict(os.environ, MYPY_CACHE_DIR=str(tmp_path / "cache"))
    r = subprocess.run(
        [sys.executable, "-m", "mypy.stubtest", "ctbot", "--mypy-config-file", str(CONFIG),
         "--allowlist", str(ALLOWLIST)],
        capture_output=True,
        text=True,
        timeout=600,
        env=env,
    )
    assert r.returncode == 0, r.stdout[-6000:] + r.stderr[-2000:]
    assert "Success" in r.stdout, r.stdout
