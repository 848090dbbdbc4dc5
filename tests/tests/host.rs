//! System tests of the teleoperation host: the real board daemon with its mock FPGA on
//! loopback, the real collision scene of the MIRD phantom, the real loop.

use collision::scene::Scene;
use kinematics::{JointVector, RobotModel, Vector3, fk_tip};
use proptest::prelude::*;
use std::sync::atomic::AtomicBool;
use std::sync::{Arc, OnceLock};
use teleop_core::gate::SceneGate;
use teleop_core::qp::Solver;
use teleop_core::teleop::{CycleInput, Gate, MotionStatus, Teleop, TeleopParams};
use teleop_host::app;
use teleop_host::config::Config;
use teleop_host::demo::{Phase, PlanOptions, RUL_TARGET, plan_biopsy};

fn scene() -> Arc<Scene> {
    static S: OnceLock<Arc<Scene>> = OnceLock::new();
    S.get_or_init(|| app::build_scene(&Config::default()).expect("scene"))
        .clone()
}

/// The demo's operator finished, the tip (measured encoders) ends within 0.5 mm of the
/// target at the planned depth, no commanded configuration came below the 2 mm margin, and
/// the board ends disarmed without a fault.
fn assert_reached(o: &app::DemoOutcome) {
    assert!(
        o.pilot.phases.iter().any(|(p, _)| *p == Phase::Done),
        "{:?}",
        o.pilot.phases
    );
    let err = o
        .pilot
        .tip_error
        .expect("the operator reached the dwell phase");
    assert!(err < 0.5e-3, "tip error {err} m");
    let depth = o.pilot.depth.expect("needle in the patient");
    assert!(
        (depth - o.plan.depth).abs() < 1e-3,
        "depth {depth} vs planned {}",
        o.plan.depth
    );
    let (clearance, pair) = o.session.min_clearance.clone().expect("the loop commanded");
    assert!(clearance >= 0.002 - 1e-9, "clearance {clearance} ({pair})");
    assert_eq!(o.session.board_state, Some(protocol::State::Disabled));
    assert_eq!(o.session.board_fault, Some(protocol::FaultCode::None));
    assert!(o.session.faults.is_empty(), "{:?}", o.session.faults);
}

/// The scripted biopsy through the real daemon reaches the target within 0.5 mm
/// (measured encoders), never comes closer than the margin, ends disarmed without a
/// fault, and its recording replays to the same commanded joints.
#[test]
fn scripted_biopsy_reaches_the_target_and_replays() {
    let dir = std::env::temp_dir().join(format!("ctbot-host-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let path = dir.join("demo.mcap");
    let cfg = Config::default();
    let o = app::run_demo(
        &cfg,
        Some(path.clone()),
        false,
        Arc::new(AtomicBool::new(false)),
    )
    .expect("demo");
    assert_reached(&o);
    assert!(o.session.latency.count() > 0);
    let r = app::replay(&cfg, &path).expect("replay");
    assert!(r.cycles > 1000);
    assert!(
        r.max_difference < 1e-9,
        "replay differs by {}",
        r.max_difference
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// The scripted biopsy with the QP step (`motion.solver = "qp"`, the needle task): the
/// operator aligns the needle line, inserts with the keys and finishes; the tip ends within
/// 0.5 mm of the target at the planned depth (the arm holds while only q7 moves), no
/// commanded configuration comes below the margin, the gate refuses no step, and the
/// board ends disarmed without a fault.
#[test]
fn scripted_biopsy_with_the_qp_step_reaches_the_target() {
    let mut cfg = Config::default();
    cfg.motion.solver = Solver::Qp;
    let o = app::run_demo(&cfg, None, false, Arc::new(AtomicBool::new(false))).expect("demo");
    assert_reached(&o);
    assert_eq!(o.session.gate_refusals, 0);
}

fn start_near_bore() -> JointVector {
    JointVector::from_column_slice(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 12, .. ProptestConfig::default() })]
    /// Random input streams (full-scale pushes in random directions, held for random
    /// times) never make the loop command a configuration the scene refuses.
    #[test]
    fn random_input_never_commands_a_collision(
        pushes in proptest::collection::vec((proptest::array::uniform6(-1.0f64..1.0), 20usize..400, -1i32..=1), 4..10)
    ) {
        let model = RobotModel::paper();
        let mut gate = SceneGate::new(scene(), 0.002);
        let params = TeleopParams { max_speed: 0.05, max_angular_speed: 0.5, ..TeleopParams::default() };
        let mut t = Teleop::new(model, params, start_near_bore());
        prop_assert!(!gate.clearance(t.q()).collides);
        for (dir, cycles, ins) in pushes {
            let twist = [dir[0] * 0.05, dir[1] * 0.05, dir[2] * 0.05, dir[3] * 0.5, dir[4] * 0.5, dir[5] * 0.5];
            for _ in 0..cycles {
                let out = t.cycle(&CycleInput { twist, gamma: 1.0, insert_steps: ins * 5, enabled: true }, &mut gate);
                prop_assert!(model.within_limits(&out.q));
                prop_assert!(gate.scene().check(&out.q, 0.002).is_ok(), "commanded a colliding configuration: {:?}", out);
            }
        }
    }
}

/// With the needle in the lung, sideways and rotational input moves the tip only along
/// the needle axis, and insertion moves it along the axis.
#[test]
fn insertion_lock_holds_in_the_patient() {
    let model = RobotModel::paper();
    let sc = scene();
    let plan = plan_biopsy(
        &sc,
        &model,
        &Vector3::from(RUL_TARGET),
        &PlanOptions::default(),
    )
    .expect("plan");
    let mut q = plan.q_pre;
    q[6] = plan.q7_target - 0.02; // 2 cm short of the target: inside the lung
    let mut gate = SceneGate::new(sc.clone(), 0.002);
    let c = gate.clearance(&q);
    assert!(
        c.needle_depth.is_some_and(|d| d > 0.03),
        "needle inside: {c:?}"
    );
    assert!(!c.collides);
    let mut t = Teleop::new(model, TeleopParams::default(), q);
    let tip0 = fk_tip(&model, &q);
    let axis = tip0.rotation.matrix().column(2).into_owned();
    let mut inserts = 0;
    for k in 0..600u32 {
        let ins = if k % 4 == 0 && inserts < 150 {
            inserts += 1;
            1
        } else {
            0
        };
        let twist = [0.01 * (k as f64 * 0.1).sin(), -0.01, 0.008, 0.2, -0.2, 0.1];
        let out = t.cycle(
            &CycleInput {
                twist,
                gamma: 1.0,
                insert_steps: ins,
                enabled: true,
            },
            &mut gate,
        );
        // The lock is geometric; near the ribs the collision scaling may also slow it.
        assert!(
            matches!(
                out.status,
                MotionStatus::InsertionLocked
                    | MotionStatus::DecelerateForCollision
                    | MotionStatus::HaltForCollision
            ),
            "cycle {k}: {:?}",
            out.status
        );
        let tip = fk_tip(&model, &out.q);
        let d = tip.translation.vector - tip0.translation.vector;
        let lateral = (d - axis * d.dot(&axis)).norm();
        assert!(lateral < 5e-6, "sideways {lateral} m at cycle {k}");
        assert!(tip.rotation.matrix().column(2).into_owned().angle(&axis) < 1e-5);
        assert!(gate.scene().check(&out.q, 0.002).is_ok());
    }
    // 150 steps of 0.1 mm were asked for; near the ribs (3-4 mm from the needle path) the
    // collision scaling slows the insertion, so less than 15 mm is done in 600 cycles.
    assert!(t.q()[6] > q[6] + 0.005, "inserted {} m", t.q()[6] - q[6]);
    assert!(t.q()[6] <= q[6] + 0.015 + 1e-12);
}

/// A TCP forwarder between the host and the board that the test can cut, to drop the
/// link without either end closing it cleanly.
struct Proxy {
    addr: String,
    cut: Arc<AtomicBool>,
    down_until: Arc<std::sync::Mutex<Option<std::time::Instant>>>,
}

impl Proxy {
    fn start(target: String) -> Proxy {
        use std::io::{Read, Write};
        use std::net::{TcpListener, TcpStream};
        let listener = TcpListener::bind("127.0.0.1:0").expect("bind");
        let addr = listener.local_addr().expect("addr").to_string();
        let cut = Arc::new(AtomicBool::new(false));
        let c = cut.clone();
        let down_until = Arc::new(std::sync::Mutex::new(None::<std::time::Instant>));
        let down = down_until.clone();
        std::thread::spawn(move || {
            for conn in listener.incoming() {
                let Ok(host) = conn else { continue };
                // While the cable is "pulled", connections are dropped at once.
                if down
                    .lock()
                    .expect("lock")
                    .is_some_and(|u| std::time::Instant::now() < u)
                {
                    drop(host);
                    continue;
                }
                let Ok(board) = TcpStream::connect(&target) else {
                    continue;
                };
                c.store(false, std::sync::atomic::Ordering::SeqCst);
                for (mut from, mut to) in [
                    (
                        host.try_clone().expect("clone"),
                        board.try_clone().expect("clone"),
                    ),
                    (board, host),
                ] {
                    let c = c.clone();
                    std::thread::spawn(move || {
                        let _ = from.set_read_timeout(Some(std::time::Duration::from_millis(20)));
                        let mut buf = [0u8; 4096];
                        while !c.load(std::sync::atomic::Ordering::SeqCst) {
                            match from.read(&mut buf) {
                                Ok(0) => break,
                                Ok(n) => {
                                    if to.write_all(&buf[..n]).is_err() {
                                        break;
                                    }
                                }
                                Err(e)
                                    if matches!(
                                        e.kind(),
                                        std::io::ErrorKind::WouldBlock
                                            | std::io::ErrorKind::TimedOut
                                    ) => {}
                                Err(_) => break,
                            }
                        }
                        let _ = from.shutdown(std::net::Shutdown::Both);
                        let _ = to.shutdown(std::net::Shutdown::Both);
                    });
                }
            }
        });
        Proxy {
            addr,
            cut,
            down_until,
        }
    }

    /// Cuts the connection and refuses new ones for `down`.
    fn cut(&self, down: std::time::Duration) {
        *self.down_until.lock().expect("lock") = Some(std::time::Instant::now() + down);
        self.cut.store(true, std::sync::atomic::Ordering::SeqCst);
    }
}

/// The link drops while the robot moves: the board latches a communication fault with
/// the drives off and PWM zero, positions are kept, and the host's link reports the loss
/// and reconnects with backoff.
#[test]
fn link_drop_stops_the_robot_and_the_host_reconnects() {
    use std::time::{Duration, Instant};
    use teleop_host::link::{Link, LinkCommand, LinkEvent};
    let key = app::random_key().expect("random key");
    let board = app::start_sim_board(&key).expect("board");
    let proxy = Proxy::start(board.local_addr().to_string());
    let mut opts = app::settings(&Config::default())
        .expect("settings")
        .link_options(proxy.addr.clone(), key);
    opts.reconnect_initial = Duration::from_millis(50);
    let mut link = Link::start(opts);
    fn wait_for(link: &mut Link, pred: &dyn Fn(&LinkEvent) -> bool, secs: f64) -> bool {
        let until = Instant::now() + Duration::from_secs_f64(secs);
        while Instant::now() < until {
            if link.poll().events.iter().any(pred) {
                return true;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        false
    }
    assert!(
        wait_for(&mut link, &|e| matches!(e, LinkEvent::Connected(_)), 10.0),
        "connected"
    );
    link.send(LinkCommand::Arm);
    assert!(
        wait_for(
            &mut link,
            &|e| matches!(e, LinkEvent::Done(LinkCommand::Arm)),
            10.0
        ),
        "armed"
    );
    // Move axis 0 for half a second.
    for k in 0..200i64 {
        let mut counts = [0i64; 8];
        counts[0] = k * 40;
        link.send(LinkCommand::Setpoints {
            seq: k as u64 + 1,
            counts,
        });
        std::thread::sleep(Duration::from_millis(2));
    }
    let before = board.status().status;
    assert_eq!(before.state, protocol::State::Active);
    assert!(before.position[0] > 1000, "moved: {:?}", before.position);
    proxy.cut(Duration::from_millis(1500));
    let t_cut = Instant::now();
    let fault = loop {
        let s = board.status().status;
        if s.state == protocol::State::Fault {
            break s;
        }
        assert!(
            t_cut.elapsed() < Duration::from_secs(5),
            "no fault after the link drop: {s:?}"
        );
        std::thread::sleep(Duration::from_millis(2));
    };
    assert_eq!(fault.fault, protocol::FaultCode::CommTimeout);
    assert!(!fault.outputs_enabled);
    assert_eq!(fault.pwm, [0; 8]);
    assert!(
        fault.position[0] > 1000,
        "position kept: {:?}",
        fault.position
    );
    assert!(
        wait_for(&mut link, &|e| matches!(e, LinkEvent::Disconnected(_)), 5.0),
        "the host saw the loss"
    );
    assert!(
        wait_for(&mut link, &|e| matches!(e, LinkEvent::Connected(_)), 10.0),
        "the host reconnected"
    );
    link.shutdown();
}

/// Mirror mode against a board (here the simulated one): the loop commands the board from
/// a scripted input, the measured joints follow, and the divergence between the
/// commanded and the measured tip stays small and is reported.
#[test]
fn mirror_mode_tracks_the_board() {
    use teleop_host::input::InputGuard;
    use teleop_host::input::guard::DeadmanSource;
    use teleop_host::input::script::{ScriptPlayer, parse_script};
    use teleop_host::session::{self, Mode, MultiDriver};
    let cfg = Config::default();
    let key = app::random_key().expect("random key");
    let board = app::start_sim_board(&key).expect("board");
    let settings = app::settings(&cfg).expect("settings");
    let link = settings.link_options(board.local_addr().to_string(), key);
    let opts = app::session_options(
        &settings,
        scene(),
        link,
        app::SessionRun {
            mode: Mode::Mirror,
            record: None,
            auto_arm: true,
            max_duration: 3.0,
            print_status: false,
            stop: Arc::new(AtomicBool::new(false)),
        },
    );
    let script = parse_script(
        "0.3 motion 0 0.6 0 0 0 0\n1.8 motion 0 0.61 0 0 0 0\n2.2 motion 0 0 0 0 0 0\n",
    )
    .expect("script");
    let mut driver = MultiDriver::new(vec![Box::new(ScriptPlayer::new(script))], Some(3.0));
    let mut g = settings.guard.clone();
    g.deadman = DeadmanSource::None;
    let r = session::run(opts, &mut driver, InputGuard::new(g)).expect("session");
    assert!(r.faults.is_empty(), "{:?}", r.faults);
    let qm = r.q_meas.expect("measured");
    let model = RobotModel::paper();
    let moved = (fk_tip(&model, &r.q_cmd).translation.vector
        - fk_tip(&model, &JointVector::zeros()).translation.vector)
        .norm();
    assert!(moved > 0.002, "the command moved the tip by {moved} m");
    let end = (fk_tip(&model, &r.q_cmd).translation.vector
        - fk_tip(&model, &qm).translation.vector)
        .norm();
    assert!(
        end < 2e-4,
        "measured tip {end} m from the command at the end"
    );
    assert!(
        r.max_divergence > 0.0 && r.max_divergence < 0.002,
        "divergence {}",
        r.max_divergence
    );
    assert_eq!(r.board_state, Some(protocol::State::Disabled));
}
