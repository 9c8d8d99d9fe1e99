//! The two-rate runner against a kinematic test arm: the control loop runs while the policy
//! thinks, the watchdog holds for a slow policy, the limits tame a wild one, and a force over
//! the limit stops motion.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use fact_core::{ActionChunk, Actor, ActorError, ForceWindow, Image, Observation, WINDOW_LEN};
use fact_serve::ServeError;
use fact_serve::runner::{Cameras, ForceSensor, Outcome, Robot, RunnerConfig, run};

#[derive(Debug, Clone, PartialEq)]
enum Event {
    Command([f64; 6]),
    Hold,
}

/// A point that follows each commanded displacement linearly over its duration, above a
/// floor of stiffness `k` (N/m) at `floor` (m); its wrist sensor reads the floor's push.
struct Arm {
    p: [f64; 3],
    from: [f64; 3],
    to: [f64; 3],
    left: u64,
    total: u64,
    floor: f64,
    k: f64,
    ticks: u64,
    ring: Vec<[f32; 6]>,
    events: Arc<Mutex<Vec<Event>>>,
}

impl Arm {
    fn new(floor: f64, k: f64) -> Self {
        Self {
            p: [0.5, 0.0, 0.2],
            from: [0.5, 0.0, 0.2],
            to: [0.5, 0.0, 0.2],
            left: 0,
            total: 1,
            floor,
            k,
            ticks: 0,
            ring: vec![[0.0; 6]; WINDOW_LEN],
            events: Arc::default(),
        }
    }

    fn force(&self) -> f32 {
        (self.k * (self.floor - self.p[2]).max(0.0)) as f32
    }
}

impl Robot for Arm {
    fn tick(&mut self) -> Result<Option<Outcome>, ServeError> {
        if self.left > 0 {
            self.left -= 1;
            let s = 1.0 - self.left as f64 / self.total as f64;
            for i in 0..3 {
                self.p[i] = self.from[i] + s * (self.to[i] - self.from[i]);
            }
        }
        self.ticks += 1;
        // 400 Hz: every 2.5 ticks.
        if (self.ticks * 2) % 5 < 2 {
            self.ring.remove(0);
            self.ring.push([0.0, 0.0, self.force(), 0.0, 0.0, 0.0]);
        }
        Ok(None)
    }

    fn command(&mut self, a: &[f32], duration: f64) -> Result<(), ServeError> {
        let v = |i: usize| a[i] as f64;
        self.events
            .lock()
            .unwrap()
            .push(Event::Command([v(0), v(1), v(2), v(3), v(4), v(5)]));
        self.from = self.p;
        self.to = [self.p[0] + v(0), self.p[1] + v(1), self.p[2] + v(2)];
        self.total = (duration * 1000.0).round().max(1.0) as u64;
        self.left = self.total;
        Ok(())
    }

    fn hold(&mut self) -> Result<(), ServeError> {
        self.events.lock().unwrap().push(Event::Hold);
        self.to = self.p;
        self.left = 0;
        Ok(())
    }

    fn state(&mut self) -> Result<Vec<f32>, ServeError> {
        Ok(self.p.iter().map(|&v| v as f32).collect())
    }
}

impl ForceSensor for Arm {
    fn latest(&mut self) -> Result<[f32; 6], ServeError> {
        Ok(self.ring[WINDOW_LEN - 1])
    }

    fn window(&mut self) -> Result<ForceWindow, ServeError> {
        Ok(ForceWindow(self.ring.iter().flatten().copied().collect()))
    }
}

impl Cameras for Arm {
    fn capture(&mut self) -> Result<Vec<Image>, ServeError> {
        Ok(vec![Image::black(4, 4)])
    }
}

/// Returns `step` for every action after `delay`; every `nan_every`-th call a NaN chunk.
struct Scripted {
    step: [f32; 7],
    delay: Duration,
    nan_every: u64,
    calls: u64,
}

impl Actor for Scripted {
    fn reset(&mut self) -> Result<(), ActorError> {
        Ok(())
    }

    fn act(&mut self, obs: &Observation, _seed: u64) -> Result<ActionChunk, ActorError> {
        assert_eq!(obs.history.len(), fact_core::HISTORY_LEN);
        std::thread::sleep(self.delay);
        self.calls += 1;
        let mut data = self.step.repeat(16);
        if self.nan_every > 0 && self.calls.is_multiple_of(self.nan_every) {
            data[3] = f32::NAN;
        }
        Ok(ActionChunk::new(16, 7, data).unwrap())
    }
}

fn actor(step: [f32; 7], delay_ms: u64, nan_every: u64) -> Box<dyn Actor + Send> {
    Box::new(Scripted {
        step,
        delay: Duration::from_millis(delay_ms),
        nan_every,
        calls: 0,
    })
}

fn cfg(duration: f64) -> RunnerConfig {
    RunnerConfig {
        duration,
        instruction: "test".into(),
        ..Default::default()
    }
}

#[test]
fn a_prompt_policy_drives_the_arm_without_stalling_the_loop() {
    let mut arm = Arm::new(-1.0, 0.0);
    let r = run(
        &mut arm,
        actor([0.0, 0.0, -0.004, 0.0, 0.0, 0.0, 0.0], 5, 0),
        &cfg(1.0),
    )
    .unwrap();
    assert_eq!(r.stopped, "duration");
    assert_eq!((r.ticks, r.frames), (1000, 15));
    assert!(r.chunks_used >= 2, "{r:?}");
    assert_eq!(
        (r.watchdog_holds, r.clamped_steps, r.chunks_refused),
        (0, 0, 0)
    );
    // Every frame after the first chunk arrived carried an action: 4 mm each.
    let moved = 0.2 - arm.p[2];
    assert!(
        (moved - 0.004 * r.actions as f64).abs() < 0.0045,
        "moved {moved} m in {} actions",
        r.actions
    );
    assert!(r.actions >= 13, "{r:?}");
    assert!(r.ticks_during_inference > 0);
    assert!(r.jitter_us.n == 1000 && r.infer_ms.n as u64 == r.chunks_used + r.chunks_stale);
}

#[test]
fn a_slow_policy_trips_the_watchdog_while_the_loop_keeps_its_rate() {
    let mut arm = Arm::new(-1.0, 0.0);
    let events = arm.events.clone();
    let config = RunnerConfig {
        watchdog: 0.2,
        max_chunk_age: 0.3,
        ..cfg(1.5)
    };
    let r = run(
        &mut arm,
        actor([0.0, 0.0, -0.004, 0.0, 0.0, 0.0, 0.0], 400, 0),
        &config,
    )
    .unwrap();
    // Every chunk is 400 ms old on arrival: dropped; the arm never moves and is held once.
    assert_eq!(r.chunks_used, 0, "{r:?}");
    assert!(r.chunks_stale >= 2, "{r:?}");
    assert_eq!(r.watchdog_holds, 1);
    assert_eq!(*events.lock().unwrap(), vec![Event::Hold]);
    assert_eq!(arm.p, [0.5, 0.0, 0.2]);
    // The 1 kHz loop ran all its ticks, most of them while the policy was busy.
    assert_eq!(r.ticks, 1500);
    assert!(r.ticks_during_inference >= 1000, "{r:?}");
}

#[test]
fn a_wild_policy_is_clamped_and_its_broken_chunks_refused() {
    let mut arm = Arm::new(-1.0, 0.0);
    let events = arm.events.clone();
    let config = RunnerConfig {
        force_limit: 1e6,
        ..cfg(1.0)
    };
    let r = run(
        &mut arm,
        actor([0.3, 0.0, -0.5, 2.0, 0.0, 0.0, 0.0], 5, 3),
        &config,
    )
    .unwrap();
    assert!(r.actions >= 5 && r.clamped_steps == r.actions && r.clamped_rotations == r.actions);
    assert!(r.chunks_refused >= 1, "{r:?}");
    for e in events.lock().unwrap().iter() {
        let Event::Command(a) = e else { continue };
        let n = |s: &[f64]| s.iter().map(|v| v * v).sum::<f64>().sqrt();
        assert!(n(&a[..3]) <= config.max_step + 1e-6, "{a:?}");
        assert!(n(&a[3..]) <= config.max_rotation + 1e-6, "{a:?}");
        assert!(a.iter().all(|v| v.is_finite()));
    }
}

#[test]
fn a_force_over_the_limit_stops_motion() {
    // A floor 1 cm below, 5000 N/m: pushing on at 2 cm per step crosses 40 N within a step.
    let mut arm = Arm::new(0.19, 5000.0);
    let events = arm.events.clone();
    let r = run(
        &mut arm,
        actor([0.0, 0.0, -0.5, 0.0, 0.0, 0.0, 0.0], 5, 0),
        &cfg(3.0),
    )
    .unwrap();
    assert_eq!(r.stopped, "force_limit", "{r:?}");
    assert!(r.detail.as_deref().unwrap().contains("> 40.0 N"), "{r:?}");
    assert!(r.peak_force > 40.0 && r.peak_force < 60.0, "{r:?}");
    assert!(r.ticks < 3000);
    // The last thing sent to the arm is the hold.
    assert_eq!(events.lock().unwrap().last(), Some(&Event::Hold));
    let z = arm.p[2];
    for _ in 0..100 {
        arm.tick().unwrap();
    }
    assert_eq!(arm.p[2], z, "the arm kept moving after the stop");
}

#[test]
fn bad_settings_are_named() {
    let mut arm = Arm::new(-1.0, 0.0);
    let e = run(
        &mut arm,
        actor([0.0; 7], 0, 0),
        &RunnerConfig {
            watchdog: -1.0,
            ..cfg(1.0)
        },
    )
    .unwrap_err();
    assert!(e.to_string().contains("runner.watchdog"), "{e}");
}
