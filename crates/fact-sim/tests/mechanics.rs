//! The force-critical mechanics: what the F/T stream shows and the pose does not (the key's
//! seat click, the button's latch click), what breaks a part, the key's one-stroke rule, the
//! arm's joint friction and encoder noise, and the force-free agents' blindness.

use fact_core::{Observation, TaskId, WINDOW_LEN, WRENCH_DIM};
use fact_sim::agents::{AgentSpec, Family, ForceFree, blind};
use fact_sim::robot::ArmConfig;
use fact_sim::{Env, EnvConfig, FailureMode, Status, plain_demonstrator_for};

fn env(task: TaskId, arm: ArmConfig) -> Env {
    Env::new(
        task,
        EnvConfig {
            cameras: false,
            image_size: 16,
            timeout: 30.0,
            arm,
            ..Default::default()
        },
    )
    .unwrap()
}

fn fz(obs: &Observation) -> Vec<f64> {
    (0..WINDOW_LEN)
        .map(|i| obs.wrench.0[i * WRENCH_DIM + 2] as f64)
        .collect()
}

/// Runs the demonstrator on `seed`; returns per step the window's `fz` and the TCP height, and
/// the final status.
fn demonstrate(task: TaskId, seed: u64) -> (Vec<(Vec<f64>, f64)>, Status) {
    let mut e = env(task, ArmConfig::default());
    let mut obs = e.reset(seed).unwrap();
    let mut ex = plain_demonstrator_for(task, seed);
    let mut steps = Vec::new();
    loop {
        let goal = e.goal().unwrap().clone();
        let (o, st) = e.step(&ex.act(&obs, &goal)).unwrap();
        steps.push((fz(&o), o.state[2] as f64));
        obs = o;
        if st.done() {
            return (steps, st);
        }
    }
}

/// A window holds a click when its force falls by more than `drop` (N) from an earlier sample
/// of the same window.
fn has_drop(w: &[f64], drop: f64) -> bool {
    let mut peak = f64::NEG_INFINITY;
    w.iter().any(|&v| {
        peak = peak.max(v);
        peak - v > drop
    })
}

#[test]
fn the_key_seat_is_a_click_in_the_force_stream_not_in_the_pose() {
    for seed in [3, 4] {
        let (steps, st) = demonstrate(TaskId::Key, seed);
        assert_eq!(st, Status::Success, "seed {seed}");
        // Sliding against the tumblers (three steps in a row advancing with the window above
        // 1.5 N throughout), the first window that falls by over 0.4 N is the seat's click (the demonstrator lets go
        // on it).
        let sliding =
            |k: usize| steps[k].0.iter().all(|&v| v > 1.5) && steps[k - 1].1 - steps[k].1 > 0.0001;
        let i = (4..steps.len())
            .find(|&i| (i - 3..i).all(sliding) && has_drop(&steps[i].0, 0.4))
            .unwrap_or_else(|| panic!("seed {seed}: no click in the force stream"));
        // The key moves through the seat as through the tumblers: its advance in the click's
        // step is within 0.2 mm of the step before (no stall, no lurch).
        let before = steps[i - 2].1 - steps[i - 1].1;
        let during = steps[i - 1].1 - steps[i].1;
        assert!(
            before > 0.0001 && (during - before).abs() < 0.0002,
            "seed {seed}: advanced {before} m, then {during} m at the click"
        );
    }
}

#[test]
fn the_button_click_shows_in_the_force_stream_not_in_the_pose() {
    for seed in [5, 6] {
        let (steps, st) = demonstrate(TaskId::Button, seed);
        assert_eq!(st, Status::Success, "seed {seed}");
        // The first window that spans a click (max - min over a quarter of its peak).
        let i = steps
            .iter()
            .position(|(w, _)| {
                let hi = w.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                let lo = w.iter().copied().fold(f64::INFINITY, f64::min);
                hi > 2.0 && hi - lo > 0.25 * hi
            })
            .unwrap_or_else(|| panic!("seed {seed}: no click in the force stream"));
        // In the step of the click the tool moved down by less than 0.3 mm: the pose barely
        // shows it, while a push at that force compresses the sprung housing by millimetres.
        let dz = steps[i - 1].1 - steps[i].1;
        assert!(
            dz < 0.0003,
            "seed {seed}: the pose moved {dz} m at the click"
        );
    }
}

fn push_agent(task: TaskId, offset: f64) -> Status {
    push_agent_beside(task, offset, 0.0)
}

/// [`push_agent`] aiming `beside` metres to the side of the object (y).
fn push_agent_beside(task: TaskId, offset: f64, beside: f64) -> Status {
    let mut e = env(task, ArmConfig::default());
    let seed = 9;
    let mut obs = e.reset(seed).unwrap();
    let spec = AgentSpec {
        family: Family::Time,
        offset,
        param: 6.0,
    };
    let mut agent = ForceFree::new(task, spec, seed, e.config().control.stiffness_pos);
    loop {
        let mut goal = e.goal().unwrap().clone();
        goal.entry[1] += beside;
        let (o, st) = e.step(&agent.act(&obs, &goal)).unwrap();
        obs = o;
        if st.done() {
            return st;
        }
    }
}

#[test]
fn letting_go_part_way_jams_the_key_so_probing_never_succeeds() {
    // Push 3 mm, let go for 0.5 s, push on from there: each let-go asks the lock whether the
    // key is home. Before the key's one-stroke rule this agent, which never reads the sensor,
    // solved 13 of 20 episodes of the necessity bench, these five among them; now its first
    // let-go past the first tumbler jams the lock, long before the time runs out.
    let task = TaskId::Key;
    let spec = AgentSpec {
        family: Family::Probe,
        offset: 0.004,
        param: 0.003,
    };
    for seed in [2_000_001, 2_000_002, 2_000_004, 2_000_005, 2_000_006] {
        let mut e = env(task, ArmConfig::default());
        let mut obs = e.reset(seed).unwrap();
        let mut agent = ForceFree::new(task, spec, seed, e.config().control.stiffness_pos);
        let mut deepest: f64 = 0.0;
        let st = loop {
            let goal = e.goal().unwrap().clone();
            let (o, st) = e.step(&agent.act(&obs, &goal)).unwrap();
            obs = o;
            deepest = deepest.max(e.info().unwrap().progress);
            if st.done() {
                break st;
            }
        };
        let t = e.info().unwrap().time;
        assert_eq!(st, Status::Failed(FailureMode::Force), "seed {seed}");
        assert!(t < 25.0, "seed {seed}: failed at {t} s, not by a jam");
        // It was in the lock, past the plate (8 of the 14-28 mm to the seat).
        assert!(deepest > 0.28, "seed {seed}: only {deepest} of the way in");
    }
}

#[test]
fn pushing_hard_breaks_the_key_and_the_button() {
    // 12 N of commanded push for 6 s: through the key's seat and overtravel (a constant push
    // does not stop at the click), and past most buttons' break force.
    for task in [TaskId::Key, TaskId::Button] {
        assert_eq!(
            push_agent(task, 0.008),
            Status::Failed(FailureMode::Force),
            "{task}"
        );
    }
}

#[test]
fn pushing_hard_beside_the_object_is_a_failure_to_find_it_not_a_force_failure() {
    // The same push aimed 8 cm to the side: it presses on the table, never on the part.
    for task in [TaskId::Key, TaskId::Button] {
        assert_eq!(
            push_agent_beside(task, 0.03, 0.08),
            Status::Failed(FailureMode::Approach),
            "{task}"
        );
    }
}

#[test]
fn pushing_hard_on_the_housing_beside_the_part_is_a_precision_failure() {
    // The same push aimed 2 cm to the side: on the button's housing beside the cap, on the
    // lock's face beside the keyway. It touched the object and never engaged the part: a miss,
    // not a failure to regulate the force on it.
    for task in [TaskId::Key, TaskId::Button] {
        assert_eq!(
            push_agent_beside(task, 0.03, 0.02),
            Status::Failed(FailureMode::Precision),
            "{task}"
        );
    }
}

#[test]
fn a_force_free_agent_sees_nothing_of_the_sensor() {
    // The same agent given the real observation and the blinded one acts identically.
    let task = TaskId::Key;
    let spec = AgentSpec {
        family: Family::Reconstruct,
        offset: 0.0,
        param: 1.0,
    };
    let mut e = env(task, ArmConfig::default());
    let mut obs = e.reset(2).unwrap();
    let mut a = ForceFree::new(task, spec, 2, 1500.0);
    let mut b = ForceFree::new(task, spec, 2, 1500.0);
    for _ in 0..150 {
        let goal = e.goal().unwrap().clone();
        let x = a.act(&obs, &goal);
        assert_eq!(x, b.act(&blind(&obs), &goal));
        let (o, st) = e.step(&x).unwrap();
        obs = o;
        if st.done() {
            break;
        }
    }
    assert!(
        obs.wrench.0.iter().any(|&v| v != 0.0),
        "the episode never touched"
    );
}

/// How far a 0.3 mm command moves the tool in free space (m), averaged over 10 commands.
fn small_step_travel(arm: ArmConfig) -> f64 {
    let mut e = env(TaskId::Button, arm);
    let obs = e.reset(1).unwrap();
    let z0 = obs.state[0] as f64;
    let mut last = obs;
    for _ in 0..10 {
        last = e.step(&[0.0003, 0.0, 0.0, 0.0, 0.0, 0.0]).unwrap().0;
    }
    (last.state[0] as f64 - z0) / 10.0
}

#[test]
fn joint_friction_holds_part_of_a_small_command() {
    let ideal = small_step_travel(ArmConfig::ideal());
    let sticky = small_step_travel(ArmConfig {
        friction_residual: 0.3,
        ..ArmConfig::ideal()
    });
    assert!(ideal > 0.00025, "an ideal arm follows: {ideal} m per step");
    assert!(
        sticky < 0.5 * ideal,
        "friction holds a 0.45 N command: {sticky} m per step against {ideal}"
    );
    assert!(
        ArmConfig {
            friction_spread: [1.2, 0.8],
            ..ArmConfig::default()
        }
        .validate()
        .is_err()
    );
}

#[test]
fn encoder_noise_is_small_seeded_and_off_when_asked() {
    let states = |arm: ArmConfig, seed: u64| {
        let mut e = env(TaskId::Plug, arm);
        let mut v = vec![e.reset(seed).unwrap().state];
        for _ in 0..5 {
            v.push(e.step(&[0.0; 6]).unwrap().0.state);
        }
        v
    };
    let noisy = states(ArmConfig::default(), 4);
    assert_eq!(noisy, states(ArmConfig::default(), 4));
    let clean = states(
        ArmConfig {
            encoder_noise: 0.0,
            ..ArmConfig::default()
        },
        4,
    );
    let mut moved = 0.0f64;
    for (n, c) in noisy.iter().zip(&clean) {
        for k in 0..3 {
            moved = moved.max((n[k] - c[k]).abs() as f64);
        }
    }
    assert!(
        moved > 1e-6 && moved < 2e-4,
        "encoder noise moved the pose by {moved} m"
    );
}

#[test]
fn the_realistic_arm_tracks_within_what_its_friction_allows() {
    // 30 mm up at 30 mm/s against gravity and the joints' friction: each command starts from
    // the measured pose, so what friction holds back is not made up; at 5 % of the Panda's
    // friction about 15 % of the travel (the ideal arm: under 3 %, in sim.rs).
    let mut e = env(TaskId::Button, ArmConfig::default());
    let z0 = e.reset(4).unwrap().state[2] as f64;
    let mut last = 0.0;
    for _ in 0..15 {
        last = e.step(&[0.0, 0.0, 0.002, 0.0, 0.0, 0.0]).unwrap().0.state[2] as f64;
    }
    let moved = last - z0;
    assert!(
        (0.022..0.031).contains(&moved),
        "moved {moved} m for 30 mm commanded"
    );
}
