"""ctbot.TeleopStep: the host's teleoperation step (dls or the constrained QP) on a scene."""

import numpy as np
import pytest

import ctbot

SOLVERS = ["dls", "qp"]
# The host's default [motion.qp] safety distance (m) and the gate's margin (m).
SAFETY_DISTANCE = 0.0025
MARGIN = 0.002


def run(step: ctbot.TeleopStep, twist, cycles: int, **kw) -> list:
    return [step.step(twist, **kw) for _ in range(cycles)]


@pytest.mark.parametrize("solver", SOLVERS)
def test_a_free_space_twist_is_tracked(model, scene, solver):
    step = ctbot.TeleopStep(scene, solver=solver)
    tip0 = model.fk(step.q)[:3, 3]
    # 1 s at 10 mm/s along -x from q = 0: the tip stays farther than 20 mm from anything.
    results = run(step, [-0.01, 0, 0, 0, 0, 0], 400)
    d = model.fk(step.q)[:3, 3] - tip0
    assert 0.0095 < -d[0] <= 0.01 + 1e-9
    assert np.hypot(d[1], d[2]) < 1e-5
    assert all(r.clearance > 0.02 for r in results)
    assert all(r.dampers == 0 for r in results)
    assert not any(r.gate_refused for r in results)
    if solver == "qp":
        assert all(r.level == "full" and r.solves == 1 and r.iterations > 0 for r in results)
    else:
        assert all(r.level is None and r.iterations == 0 for r in results)
    # The velocities are the configuration's rate.
    r = results[-1]
    assert np.allclose(r.qdot * step.dt, r.q - results[-2].q, atol=1e-12)


def test_the_qp_and_dls_steps_track_the_same_free_space_line(model, scene):
    tips = {}
    for solver in SOLVERS:
        step = ctbot.TeleopStep(scene, solver=solver)
        run(step, [-0.01, 0, 0, 0, 0, 0], 400)
        tips[solver] = model.fk(step.q)[:3, 3]
    assert np.linalg.norm(tips["qp"] - tips["dls"]) < 5e-4


@pytest.mark.parametrize("solver", SOLVERS)
def test_a_push_into_the_bore_wall_slows_to_zero_and_keeps_its_distance(model, scene, solver):
    step = ctbot.TeleopStep(scene, solver=solver)
    results = run(step, [-0.01, 0, 0, 0, 0, 0], 3000)
    clearances = np.array([r.clearance for r in results])
    for r in results:
        assert scene.check(r.q, margin=MARGIN) is None
    if solver == "qp":
        # The dampers hold the safety distance: the gate is never needed.
        assert clearances.min() >= SAFETY_DISTANCE - 1e-4
        assert step.gate_refusals == 0
        assert results[-1].dampers > 0
    else:
        assert clearances.min() >= MARGIN
    # It came close to the wall (from 30 mm) and stays there.
    assert clearances[-1] < 0.004
    if solver == "qp":
        # The part at the wall is held at the safety distance while the rest of the
        # command is executed: the arm turns so that the tip keeps some of the motion.
        assert results[-1].status in ("slide_along_obstacle", "halt_for_collision")
        assert results[-1].constraint.startswith("obstacle ") and results[-1].constraint.endswith(" - bore")
        assert abs(clearances[-1] - clearances[-101]) < 1e-4
    else:
        tip_speed = np.linalg.norm(
            model.fk(results[-1].q)[:3, 3] - model.fk(results[-101].q)[:3, 3]
        ) / (100 * step.dt)
        assert tip_speed < 5e-4
        assert results[-1].status in ("decelerate_for_collision", "halt_for_collision")


@pytest.mark.parametrize("solver", SOLVERS)
def test_random_streams_stay_within_the_joint_limits_and_never_collide(model, scene, solver):
    rng = np.random.default_rng(7)
    lo, hi = model.lower, model.upper
    step = ctbot.TeleopStep(scene, solver=solver)
    for _ in range(6):
        twist = rng.uniform(-1, 1, 6) * [0.01, 0.01, 0.01, 0.2, 0.2, 0.2]
        steps = int(rng.integers(-3, 4))
        for r in run(step, twist, 60, insert_steps=steps, gamma=float(rng.uniform(0.2, 1))):
            assert np.all(r.q >= lo) and np.all(r.q <= hi)
            assert scene.check(r.q, margin=MARGIN) is None


@pytest.mark.parametrize("solver", SOLVERS)
def test_retraction_stops_at_the_insertion_limit(model, scene, solver):
    step = ctbot.TeleopStep(scene, solver=solver)
    lo = model.lower[6]
    # 0.5 mm per cycle of retraction, longer than the travel to the limit.
    results = run(step, np.zeros(6), 400, insert_steps=-5)
    q7 = np.array([r.q[6] for r in results])
    assert np.all(q7 >= lo)
    assert q7[-1] == pytest.approx(lo, abs=1e-9)
    assert np.all(np.diff(q7) <= 1e-12)


def test_disabled_input_holds_the_command(scene):
    step = ctbot.TeleopStep(scene)
    q0 = step.q
    r = step.step([0.01, 0, 0, 0, 0, 0], enabled=False)
    assert r.status == "idle" and r.level == "idle" and r.solves == 0
    assert np.array_equal(r.q, q0) and np.all(r.qdot == 0)


def test_options_reach_the_step(scene):
    step = ctbot.TeleopStep(
        scene, pivot=True, pivot_offset_m=0.05, qp={"influence_distance_m": 0.03}, dt=0.005
    )
    assert step.solver == "qp" and step.dt == 0.005
    assert "influence_distance_m = 0.03" in step.options_toml()
    assert "pivot = true" in step.options_toml()
    assert step.pivot is not None and step.pivot.shape == (3,)
    assert ctbot.TeleopStep(scene, solver="dls").solver == "dls"
    assert ctbot.TeleopStep(scene, limits={"collision": {"margin_m": 0.004}}).margin == 0.004


@pytest.mark.parametrize(
    "options, key",
    [
        (dict(solver="lbfgs"), "motion.solver"),
        (dict(frame="world"), "motion.frame"),
        (dict(pivt=True), "motion"),
        (dict(qp={"dampin": 1e-6}), "motion.qp"),
        (dict(qp={"damping": "small"}), "motion.qp.damping"),
        (dict(qp={"damping": 0.0}), "motion.qp.damping"),
        (dict(qp={"influence_distance_m": 0.001}), "motion.qp.influence_distance_m"),
        (
            dict(qp={"joint_speed_max": [0.05, 0.05, -0.5, 0.5, 0.5, 0.5, 0.05]}),
            "motion.qp.joint_speed_max[2]",
        ),
        (dict(qp={"joint_acceleration_max": [0.5, 0.5]}), "motion.qp.joint_acceleration_max"),
        (dict(qp={"task": object()}), "motion.qp.task"),
        (dict(limits={"collision": {"margin_m": -1.0}}), "limits.collision.margin_m"),
        (dict(dt=0.0), "dt"),
    ],
)
def test_bad_options_are_refused_naming_the_key(scene, options, key):
    with pytest.raises(ValueError, match=key.replace("[", r"\[").replace("]", r"\]")) as e:
        ctbot.TeleopStep(scene, **options)
    assert isinstance(e.value, ctbot.OptionError)
    assert isinstance(e.value, ctbot.CtbotError)


def test_bad_inputs_are_refused(scene):
    step = ctbot.TeleopStep(scene)
    with pytest.raises(ctbot.InvalidInputError, match="twist"):
        step.step([0.0, 0.0, 0.0])
    with pytest.raises(ctbot.InvalidInputError, match="twist"):
        step.step([np.nan, 0, 0, 0, 0, 0])
    with pytest.raises(ctbot.InvalidInputError, match="gamma"):
        step.step(np.zeros(6), gamma=0.0)
    with pytest.raises(ctbot.InvalidInputError, match="q"):
        ctbot.TeleopStep(scene, q=np.zeros(6))


def test_a_task_blocked_by_a_joint_limit_reports_it(model, scene):
    # The frame-6 task has no redundancy: a twist that only q6 makes stops at q6's limit.
    q = np.zeros(7)
    q[5] = model.upper[5] - 1e-3
    step = ctbot.TeleopStep(scene, q, qp={"task": "frame6"})
    twist = model.jacobian(q, point="frame6")[:, 5] * 0.1
    results = run(step, twist, 200)
    assert step.q[5] <= model.upper[5]
    assert step.q[5] == pytest.approx(model.upper[5], abs=1e-6)
    # The part of the twist the other joints can make is still made; q6's part is
    # dropped, and the step says which limit dropped it.
    assert results[-1].scale < 0.5
    assert results[-1].status == "joint_bound"
    assert results[-1].constraint == "joint limit q6"


def rotation_vector(r: np.ndarray) -> np.ndarray:
    angle = np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))
    if angle < 1e-12:
        return np.zeros(3)
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    return angle / (2 * np.sin(angle)) * axis


def test_a_frame6_alignment_through_a_joint_limit_converges(model, scene):
    # The demo's pre-insertion pose (q6 0.3 mrad below its upper limit) is the goal; the
    # start is off by 5 mm on q1 and 20 / 30 mrad on q3 / q4. A proportional alignment
    # drives q6 to its limit within a few cycles; the frame-6 task has no redundancy, so
    # q6's part of the error is dropped there while the other joints go on, until q6 can
    # come back off the limit. (With one scale for the whole task it stalled at 7 mm.)
    goal_q = np.array([-0.116787, -0.081932, -0.081948, -0.137177, 0.740275, 0.871659, 0.002])
    goal = model.fk_all(goal_q)[5]
    q0 = goal_q + [0.005, 0, -0.02, 0.03, 0, 0, 0]
    step = ctbot.TeleopStep(scene, q0, qp={"task": "frame6"})
    constraints = []
    for _ in range(1500):
        f6 = model.fk_all(step.q)[5]
        err = np.r_[goal[:3, 3] - f6[:3, 3], rotation_vector(goal[:3, :3] @ f6[:3, :3].T)]
        r = step.step(err * 3.0)
        constraints.append(r.constraint)
    assert constraints[4] == "joint limit q6", constraints[:20]
    assert np.linalg.norm(err[:3]) < 1e-6 and np.linalg.norm(err[3:]) < 1e-5, err
    assert step.q[5] == pytest.approx(goal_q[5], abs=1e-6)
    assert step.gate_refusals == 0
