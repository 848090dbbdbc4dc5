"""The kinematics part of the ctbot module against an independent numpy model."""

import numpy as np
import pytest

import ctbot
from conftest import random_configs


def dh_reference(q: np.ndarray) -> np.ndarray:
    """The paper's Table I as a numpy product Rx(alpha) Tx(a) Rz(theta) Tz(d)."""

    def rx(a):
        c, s = np.cos(a), np.sin(a)
        return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])

    def rz(t):
        c, s = np.cos(t), np.sin(t)
        return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])

    def tx(a):
        m = np.eye(4)
        m[0, 3] = a
        return m

    def tz(d):
        m = np.eye(4)
        m[2, 3] = d
        return m

    h = np.pi / 2
    rows = [
        (0, h, q[0], 0),
        (0, -h, q[1], 0),
        (0, 0, 0, q[2]),
        (0, h, 0, q[3] + h),
        (0.08, h, 0, q[4]),
        (0.08, h, 0, q[5] - h),
        (0.0557, -h, 0.0274 + q[6], 0),
        (0, 0, 0.115, h),
    ]
    t = np.eye(4)
    for a, alpha, d, theta in rows:
        t = t @ rx(alpha) @ tx(a) @ rz(theta) @ tz(d)
    return t


def test_check_value_at_zero(model):
    t = model.fk(np.zeros(7))
    np.testing.assert_allclose(t[:3, 3], [-0.0557, 0.0, 0.3024], atol=1e-12)
    np.testing.assert_allclose(t[:3, :3], [[0, 1, 0], [-1, 0, 0], [0, 0, 1]], atol=1e-12)


def test_fk_matches_numpy_dh_product(model, rng):
    for q in random_configs(model, rng, 200):
        np.testing.assert_allclose(model.fk(q), dh_reference(q), atol=1e-12)


def test_fk_all_ends_with_the_tip(model, rng):
    q = random_configs(model, rng, 1)[0]
    frames = model.fk_all(q)
    assert frames.shape == (8, 4, 4)
    np.testing.assert_allclose(frames[7], model.fk(q), atol=0)


def test_batch_equals_loop(model, rng):
    qs = random_configs(model, rng, 5000)
    batch = model.fk_batch(qs)
    assert batch.shape == (5000, 4, 4)
    loop = np.stack([model.fk(q) for q in qs])
    np.testing.assert_array_equal(batch, loop)
    # A non-contiguous view gives the same answer.
    wide = np.zeros((5000, 14))
    wide[:, ::2] = qs
    np.testing.assert_array_equal(model.fk_batch(wide[:, ::2]), batch)


def test_jacobian_matches_finite_differences(model, rng):
    q = random_configs(model, rng, 1)[0]
    j = model.jacobian(q)
    h = 1e-6
    for i in range(7):
        dq = np.zeros(7)
        dq[i] = h
        dp = (model.fk(q + dq)[:3, 3] - model.fk(q - dq)[:3, 3]) / (2 * h)
        np.testing.assert_allclose(j[:3, i], dp, atol=1e-7)
    assert np.all(model.jacobian(q, point="frame6")[:, 6] == 0)


def test_mixing_round_trip_and_counts(model, rng):
    m_mat = model.mixing
    np.testing.assert_allclose(m_mat @ model.mixing_inverse, np.eye(7), atol=1e-14)
    q = random_configs(model, rng, 1)[0]
    np.testing.assert_allclose(model.joints_from_actuators(model.actuators_from_joints(q)), q, atol=1e-13)
    counts = model.counts_from_joints(q)
    assert counts.dtype == np.int64
    np.testing.assert_array_equal(model.counts_from_joints(model.joints_from_counts(list(counts))), counts)
    np.testing.assert_allclose(model.actuator_resolution_deg(), 360 / 958_000)
    tau_q = rng.normal(size=7)
    np.testing.assert_allclose(model.actuator_efforts(tau_q), m_mat.T @ tau_q, atol=1e-14)
    np.testing.assert_allclose(model.joint_efforts(model.actuator_efforts(tau_q)), tau_q, atol=1e-12)


def test_ik_round_trip_needle_and_pose(model, rng):
    answers = random_configs(model, rng, 50)
    seeds = random_configs(model, rng, 50)
    for ans, seed in zip(answers, seeds):
        t = model.fk(ans)
        r = model.ik_needle(t[:3, 3], t[:3, 2], seed=seed)
        assert r.success and r.status == "converged", r
        got = model.fk(r.q)
        assert np.linalg.norm(got[:3, 3] - t[:3, 3]) < 1e-6
        assert np.arccos(np.clip(got[:3, 2] @ t[:3, 2], -1, 1)) < 1e-5
        r = model.ik_pose(t, seed=seed)
        assert r.success, r
        np.testing.assert_allclose(model.fk(r.q), t, atol=1e-6)
        assert np.all(r.q >= model.lower) and np.all(r.q <= model.upper)


def test_ik_failure_is_reported_not_raised(model):
    r = model.ik_needle([2.0, 0.0, 0.0], [0, 0, 1.0], max_restarts=2)
    assert not r.success
    assert r.status in ("not_converged", "joint_limit")
    assert r.position_error > 1.0
    assert np.all(np.isfinite(r.q))


@pytest.mark.parametrize(
    "call",
    [
        lambda m: m.fk(np.zeros(6)),
        lambda m: m.fk(np.zeros(7, dtype=np.int64)),
        lambda m: m.fk(np.zeros((7, 1))),
        lambda m: m.fk([0, 0, float("nan"), 0, 0, 0, 0]),
        lambda m: m.fk_batch(np.zeros((4, 6))),
        lambda m: m.fk_batch(np.zeros((4, 7), dtype=np.float32)),
        lambda m: m.fk_batch(np.full((4, 7), np.inf)),
        lambda m: m.jacobian(np.zeros(7), point="elbow"),
        lambda m: m.ik_needle([0, 0, 0.3], [0, 0, 0]),
        lambda m: m.ik_pose(np.eye(3)),
        lambda m: m.ik_pose(np.diag([2.0, 1, 1, 1])),
        lambda m: m.counts_from_joints([0, 0, 0, 0, 0, 0, float("inf")]),
        lambda m: m.joints_from_counts([1, 2, 3]),
    ],
)
def test_bad_inputs_raise_invalid_input(model, call):
    with pytest.raises(ctbot.InvalidInputError):
        call(model)
    assert issubclass(ctbot.InvalidInputError, ctbot.CtbotError)


def test_urdf_loads_as_xml_with_the_joint_limits(model):
    import xml.etree.ElementTree as ET

    root = ET.fromstring(model.urdf())
    joints = root.findall("joint")
    assert [j.get("name") for j in joints] == ["q1", "q2", "q3", "q4", "q5", "q6", "q7", "tool"]
    lim = joints[3].find("limit")
    assert float(lim.get("upper")) == pytest.approx(0.872)
    assert joints[6].get("type") == "prismatic"
