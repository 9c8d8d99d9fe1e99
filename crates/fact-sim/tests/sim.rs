//! The simulator's contract: every task builds and resets, episodes are deterministic, the
//! controller tracks free-space targets, the wrist sensor reads the tool's weight, bad input is
//! refused clearly.

use fact_core::{ForceWindow, HISTORY_LEN, TaskId};
use fact_sim::{Env, EnvConfig, STATE_DIM, SimError};

fn env(task: TaskId, cameras: bool) -> Env {
    Env::new(
        task,
        EnvConfig {
            cameras,
            image_size: 32,
            ..Default::default()
        },
    )
    .unwrap()
}

/// The controller's own tracking, on an arm without joint friction or encoder noise (the
/// realistic arm's tracking is in `mechanics.rs`).
fn ideal_env(task: TaskId) -> Env {
    Env::new(
        task,
        EnvConfig {
            cameras: false,
            image_size: 32,
            arm: fact_sim::robot::ArmConfig::ideal(),
            ..Default::default()
        },
    )
    .unwrap()
}

#[test]
fn every_task_resets_with_the_observation_shapes() {
    for task in TaskId::ALL {
        let mut e = env(task, true);
        let obs = e.reset(3).unwrap();
        assert_eq!(obs.images.len(), 2, "{task}");
        for (k, img) in obs.images.iter().enumerate() {
            assert_eq!(
                (img.height, img.width, img.rgb.len()),
                (32, 32, 32 * 32 * 3),
                "{task}"
            );
            let distinct: std::collections::BTreeSet<&[u8]> = img.rgb.chunks(3).collect();
            eprintln!("{task} camera {k}: {} colours", distinct.len());
            assert!(distinct.len() >= 3, "{task} camera {k}: a flat image");
        }
        assert_eq!(obs.state.len(), STATE_DIM);
        assert_eq!(obs.wrench.0.len(), ForceWindow::LEN);
        assert_eq!(obs.history.len(), HISTORY_LEN);
        assert_eq!(obs.instruction, task.instruction());
        let goal = e.goal().unwrap();
        // The target lies in the paper's 32 x 20 cm area.
        assert!(
            (0.39..=0.61).contains(&goal.entry[0]) && goal.entry[1].abs() <= 0.22,
            "{task}: {goal:?}"
        );
        // The tool starts above its target, home within the 5 cm cube.
        assert!(
            (0.425..=0.475).contains(&(obs.state[0] as f64)),
            "{task}: {:?}",
            &obs.state[..3]
        );
        assert!(obs.state[2] as f64 > goal.entry[2] + 0.05);
    }
}

#[test]
fn same_seed_same_episode() {
    let run = |seed: u64| {
        let mut e = env(TaskId::Plug, true);
        let mut out = vec![e.reset(seed).unwrap()];
        for i in 0..12 {
            let a = [0.002 * (i as f32).sin(), 0.001, -0.003, 0.0, 0.0, 0.01, 0.0];
            out.push(e.step(&a).unwrap().0);
        }
        out
    };
    let a = run(7);
    assert_eq!(a, run(7));
    assert_ne!(a[0].state, run(8)[0].state);
}

#[test]
fn the_controller_tracks_a_free_space_target_within_a_millimetre() {
    let mut e = env(TaskId::Button, false);
    let obs = e.reset(1).unwrap();
    let start = [
        obs.state[0] as f64,
        obs.state[1] as f64,
        obs.state[2] as f64,
    ];
    // 10 steps of (2, -1, 1.5) mm: 2 cm, 1 cm and 1.5 cm in total, then hold.
    let step = [0.002f32, -0.001, 0.0015];
    let mut last = obs;
    for _ in 0..10 {
        last = e
            .step(&[step[0], step[1], step[2], 0.0, 0.0, 0.0])
            .unwrap()
            .0;
    }
    let _ = last;
    for _ in 0..15 {
        e.step(&[0.0; 6]).unwrap();
    }
    let (p, reference) = e.tcp_and_reference().unwrap();
    let err = ((p[0] - reference[0]).powi(2)
        + (p[1] - reference[1]).powi(2)
        + (p[2] - reference[2]).powi(2))
    .sqrt();
    assert!(err < 0.001, "tracking error {err} m");
    let moved = [p[0] - start[0], p[1] - start[1], p[2] - start[2]];
    for k in 0..3 {
        let want = 10.0 * step[k] as f64;
        assert!(
            (moved[k] - want).abs() < 0.012,
            "axis {k}: moved {} for {want}",
            moved[k]
        );
    }
}

#[test]
fn the_sensor_reads_the_tool_weight_at_rest() {
    for task in [TaskId::Plug, TaskId::Erase] {
        let mut e = env(task, false);
        e.reset(2).unwrap();
        e.idle(0.2).unwrap();
        let w = e.true_wrench().unwrap();
        let r = e.sensor_frame().unwrap();
        // The sensor holds the tool up: in world the force on the tool points up with m g.
        let fz_world = r[6] * w[0] + r[7] * w[1] + r[8] * w[2];
        let mg = e.tool_mass().unwrap() * 9.81;
        assert!(
            (fz_world - mg).abs() < 0.02 * mg,
            "{task}: {fz_world} vs m g = {mg}"
        );
        // After the tare the reported window is near zero.
        let win = e.window().unwrap();
        let m = win.mean();
        assert!(m[..3].iter().all(|v| v.abs() < 0.15), "{task}: {m:?}");
    }
}

#[test]
fn bad_actions_and_misuse_are_refused() {
    let mut e = env(TaskId::Key, false);
    assert!(matches!(e.step(&[0.0; 6]), Err(SimError::State(_))));
    e.reset(0).unwrap();
    let err = e.step(&[0.0; 3]).unwrap_err().to_string();
    assert!(err.contains("6"), "{err}");
    let err = e
        .step(&[0.0, f32::NAN, 0.0, 0.0, 0.0, 0.0])
        .unwrap_err()
        .to_string();
    assert!(err.contains("value 1"), "{err}");
    let bad = Env::new(
        TaskId::Key,
        EnvConfig {
            image_size: 2,
            ..Default::default()
        },
    );
    assert!(bad.err().unwrap().to_string().contains("image_size"));
}

#[test]
fn the_tool_follows_its_reference_while_moving() {
    // 30 mm/s along each axis in turn: the tool stays within half a millimetre of the
    // reference at every policy step, and each step moves about the commanded 2 mm (a stop at
    // every 15 Hz boundary, or a tool running ahead of its reference, breaks both).
    for axis in 0..3 {
        let mut e = ideal_env(TaskId::Button);
        let obs = e.reset(4).unwrap();
        let start = obs.state[axis] as f64;
        let mut a = [0.0f32; 6];
        a[axis] = if axis == 2 { 0.002 } else { -0.002 };
        for i in 0..15 {
            e.step(&a).unwrap();
            let (p, r) = e.tcp_and_reference().unwrap();
            let err =
                ((p[0] - r[0]).powi(2) + (p[1] - r[1]).powi(2) + (p[2] - r[2]).powi(2)).sqrt();
            assert!(
                err < 0.0005,
                "axis {axis} step {i}: {err} m from the reference"
            );
        }
        let (p, _) = e.tcp_and_reference().unwrap();
        let moved = (p[axis] - start).abs();
        assert!(
            (0.026..0.031).contains(&moved),
            "axis {axis}: moved {moved} m for 30 mm commanded"
        );
    }
}

#[test]
fn every_demonstrator_solves_its_task() {
    for task in TaskId::ALL {
        let mut e = env(task, false);
        for seed in [11, 12] {
            let mut obs = e.reset(seed).unwrap();
            let mut demonstrator = fact_sim::demonstrator_for(task, seed);
            let status = loop {
                let goal = e.goal().unwrap().clone();
                let (o, st) = e.step(&demonstrator.act(&obs, &goal)).unwrap();
                // The state's quaternion is continuous: q and -q are the same rotation, and the
                // tool pointing down (w = 0) must not flip between them from step to step.
                let jump: f32 = (3..7).map(|k| (o.state[k] - obs.state[k]).abs()).sum();
                assert!(
                    jump < 0.1 && o.state[4] > 0.9,
                    "{task} seed {seed}: quaternion {:?} -> {:?}",
                    &obs.state[3..7],
                    &o.state[3..7]
                );
                obs = o;
                if st.done() {
                    break st;
                }
            };
            let info = e.info().unwrap();
            assert_eq!(
                status,
                fact_sim::Status::Success,
                "{task} seed {seed}: {info:?}"
            );
            assert!(
                info.contact_onset.is_some() && info.time < 30.0,
                "{task}: {info:?}"
            );
        }
    }
}

/// One step of a demonstration: the executed action and what the demonstrator meant.
type DemoStep = ([f32; 7], Option<[f32; 7]>);

/// One demonstration, step by step, and how it ended.
fn demonstration(
    e: &mut Env,
    task: TaskId,
    seed: u64,
    slips: bool,
) -> (Vec<DemoStep>, fact_sim::Status) {
    let mut obs = e.reset(seed).unwrap();
    let mut demonstrator = if slips {
        fact_sim::demonstrator_for(task, seed)
    } else {
        fact_sim::plain_demonstrator_for(task, seed)
    };
    let mut steps = Vec::new();
    loop {
        let goal = e.goal().unwrap().clone();
        let a = demonstrator.act(&obs, &goal);
        steps.push((a, demonstrator.intended()));
        let (o, st) = e.step(&a).unwrap();
        obs = o;
        if st.done() {
            return (steps, st);
        }
    }
}

#[test]
fn a_slip_executes_a_lift_while_the_push_it_meant_is_recorded() {
    for task in [TaskId::Key, TaskId::Button] {
        let mut e = env(task, false);
        let mut found = 0;
        for seed in 0..12 {
            let (steps, status) = demonstration(&mut e, task, seed, true);
            let slip: Vec<usize> = (0..steps.len()).filter(|&i| steps[i].1.is_some()).collect();
            if slip.is_empty() {
                continue;
            }
            found += 1;
            // One contiguous slip, lifting, then still: 3 to 13 steps on the button, one of
            // each on the key (its lock jams on a let-go of 0.3 s, so its slip is a dip in the
            // push); what was meant is a push (down), never the lift.
            assert_eq!(
                slip.last().unwrap() - slip[0] + 1,
                slip.len(),
                "{task} {seed}"
            );
            let lengths = if task == TaskId::Key { 2..=2 } else { 3..=13 };
            assert!(
                lengths.contains(&slip.len()),
                "{task} {seed}: {}",
                slip.len()
            );
            assert!(
                steps[slip[0]].0[2] > 0.0,
                "{task} {seed}: the slip starts lifting"
            );
            for &i in &slip {
                let (done, meant) = steps[i];
                assert!(done[2] >= 0.0, "{task} {seed} step {i}: executed {done:?}");
                assert!(
                    meant.unwrap()[2] < 0.0,
                    "{task} {seed} step {i}: meant {meant:?}"
                );
            }
            assert_eq!(status, fact_sim::Status::Success, "{task} seed {seed}");
            // Without slips the same seed is the same demonstrator up to the slip.
            let (plain, _) = demonstration(&mut e, task, seed, false);
            assert!(plain.iter().all(|s| s.1.is_none()), "{task} {seed}");
            assert_eq!(
                plain[..slip[0]].iter().map(|s| s.0).collect::<Vec<_>>(),
                steps[..slip[0]].iter().map(|s| s.0).collect::<Vec<_>>(),
                "{task} {seed}"
            );
        }
        // Half of the episodes slip (fact_sim::SLIP_SHARE); twelve seeds hold some.
        assert!((2..=10).contains(&found), "{task}: {found} of 12 slipped");
    }
}

#[test]
fn the_tool_keeps_its_orientation_without_rotation_commands() {
    let mut e = ideal_env(TaskId::Key);
    e.reset(5).unwrap();
    let r0 = e.sensor_frame().unwrap();
    for i in 0..60 {
        let s = (i as f32 * 0.3).sin();
        e.step(&[0.004 * s, -0.003, -0.001 * s, 0.0, 0.0, 0.0])
            .unwrap();
    }
    for _ in 0..10 {
        e.step(&[0.0; 6]).unwrap();
    }
    let r = e.sensor_frame().unwrap();
    // Angle of r0^T r.
    let tr: f64 = (0..3)
        .map(|k| (0..3).map(|j| r0[3 * j + k] * r[3 * j + k]).sum::<f64>())
        .sum();
    let angle = ((tr - 1.0) * 0.5).clamp(-1.0, 1.0).acos();
    assert!(angle < 0.005, "the tool turned {angle} rad");
}

/// The real-time interface (command, 1 kHz ticks, 15 Hz capture) is the same simulator as the
/// 15 Hz step: driving it tick by tick on the step's schedule gives the same observations, bit
/// for bit.
#[test]
fn ticking_at_1khz_reproduces_the_15hz_step() {
    let actions: Vec<[f32; 7]> = (0..10)
        .map(|i| {
            [
                0.003 * (i as f32).cos(),
                -0.001,
                -0.004,
                0.0,
                0.01,
                0.0,
                0.0,
            ]
        })
        .collect();
    let mut stepped = env(TaskId::Plug, true);
    let mut ticked = env(TaskId::Plug, true);
    assert_eq!(stepped.reset(5).unwrap(), ticked.reset(5).unwrap());
    let mut physics = 0u64;
    for (i, a) in actions.iter().enumerate() {
        let (obs, st) = stepped.step(a).unwrap();
        let end = ((i as u64 + 1) as f64 * 1000.0 / 15.0).round() as u64;
        ticked.command(a, (end - physics) as f64 / 1000.0).unwrap();
        let mut tick_status = None;
        while physics < end {
            tick_status = Some(ticked.tick().unwrap());
            physics += 1;
        }
        assert_eq!(tick_status, Some(st), "step {i}");
        assert_eq!(ticked.capture().unwrap(), obs, "step {i}");
    }
    assert_eq!(stepped.info(), ticked.info());
    // A hold keeps the measured pose.
    ticked.hold().unwrap();
    let before = ticked.tcp_and_reference().unwrap().0;
    for _ in 0..200 {
        ticked.tick().unwrap();
    }
    let after = ticked.tcp_and_reference().unwrap().0;
    let moved = (0..3)
        .map(|k| (after[k] - before[k]).powi(2))
        .sum::<f64>()
        .sqrt();
    assert!(moved < 2e-3, "moved {moved} m while holding");
    assert!(matches!(
        ticked.command(&[0.0; 3], 0.1),
        Err(SimError::Action(_))
    ));
    assert!(matches!(
        ticked.command(&[0.0; 7], 0.0),
        Err(SimError::Action(_))
    ));
}

fn framed_env(task: TaskId, frame: fact_sim::ActionFrame) -> Env {
    Env::new(
        task,
        EnvConfig {
            cameras: false,
            image_size: 32,
            control: fact_sim::ControlConfig {
                action_frame: frame,
                ..Default::default()
            },
            ..Default::default()
        },
    )
    .unwrap()
}

/// A demonstration's tool positions (m) and how it ended, its measured-frame commands expressed
/// in the environment's frame.
fn framed_demonstration(e: &mut Env, task: TaskId, seed: u64) -> (Vec<[f32; 3]>, fact_sim::Status) {
    let mut obs = e.reset(seed).unwrap();
    let mut demonstrator = fact_sim::demonstrator_for(task, seed);
    let mut path = Vec::new();
    loop {
        let goal = e.goal().unwrap().clone();
        let mut a = demonstrator.act(&obs, &goal);
        e.from_measured(&mut a).unwrap();
        let (o, st) = e.step(&a).unwrap();
        path.push([o.state[0], o.state[1], o.state[2]]);
        obs = o;
        if st.done() {
            return (path, st);
        }
    }
}

#[test]
fn the_reference_frame_executes_a_demonstration_as_the_measured_frame_does() {
    use fact_sim::ActionFrame::{Measured, Reference};
    for task in [TaskId::Key, TaskId::Button, TaskId::Plug] {
        let (a, sa) = framed_demonstration(&mut framed_env(task, Measured), task, 11);
        let (b, sb) = framed_demonstration(&mut framed_env(task, Reference), task, 11);
        assert_eq!(
            (sa, sb),
            (fact_sim::Status::Success, fact_sim::Status::Success),
            "{task}"
        );
        // The commands differ only by the f32 rounding of their conversion; contact amplifies
        // that to some 0.04 mm, and the release can fall a step apart (the click is a
        // threshold), so the paths are compared up to the last ten steps.
        let n = a.len().min(b.len()).saturating_sub(10);
        let worst = a[..n]
            .iter()
            .zip(&b[..n])
            .flat_map(|(p, q)| (0..3).map(move |k| (p[k] - q[k]).abs()))
            .fold(0.0f32, f32::max);
        assert!(worst < 2e-4, "{task}: paths {worst} m apart");
        assert!(
            a.len().abs_diff(b.len()) <= 3,
            "{task}: {} and {} steps",
            a.len(),
            b.len()
        );
    }
}

#[test]
fn a_zero_action_holds_a_push_in_the_reference_frame_and_lets_go_in_the_measured_one() {
    use fact_sim::ActionFrame::{Measured, Reference};
    let push = |frame| {
        let mut e = framed_env(TaskId::Erase, frame);
        e.reset(5).unwrap();
        // Down until the board is felt, then 2 mm further (about 3 N at 1.5 kN/m).
        let mut steps = 0;
        while e.info().unwrap().contact_force < 0.5 {
            e.step(&[0.0, 0.0, -0.004, 0.0, 0.0, 0.0]).unwrap();
            steps += 1;
            assert!(steps < 100, "{frame}: no contact");
        }
        let mut down = [0.0, 0.0, -0.002, 0.0, 0.0, 0.0, 0.0];
        e.from_measured(&mut down).unwrap();
        e.step(&down).unwrap();
        for _ in 0..10 {
            e.step(&[0.0; 6]).unwrap();
        }
        e.info().unwrap().contact_force
    };
    let (held, released) = (push(Reference), push(Measured));
    assert!(
        held > 1.5,
        "reference frame: {held} N after ten zero actions"
    );
    assert!(
        released < 0.5,
        "measured frame: {released} N after ten zero actions"
    );
}

#[test]
fn action_frames_parse_and_bad_names_are_refused() {
    use fact_sim::ActionFrame;
    for f in [ActionFrame::Measured, ActionFrame::Reference] {
        assert_eq!(f.name().parse::<ActionFrame>().unwrap(), f);
    }
    let err = "target".parse::<ActionFrame>().unwrap_err().to_string();
    assert!(
        err.contains("action_frame") && err.contains("target"),
        "{err}"
    );
}
