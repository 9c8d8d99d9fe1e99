//! Rollouts: independent of the number of workers, resumable after a kill, diagnosed.

use fact_core::{ActionChunk, ActorError, Observation, TaskId};
use fact_eval::rollout::{read_log, spec_path, write_log};
use fact_eval::{Actor, EvalError, EvalSpec, RolloutRecord, evaluate};
use fact_sim::EnvConfig;

/// Descends at 6 cm/s with a lateral drift drawn from each call's seed: it touches the plate
/// and presses on it, so rollouts contact, fail and differ by seed.
struct Descend;

impl Actor for Descend {
    fn reset(&mut self) -> Result<(), ActorError> {
        Ok(())
    }

    fn act(&mut self, _obs: &Observation, seed: u64) -> Result<ActionChunk, ActorError> {
        let jitter = |k: u64| ((seed >> k) & 0xff) as f32 / 255.0 - 0.5;
        let step = [
            0.002 * jitter(0),
            0.002 * jitter(8),
            -0.004,
            0.0,
            0.0,
            0.0,
            0.0,
        ];
        Ok(ActionChunk::new(4, 7, step.repeat(4)).expect("shape"))
    }
}

fn spec(rollouts: usize) -> EvalSpec {
    EvalSpec {
        task: TaskId::Plug,
        rollouts,
        seed: 77,
        execute: 3,
        env: EnvConfig {
            cameras: false,
            timeout: 5.0,
            ..Default::default()
        },
        evaluated: None,
        force_input: Default::default(),
        smooth: 1.0,
    }
}

fn make() -> Result<Box<dyn Actor>, EvalError> {
    Ok(Box::new(Descend))
}

#[test]
fn results_do_not_depend_on_workers_and_logs_are_sorted() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a.jsonl"), dir.path().join("b.jsonl"));
    let one = evaluate(&spec(4), 1, &make, Some(&a), &|_| {}).unwrap();
    let two = evaluate(&spec(4), 2, &make, Some(&b), &|_| {}).unwrap();
    assert_eq!(one, two);
    assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
    assert_eq!(
        one.iter().map(|r| (r.index, r.seed)).collect::<Vec<_>>(),
        vec![(0, 77), (1, 78), (2, 79), (3, 80)]
    );
    // The rollouts really ran: the tool reached the plate and the trace saw it.
    for r in &one {
        assert!(!r.success);
        assert!(r.contact_onset.is_some(), "{r:?}");
        assert!(r.trace.magnitude().iter().any(|&f| f > 1.0));
        assert_eq!(r.trace.force.len(), r.steps + 1);
        assert_eq!(r.calls, r.steps.div_ceil(3));
    }
    // Different seeds, different episodes.
    assert_ne!(one[0].trace, one[1].trace);
}

#[test]
fn a_killed_evaluation_resumes_and_matches_an_uninterrupted_one() {
    let dir = tempfile::tempdir().unwrap();
    let full = evaluate(&spec(3), 2, &make, None, &|_| {}).unwrap();
    // A kill after rollout 1 finished, in the middle of writing rollout 2's line.
    let log = dir.path().join("log.jsonl");
    write_log(&log, &full[1..2]).unwrap();
    let mut torn = std::fs::read_to_string(&log).unwrap();
    let line = serde_json::to_string(&full[2]).unwrap();
    torn.push_str(&line[..line.len() / 2]);
    std::fs::write(&log, torn).unwrap();
    // And a write of the spec killed before its rename (pid 4e9 never runs on Linux).
    let stale = dir.path().join("log.jsonl.spec.json.tmp4000000000");
    std::fs::write(&stale, "{").unwrap();
    let ran = std::sync::Mutex::new(Vec::new());
    let resumed = evaluate(&spec(3), 1, &make, Some(&log), &|r: &RolloutRecord| {
        ran.lock().unwrap().push(r.index)
    })
    .unwrap();
    assert_eq!(resumed, full);
    let mut ran = ran.into_inner().unwrap();
    ran.sort();
    assert_eq!(ran, vec![0, 2], "rollout 1 was kept, not rerun");
    assert!(
        !stale.exists(),
        "the killed write's temporary file is removed"
    );
    assert_eq!(read_log(&log, None).unwrap(), full);
}

#[test]
fn a_log_of_another_evaluation_is_refused_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("log.jsonl");
    evaluate(&spec(1), 1, &make, Some(&log), &|_| {}).unwrap();
    let other = EvalSpec { seed: 5, ..spec(1) };
    let e = evaluate(&other, 1, &make, Some(&log), &|_| {}).unwrap_err();
    let msg = e.to_string();
    assert!(
        msg.contains("log.jsonl") && msg.contains("seed 77"),
        "{msg}"
    );
    // Other simulator settings on the same log are refused too.
    let mut moved = spec(1);
    moved.env.workspace.size = [0.0, 0.0];
    let msg = evaluate(&moved, 1, &make, Some(&log), &|_| {})
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("log.jsonl.spec.json") && msg.contains("other settings"),
        "{msg}"
    );
    std::fs::write(&log, "{not json}\n{}\n").unwrap();
    let msg = read_log(&log, None).unwrap_err().to_string();
    assert!(msg.contains("line 1"), "{msg}");
}

/// Moves horizontally toward a fixed point (at most 3 mm per step), or holds still when told
/// to; it never descends.
struct Seek {
    target: Option<[f64; 2]>,
}

impl Actor for Seek {
    fn reset(&mut self) -> Result<(), ActorError> {
        Ok(())
    }

    fn act(&mut self, obs: &Observation, _seed: u64) -> Result<ActionChunk, ActorError> {
        let mut step = [0.0f32; 7];
        if let Some(t) = self.target {
            let d = [t[0] - obs.state[0] as f64, t[1] - obs.state[1] as f64];
            let n = d[0].hypot(d[1]);
            let s = if n > 0.003 { 0.003 / n } else { 1.0 };
            step[0] = (d[0] * s) as f32;
            step[1] = (d[1] * s) as f32;
        }
        Ok(ActionChunk::new(1, 7, step.to_vec()).expect("shape"))
    }
}

#[test]
fn the_closest_approach_to_the_entry_is_recorded() {
    let s = spec(1);
    let mut env = fact_sim::Env::new(s.task, s.env.clone()).unwrap();
    let obs = env.reset(s.seed).unwrap();
    let entry = env.goal().unwrap().entry;
    let start = 1e3 * (obs.state[0] as f64 - entry[0]).hypot(obs.state[1] as f64 - entry[1]);
    assert!(
        start > 5.0,
        "the home should start away from the entry: {start} mm"
    );
    let run = |target: Option<[f64; 2]>| {
        let make = move || -> Result<Box<dyn Actor>, EvalError> { Ok(Box::new(Seek { target })) };
        let r = evaluate(&s, 1, &make, None, &|_| {}).unwrap();
        r[0].closest_mm.expect("recorded")
    };
    // Holding still: the closest is where it started.
    let still = run(None);
    assert!((still - start).abs() < 1.0, "{still} vs {start} mm");
    // Seeking the entry gets within a couple of millimetres of it.
    let seek = run(Some([entry[0], entry[1]]));
    assert!(seek < 2.0, "{seek} mm");
}

#[test]
fn fewer_rollouts_than_the_log_holds_keep_every_record() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("log.jsonl");
    let four = evaluate(&spec(4), 2, &make, Some(&log), &|_| {}).unwrap();
    let two = evaluate(&spec(2), 2, &make, Some(&log), &|_| {}).unwrap();
    assert_eq!(two, four[..2]);
    // The other two were paid for: still in the log, and not rerun when asked for again.
    assert_eq!(read_log(&log, None).unwrap(), four);
    let ran = std::sync::Mutex::new(0usize);
    let again = evaluate(&spec(4), 1, &make, Some(&log), &|_| {
        *ran.lock().unwrap() += 1
    })
    .unwrap();
    assert_eq!(again, four);
    assert_eq!(*ran.lock().unwrap(), 0);
}

#[test]
fn a_log_of_another_policy_is_refused_and_an_unnamed_one_adopted() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("log.jsonl");
    let named = |h: &str| EvalSpec {
        evaluated: Some(format!("checkpoint sha256:{h}")),
        ..spec(1)
    };
    evaluate(&named("aaaa"), 1, &make, Some(&log), &|_| {}).unwrap();
    evaluate(&named("aaaa"), 1, &make, Some(&log), &|_| {}).unwrap();
    let msg = evaluate(&named("bbbb"), 1, &make, Some(&log), &|_| {})
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("sha256:aaaa")
            && msg.contains("sha256:bbbb")
            && msg.contains("policy changed"),
        "{msg}"
    );
    // A log from before specs named their policy takes the first name it is resumed with,
    // and holds to it.
    let old = dir.path().join("old.jsonl");
    evaluate(&spec(1), 1, &make, Some(&old), &|_| {}).unwrap();
    evaluate(&named("cccc"), 1, &make, Some(&old), &|_| {}).unwrap();
    let spec_text = std::fs::read_to_string(spec_path(&old)).unwrap();
    assert!(spec_text.contains("sha256:cccc"), "{spec_text}");
    assert!(evaluate(&named("dddd"), 1, &make, Some(&old), &|_| {}).is_err());
}

/// With `force_input = zero` the actor reads zeros in every F/T window while the rollout's own
/// trace still records the sensor; a log run with the sensor is not resumed without it.
#[test]
fn a_zero_force_input_hides_the_sensor_from_the_actor_only() {
    use fact_eval::ForceInput;
    use std::sync::{Arc, Mutex};
    /// [`Descend`], keeping the largest F/T value it was shown in the current window and in
    /// the history.
    struct Reads(Arc<Mutex<(f32, f32)>>);
    impl Actor for Reads {
        fn reset(&mut self) -> Result<(), ActorError> {
            Ok(())
        }
        fn act(&mut self, obs: &Observation, seed: u64) -> Result<ActionChunk, ActorError> {
            let most = |w: &[&fact_core::ForceWindow]| {
                w.iter()
                    .flat_map(|w| w.0.iter())
                    .fold(0.0f32, |m, v| m.max(v.abs()))
            };
            let history: Vec<&fact_core::ForceWindow> = obs.history.iter().collect();
            let mut seen = self.0.lock().unwrap();
            seen.0 = seen.0.max(most(&[&obs.wrench]));
            seen.1 = seen.1.max(most(&history));
            Descend.act(obs, seed)
        }
    }
    let run = |input: ForceInput, log: &std::path::Path| {
        let seen = Arc::new(Mutex::new((0.0f32, 0.0f32)));
        let s = seen.clone();
        let make = move || Ok(Box::new(Reads(s.clone())) as Box<dyn Actor>);
        let spec = EvalSpec {
            force_input: input,
            smooth: 1.0,
            ..spec(2)
        };
        let r = evaluate(&spec, 1, &make, Some(log), &|_| {});
        (r, *seen.lock().unwrap())
    };
    let dir = tempfile::tempdir().unwrap();
    let (sensor_log, zero_log) = (dir.path().join("s.jsonl"), dir.path().join("z.jsonl"));
    let (sensor, sensor_seen) = run(ForceInput::Sensor, &sensor_log);
    let (zero, zero_seen) = run(ForceInput::Zero, &zero_log);
    let (sensor, zero) = (sensor.unwrap(), zero.unwrap());
    assert!(
        sensor_seen.0 > 1.0 && sensor_seen.1 > 1.0,
        "{sensor_seen:?}"
    );
    assert_eq!(zero_seen, (0.0, 0.0));
    // The same episodes (the actor ignores the force), and the traces still see the contact.
    assert_eq!(sensor, zero);
    assert!(zero[0].trace.magnitude().iter().any(|&f| f > 1.0));
    // The setting is part of the log's spec.
    let err = run(ForceInput::Sensor, &zero_log)
        .0
        .unwrap_err()
        .to_string();
    assert!(err.contains("force_input"), "{err}");
    assert_eq!("zero".parse::<ForceInput>().unwrap(), ForceInput::Zero);
    assert!("none".parse::<ForceInput>().is_err());
    // Half unplugged: the history only, or the current window only.
    let (history_log, current_log) = (dir.path().join("h.jsonl"), dir.path().join("c.jsonl"));
    let (r, seen) = run(ForceInput::ZeroHistory, &history_log);
    assert_eq!(r.unwrap(), sensor);
    assert!(seen.0 > 1.0 && seen.1 == 0.0, "zero-history: {seen:?}");
    let (r, seen) = run(ForceInput::ZeroCurrent, &current_log);
    assert_eq!(r.unwrap(), sensor);
    assert!(seen.0 == 0.0 && seen.1 > 1.0, "zero-current: {seen:?}");
    for input in [ForceInput::ZeroHistory, ForceInput::ZeroCurrent] {
        assert_eq!(input.to_string().parse::<ForceInput>().unwrap(), input);
    }
}

/// A smoothing weight outside (0, 1] is refused, naming the setting, before any rollout runs.
#[test]
fn a_smoothing_weight_outside_its_range_is_refused() {
    let make = || Ok(Box::new(Descend) as Box<dyn Actor>);
    for bad in [0.0, -0.5, 1.5, f32::NAN] {
        let spec = EvalSpec {
            smooth: bad,
            ..spec(1)
        };
        let err = evaluate(&spec, 1, &make, None, &|_| {})
            .unwrap_err()
            .to_string();
        assert!(err.contains("smooth"), "{bad}: {err}");
    }
}

/// One process at a time per rollout log: a lock held by another live process refuses the
/// evaluation, naming it; one left by a killed process is taken over; none is left behind.
#[test]
fn an_evaluation_is_refused_while_another_process_writes_its_log() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("rollouts.jsonl");
    let lock = dir.path().join("rollouts.jsonl.lock");
    // pid 1 (init) is always running on Linux.
    if cfg!(target_os = "linux") {
        std::fs::write(&lock, "1").unwrap();
        let err = evaluate(&spec(1), 1, &make, Some(&log), &|_| {})
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("pid 1") && err.contains("rollouts.jsonl"),
            "{err}"
        );
        assert!(!log.exists(), "nothing was written");
    }
    // A pid no process has: a killed evaluation's lock.
    std::fs::write(&lock, "4000000000").unwrap();
    evaluate(&spec(1), 1, &make, Some(&log), &|_| {}).unwrap();
    assert!(!lock.exists());
    assert_eq!(std::fs::read_to_string(&log).unwrap().lines().count(), 1);
}
