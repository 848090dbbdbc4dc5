"""The scripted push of a whole session: `ctbot teleop --mode sim` (the real board daemon,
its mock FPGA, the default solver) on a 52 s input script that pushes frame 6 diagonally,
into the bore wall and along the bore axis. After first contact the tip keeps moving
along the wall and never comes closer than the margin; the recording says which
constraint bound each cycle. Read back with the `mcap` package."""

import json
import subprocess

import numpy as np
from mcap.reader import make_reader

import ctbot
from test_sim_session import REPO, ctbot_binary

SECONDS = 52.0
MARGIN = 0.002


def push_script(into, along) -> str:
    """Arm, hold the deadman, push at full deflection along (into + along) / sqrt(2),
    with a hand's tremor (a few thousandths of full scale every 0.25 s: the input guard
    stops an axis that holds one value for 5 s as stuck)."""
    d = (np.asarray(into) + np.asarray(along)) / np.sqrt(2.0)
    lines = ["# ctbot input script v1", "0.0 key arm", "0.5 key deadman"]
    t, k = 0.5, 0
    while t < SECONDS:
        tremor = 0.002 * np.sin(1.7 * k + np.arange(3))
        axes = " ".join(f"{v:.6f}" for v in d + tremor * (np.abs(d) > 0))
        lines.append(f"{t:.2f} motion {axes} 0 0 0")
        t, k = t + 0.25, k + 1
    lines += [f"{SECONDS:.2f} keyup deadman", f"{SECONDS + 0.2:.2f} end"]
    return "\n".join(lines) + "\n"


def read(path, topic):
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(topics=[topic]):
            yield message.log_time, json.loads(message.data)


def test_a_push_into_the_bore_wall_slides_along_it(tmp_path):
    scene = ctbot.Scene()
    base = np.asarray(scene.base_pose)
    # Base frame: -x is radially out toward the bore wall above the patient from the zero
    # pose; the bore axis is the scene's z.
    into = np.array([-1.0, 0.0, 0.0])
    along = base[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    along -= into * along.dot(into)
    along /= np.linalg.norm(along)
    script = tmp_path / "push.txt"
    script.write_text(push_script(into, along))
    out = tmp_path / "rec"
    res = subprocess.run(
        [str(ctbot_binary()), "teleop", "--mode", "sim", "--input", f"script:{script}",
         "--out", str(out), "--json", "-", "--quiet"],
        cwd=REPO, capture_output=True, text=True, timeout=600,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    r = json.loads(res.stdout)
    assert r["gate_refusals"] == 0, r
    # Every setpoint within the board's limits (motor speeds, steps): none refused.
    assert not r["faults"], r["faults"][:5]
    assert r["min_clearance"]["m"] >= MARGIN, r
    (rec,) = sorted(out.glob("*.mcap"))
    cycles = list(read(rec, "/teleop/cycle"))
    contact = next(t for t, c in cycles if c["constraint"].startswith("obstacle"))
    statuses = {c["status"] for t, c in cycles if t >= contact}
    assert "SLIDE_ALONG_OBSTACLE" in statuses, statuses
    assert any("bore" in c["constraint"] for t, c in cycles), {c["constraint"] for _, c in cycles}
    tips = [(t, np.array([m["pose"]["position"][k] for k in "xyz"])) for t, m in read(rec, "/robot/tip_pose")]
    at_contact = next(p for t, p in tips if t >= contact)
    slide = (tips[-1][1] - at_contact).dot(along)
    assert slide >= 0.030, f"slid {slide * 1e3:.1f} mm along the wall after first contact"
    print(f"first contact at {(contact - cycles[0][0]) * 1e-9:.1f} s, then {slide * 1e3:.1f} mm along the wall")
    distances = [m["min_distance_m"] for _, m in read(rec, "/collision/distances")]
    assert min(distances) >= MARGIN
