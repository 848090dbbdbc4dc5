#!/usr/bin/env python3
"""FK from Python: ctbot vs roboticstoolbox-python vs Pinocchio, side by side in one run.

- ctbot: `Model.fk(q)` (one call) and `Model.fk_batch(Q)` (N x 7 -> N x 4 x 4, GIL
  released, parallel over the machine's cores).
- roboticstoolbox-python: a modified-DH robot built from the same table (RevoluteMDH /
  PrismaticMDH with the tool row), `robot.ets().eval(q)`; batched: the same in a loop
  (`ets().eval` takes one configuration).
- Pinocchio: a model loaded from the URDF that ctbot generates (`Model.urdf()`),
  `forwardKinematics` + `updateFramePlacement` of the needle-tip frame; batched: a loop.

Every implementation's result is checked against ctbot's before timing.

    pip install -r python-tests/bench-requirements.txt
    python scripts/bench_python_fk.py [--n 1000000]
"""

import argparse
import os
import platform
import time

import numpy as np

import ctbot


def timeit(fn, repeat: int, inner: int) -> float:
    """Best mean seconds per call over `repeat` rounds of `inner` calls."""
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(inner):
            fn()
        best = min(best, (time.perf_counter() - t0) / inner)
    return best


def rtb_robot():
    import roboticstoolbox as rtb
    from spatialmath import SE3

    h = np.pi / 2
    links = [
        rtb.PrismaticMDH(a=0, alpha=h, theta=0, qlim=[-0.15, 0.15]),
        rtb.PrismaticMDH(a=0, alpha=-h, theta=0, qlim=[-0.15, 0.15]),
        rtb.RevoluteMDH(a=0, alpha=0, d=0, qlim=[-np.pi, np.pi]),
        rtb.RevoluteMDH(a=0, alpha=h, d=0, offset=h, qlim=[-0.872, 0.872]),
        rtb.RevoluteMDH(a=0.08, alpha=h, d=0, qlim=[-0.872, 0.872]),
        rtb.RevoluteMDH(a=0.08, alpha=h, d=0, offset=-h, qlim=[-0.872, 0.872]),
        rtb.PrismaticMDH(a=0.0557, alpha=-h, theta=0, offset=0.0274, qlim=[0, 0.1]),
    ]
    return rtb.DHRobot(links, name="ctbot", tool=SE3.Tz(0.115) * SE3.Rz(h))


def pinocchio_model(urdf: str):
    import pinocchio as pin

    model = pin.buildModelFromXML(urdf)
    data = model.createData()
    fid = model.getFrameId("needle_tip")
    return pin, model, data, fid


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=1_000_000, help="configurations in the batched run")
    ap.add_argument("--n-peer", type=int, default=20_000, help="configurations in the peers' batched loops")
    args = ap.parse_args()

    model = ctbot.Model()
    rng = np.random.default_rng(0)
    lo, hi = model.lower, model.upper
    qs = lo + rng.random((args.n, 7)) * (hi - lo)
    q = qs[0].copy()
    ref = model.fk(q)

    rows = []
    t = timeit(lambda: model.fk(q), 5, 20000)
    rows.append(("ctbot Model.fk", t, 1 / t))
    buf = np.empty((4, 4))
    np.testing.assert_allclose(model.fk(q, out=buf), ref, atol=0)
    t = timeit(lambda: model.fk(q, out=buf), 5, 20000)
    rows.append(("ctbot Model.fk(q, out=buf)", t, 1 / t))

    robot = rtb_robot()
    ets = robot.ets()
    np.testing.assert_allclose(np.asarray(ets.eval(q)), ref, atol=1e-9)
    t = timeit(lambda: ets.eval(q), 5, 2000)
    rows.append(("roboticstoolbox ets().eval", t, 1 / t))

    pin, pm, pd, fid = pinocchio_model(model.urdf())

    def pin_fk(qq):
        pin.forwardKinematics(pm, pd, qq)
        return pin.updateFramePlacement(pm, pd, fid)

    np.testing.assert_allclose(pin_fk(q).homogeneous, ref, atol=1e-9)
    t = timeit(lambda: pin_fk(q), 5, 20000)
    rows.append(("pinocchio forwardKinematics+frame", t, 1 / t))

    # Batched throughput.
    model.fk_batch(qs[:1000])
    t_batch = float("inf")
    for _ in range(3):  # best of three: the first run also pays the page faults of the output
        t0 = time.perf_counter()
        out = model.fk_batch(qs)
        t_batch = min(t_batch, time.perf_counter() - t0)
    np.testing.assert_allclose(out[0], ref, atol=0)
    sub = qs[: args.n_peer]
    t0 = time.perf_counter()
    for qq in sub:
        ets.eval(qq)
    t_rtb = (time.perf_counter() - t0) / len(sub)
    t0 = time.perf_counter()
    for qq in sub:
        pin_fk(qq)
    t_pin = (time.perf_counter() - t0) / len(sub)

    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, numpy {np.__version__}")
    print(f"{'single FK call':40s} {'time':>12s} {'calls/s':>14s}")
    for name, t, rate in rows:
        print(f"{name:40s} {t * 1e6:9.3f} us {rate:14,.0f}")
    fastest_peer = min(r[1] for r in rows[2:])
    print(f"ctbot speed-up over the faster peer: {fastest_peer / rows[0][1]:.1f}x (new array), {fastest_peer / rows[1][1]:.1f}x (out=)")
    print()
    print(f"{'batched FK':40s} {'configs/s':>14s}")
    print(f"{'ctbot Model.fk_batch (N=' + str(args.n) + ')':40s} {args.n / t_batch:14,.0f}")
    print(f"{'roboticstoolbox loop (N=' + str(args.n_peer) + ')':40s} {1 / t_rtb:14,.0f}")
    print(f"{'pinocchio loop (N=' + str(args.n_peer) + ')':40s} {1 / t_pin:14,.0f}")


if __name__ == "__main__":
    main()
