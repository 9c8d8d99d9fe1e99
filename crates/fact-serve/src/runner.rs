//! The real-time two-rate runner: how a policy drives a robot.
//!
//! Two threads. The **control loop** (the caller's thread) ticks at 1 kHz against the wall
//! clock: every tick it reads the F/T sensor's newest sample (the force limit), and every 15 Hz
//! frame it sends the next buffered action to the robot's impedance controller, captures an
//! observation and, when the buffer runs low and the policy is free, hands the observation to
//! the **policy thread**, which samples a chunk and sends it back. The control loop never waits
//! for the policy: it only polls for finished chunks.
//!
//! Safety, in the control loop:
//! - each action's displacement and rotation are clamped to [`RunnerConfig::max_step`] and
//!   [`RunnerConfig::max_rotation`] (non-finite chunks are refused);
//! - a chunk older than [`RunnerConfig::max_chunk_age`] when it arrives is dropped;
//! - the **watchdog** holds the measured pose when no fresh chunk arrived for
//!   [`RunnerConfig::watchdog`] seconds and the buffer is empty;
//! - a force beyond [`RunnerConfig::force_limit`] holds the pose and ends the run.
//!
//! The robot, its F/T sensor and its cameras are traits: the simulator implements them, a real
//! driver plugs in behind them.

use std::sync::mpsc;
use std::time::{Duration, Instant};

use fact_core::{
    ActionChunk, Actor, CONTROL_HZ, ForceWindow, HISTORY_LEN, Image, Observation, POLICY_HZ,
    WRENCH_DIM, call_seed,
};
use serde::{Deserialize, Serialize};

use crate::ServeError;

/// How an episode ended, when the robot's side knows (a simulator does; a real robot's
/// operator does).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Outcome {
    /// Whether the task was achieved.
    pub success: bool,
    /// Failure label.
    pub failure: Option<String>,
}

/// The arm behind its impedance controller, driven at 1 kHz.
pub trait Robot {
    /// Wait for (real robot) or compute (simulator) the next 1 ms control period. Returns the
    /// episode's outcome once it is decided.
    fn tick(&mut self) -> Result<Option<Outcome>, ServeError>;
    /// Move by `action` (dx, dy, dz in m, d-alpha in rad, base frame, the translation relative
    /// to the measured pose or to the controller's reference, in the frame the policy was
    /// trained in: the server metadata's `action_frame`; then a gripper value) spread over
    /// `duration` seconds.
    fn command(&mut self, action: &[f32], duration: f64) -> Result<(), ServeError>;
    /// Stop and hold the measured pose.
    fn hold(&mut self) -> Result<(), ServeError>;
    /// The proprioceptive state the policy reads.
    fn state(&mut self) -> Result<Vec<f32>, ServeError>;
}

/// The wrist F/T sensor (400 Hz, bias removed).
pub trait ForceSensor {
    /// The newest sample `[fx, fy, fz, tx, ty, tz]`.
    fn latest(&mut self) -> Result<[f32; WRENCH_DIM], ServeError>;
    /// The last 27 samples, oldest first.
    fn window(&mut self) -> Result<ForceWindow, ServeError>;
}

/// The cameras, captured at 15 Hz.
pub trait Cameras {
    /// One frame per camera, in the policy's camera order.
    fn capture(&mut self) -> Result<Vec<Image>, ServeError>;
}

/// Runner settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct RunnerConfig {
    /// Actions executed from each chunk.
    pub execute: usize,
    /// Ask for the next chunk when this many buffered actions are left (overlaps inference
    /// with execution).
    pub prefetch: usize,
    /// Seconds without a fresh chunk (and nothing buffered) before the watchdog holds.
    pub watchdog: f64,
    /// A chunk older than this (s, from its observation to its arrival) is dropped.
    pub max_chunk_age: f64,
    /// Largest displacement per action (m; 0.02 m per 15 Hz step is 0.3 m/s).
    pub max_step: f64,
    /// Largest rotation per action (rad).
    pub max_rotation: f64,
    /// Force magnitude (N) that stops motion and ends the run.
    pub force_limit: f64,
    /// Longest run (s).
    pub duration: f64,
    /// Seed of the policy calls' noise (call `k` uses `call_seed(seed, k)`).
    pub seed: u64,
    /// The instruction.
    pub instruction: String,
    /// Threads the policy may use (0: all cores but one, so that the control loop keeps a core
    /// to itself).
    pub policy_threads: usize,
}

impl Default for RunnerConfig {
    fn default() -> Self {
        Self {
            execute: 8,
            prefetch: 2,
            watchdog: 0.5,
            max_chunk_age: 0.3,
            max_step: 0.02,
            max_rotation: 0.1,
            force_limit: 40.0,
            duration: 60.0,
            seed: 0,
            instruction: String::new(),
            policy_threads: 0,
        }
    }
}

impl RunnerConfig {
    /// Checks every field.
    pub fn validate(&self) -> Result<(), ServeError> {
        let bad = |field: &str, message: String| ServeError::Config {
            field: format!("runner.{field}"),
            message,
        };
        if self.execute == 0 {
            return Err(bad("execute", "must be at least 1".into()));
        }
        for (name, v) in [
            ("watchdog", self.watchdog),
            ("max_chunk_age", self.max_chunk_age),
            ("max_step", self.max_step),
            ("max_rotation", self.max_rotation),
            ("force_limit", self.force_limit),
            ("duration", self.duration),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(bad(name, format!("must be positive, got {v}")));
            }
        }
        Ok(())
    }
}

/// p50, p99 and maximum of a measurement.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Spread {
    /// Median.
    pub p50: f64,
    /// 99th percentile.
    pub p99: f64,
    /// Largest.
    pub max: f64,
    /// Number of values.
    pub n: usize,
}

impl Spread {
    /// The spread of `values` (sorted in place).
    pub fn of(values: &mut [f64]) -> Spread {
        if values.is_empty() {
            return Spread::default();
        }
        values.sort_by(f64::total_cmp);
        let at = |q: f64| values[((values.len() - 1) as f64 * q).round() as usize];
        Spread {
            p50: at(0.5),
            p99: at(0.99),
            max: values[values.len() - 1],
            n: values.len(),
        }
    }
}

/// What happened in a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunReport {
    /// The episode's outcome, if the robot's side decided it.
    pub outcome: Option<Outcome>,
    /// Why the run stopped: `outcome`, `duration`, `force_limit` or `robot_error`.
    pub stopped: String,
    /// Details of the stop (the force, the error).
    pub detail: Option<String>,
    /// Seconds run.
    pub seconds: f64,
    /// Control ticks.
    pub ticks: u64,
    /// 15 Hz frames.
    pub frames: u64,
    /// Policy requests sent.
    pub requests: u64,
    /// Chunks used.
    pub chunks_used: u64,
    /// Chunks dropped as too old.
    pub chunks_stale: u64,
    /// Chunks refused (non-finite values, wrong shape) or actor errors.
    pub chunks_refused: u64,
    /// Actions sent to the robot.
    pub actions: u64,
    /// Actions whose displacement was clamped.
    pub clamped_steps: u64,
    /// Actions whose rotation was clamped.
    pub clamped_rotations: u64,
    /// Times the watchdog held the pose.
    pub watchdog_holds: u64,
    /// Ticks run while a policy request was in flight (the loop did not wait).
    pub ticks_during_inference: u64,
    /// Largest force magnitude read (N).
    pub peak_force: f64,
    /// How late ticks started (µs after their deadline).
    pub jitter_us: Spread,
    /// Work per tick (µs; frames include capture).
    pub tick_us: Spread,
    /// Policy latency, request to chunk arrival (ms).
    pub infer_ms: Spread,
    /// Age of each used chunk when its first action was sent (ms from its observation).
    pub chunk_age_ms: Spread,
}

struct Job {
    obs: Observation,
    call: u64,
    sent: Instant,
}

struct Done {
    chunk: Result<ActionChunk, String>,
    sent: Instant,
}

/// The policy thread: one request at a time, its tensor work on its own pool of `threads`.
fn policy_thread(
    mut actor: Box<dyn Actor + Send>,
    seed: u64,
    threads: usize,
    jobs: mpsc::Receiver<Job>,
    done: mpsc::Sender<Done>,
) {
    let pool = match rayon::ThreadPoolBuilder::new().num_threads(threads).build() {
        Ok(p) => p,
        Err(e) => {
            tracing::error!("could not build the policy's thread pool: {e}");
            return;
        }
    };
    if let Err(e) = actor.reset() {
        tracing::warn!("policy reset failed: {e}");
    }
    for job in jobs {
        let chunk = pool
            .install(|| actor.act(&job.obs, call_seed(seed, job.call)))
            .map_err(|e| e.to_string());
        if done
            .send(Done {
                chunk,
                sent: job.sent,
            })
            .is_err()
        {
            break;
        }
    }
}

/// Clamp an action's displacement and rotation norms; returns whether each was clamped.
pub fn clamp_action(action: &mut [f32], max_step: f64, max_rotation: f64) -> (bool, bool) {
    let mut clamp = |range: std::ops::Range<usize>, limit: f64| {
        let n = action[range.clone()]
            .iter()
            .map(|v| (*v as f64).powi(2))
            .sum::<f64>()
            .sqrt();
        if n > limit {
            let s = (limit / n) as f32;
            action[range].iter_mut().for_each(|v| *v *= s);
            true
        } else {
            false
        }
    };
    (clamp(0..3, max_step), clamp(3..6, max_rotation))
}

/// Run one episode in real time: `hw` is the robot, its sensor and cameras; `actor` the
/// policy (in-process or remote), run on its own thread.
pub fn run<H: Robot + ForceSensor + Cameras>(
    hw: &mut H,
    actor: Box<dyn Actor + Send>,
    cfg: &RunnerConfig,
) -> Result<RunReport, ServeError> {
    cfg.validate()?;
    let (job_tx, job_rx) = mpsc::channel::<Job>();
    let (done_tx, done_rx) = mpsc::channel::<Done>();
    let seed = cfg.seed;
    let threads = match cfg.policy_threads {
        0 => std::thread::available_parallelism()
            .map(|n| n.get().saturating_sub(1))
            .unwrap_or(1)
            .max(1),
        n => n,
    };
    let worker = std::thread::Builder::new()
        .name("policy".into())
        .spawn(move || policy_thread(actor, seed, threads, job_rx, done_tx))
        .map_err(|e| ServeError::io("starting the policy thread", e))?;

    let period = 1.0 / POLICY_HZ;
    let tick = Duration::from_secs_f64(1.0 / CONTROL_HZ);
    let mut report = RunReport {
        outcome: None,
        stopped: "duration".into(),
        detail: None,
        seconds: 0.0,
        ticks: 0,
        frames: 0,
        requests: 0,
        chunks_used: 0,
        chunks_stale: 0,
        chunks_refused: 0,
        actions: 0,
        clamped_steps: 0,
        clamped_rotations: 0,
        watchdog_holds: 0,
        ticks_during_inference: 0,
        peak_force: 0.0,
        jitter_us: Spread::default(),
        tick_us: Spread::default(),
        infer_ms: Spread::default(),
        chunk_age_ms: Spread::default(),
    };
    let total_ticks = (cfg.duration * CONTROL_HZ).round() as u64;
    let mut jitter = Vec::with_capacity(total_ticks as usize);
    let mut work = Vec::with_capacity(total_ticks as usize);
    let mut infer = Vec::new();
    let mut ages = Vec::new();

    // The observation stream: the first window fills the history, as in the simulator.
    let first = hw.window()?;
    let mut obs = Observation {
        images: hw.capture()?,
        state: hw.state()?,
        wrench: first.clone(),
        history: vec![first; HISTORY_LEN],
        instruction: cfg.instruction.clone(),
    };
    // Buffered actions with the instant of the observation their chunk came from.
    let mut buffer: std::collections::VecDeque<Vec<f32>> = Default::default();
    let mut buffer_obs_time: Option<Instant> = None;
    let mut last_fresh = Instant::now();
    let mut holding = false;
    let start = Instant::now();
    let mut frame_obs_time = start;
    let send = |obs: &Observation, report: &mut RunReport, at: Instant| -> bool {
        let call = report.requests;
        let ok = job_tx
            .send(Job {
                obs: obs.clone(),
                call,
                sent: at,
            })
            .is_ok();
        if ok {
            report.requests += 1;
        }
        ok
    };
    let mut in_flight = send(&obs, &mut report, start);
    let (mut frame, mut next_frame) = (0u64, 0u64);
    let mut k: u64 = 0;
    let result: Result<(), ServeError> = loop {
        if k >= total_ticks {
            break Ok(());
        }
        // Pace against the wall clock; a late tick runs at once (deadlines do not drift).
        let deadline = start + tick * k as u32;
        let now = Instant::now();
        if now < deadline {
            std::thread::sleep(deadline - now);
        }
        let began = Instant::now();
        jitter.push(began.saturating_duration_since(deadline).as_secs_f64() * 1e6);

        // A finished chunk?
        while let Ok(d) = done_rx.try_recv() {
            in_flight = false;
            let arrived = Instant::now();
            infer.push(arrived.duration_since(d.sent).as_secs_f64() * 1e3);
            let age = arrived.duration_since(d.sent).as_secs_f64();
            match d.chunk {
                Err(e) => {
                    tracing::warn!("policy call failed: {e}");
                    report.chunks_refused += 1;
                }
                Ok(c)
                    if c.horizon == 0
                        || c.action_dim < 6
                        || c.data.iter().any(|v| !v.is_finite()) =>
                {
                    tracing::warn!(
                        "refused a chunk of shape ({}, {}) with {} non-finite values",
                        c.horizon,
                        c.action_dim,
                        c.data.iter().filter(|v| !v.is_finite()).count()
                    );
                    report.chunks_refused += 1;
                }
                Ok(_) if age > cfg.max_chunk_age => {
                    report.chunks_stale += 1;
                }
                Ok(c) => {
                    // Actions whose 15 Hz slot has already passed are skipped.
                    let skip = (age / period).floor() as usize;
                    buffer.clear();
                    for h in skip..cfg.execute.min(c.horizon) {
                        buffer.push_back(c.step(h).to_vec());
                    }
                    if buffer.is_empty() {
                        report.chunks_stale += 1;
                    } else {
                        report.chunks_used += 1;
                        buffer_obs_time = Some(d.sent);
                        last_fresh = arrived;
                    }
                }
            }
        }
        if in_flight {
            report.ticks_during_inference += 1;
        }

        // Frame n starts at tick round(n * 1000 / 15), as the simulator's 15 Hz steps do: a new
        // observation (frame 0's was taken before the loop), then the next action, spread over
        // the frame, then a request when the buffer runs low.
        if k == next_frame {
            let following = ((frame + 1) as f64 * CONTROL_HZ / POLICY_HZ).round() as u64;
            if frame > 0 {
                let w = match hw.window() {
                    Ok(w) => w,
                    Err(e) => break Err(e),
                };
                obs.push_window(w);
                match (hw.capture(), hw.state()) {
                    (Ok(images), Ok(state)) => {
                        obs.images = images;
                        obs.state = state;
                    }
                    (Err(e), _) | (_, Err(e)) => break Err(e),
                }
                frame_obs_time = Instant::now();
            }
            let duration = (following - k) as f64 / CONTROL_HZ;
            if let Some(mut a) = buffer.pop_front() {
                if let Some(t) = buffer_obs_time.take() {
                    ages.push(Instant::now().duration_since(t).as_secs_f64() * 1e3);
                }
                let (s, r) = clamp_action(&mut a, cfg.max_step, cfg.max_rotation);
                report.clamped_steps += s as u64;
                report.clamped_rotations += r as u64;
                if let Err(e) = hw.command(&a, duration) {
                    break Err(e);
                }
                report.actions += 1;
                holding = false;
            } else if !holding && last_fresh.elapsed().as_secs_f64() > cfg.watchdog {
                tracing::warn!(
                    "watchdog: no fresh chunk for {:.0} ms; holding the pose",
                    last_fresh.elapsed().as_secs_f64() * 1e3
                );
                if let Err(e) = hw.hold() {
                    break Err(e);
                }
                report.watchdog_holds += 1;
                holding = true;
            }
            if frame > 0 && !in_flight && buffer.len() <= cfg.prefetch {
                in_flight = send(&obs, &mut report, frame_obs_time);
            }
            frame += 1;
            report.frames = frame;
            next_frame = following;
        }

        // The 1 kHz part: physics or the real robot's period, then the force limit.
        match hw.tick() {
            Ok(Some(outcome)) => {
                report.outcome = Some(outcome);
                report.stopped = "outcome".into();
                k += 1;
                break Ok(());
            }
            Ok(None) => {}
            Err(e) => break Err(e),
        }
        let f = match hw.latest() {
            Ok(f) => f,
            Err(e) => break Err(e),
        };
        let mag = ((f[0] * f[0] + f[1] * f[1] + f[2] * f[2]) as f64).sqrt();
        report.peak_force = report.peak_force.max(mag);
        k += 1;
        work.push(began.elapsed().as_secs_f64() * 1e6);
        if mag > cfg.force_limit {
            tracing::warn!(
                "force limit: {mag:.1} N > {} N; holding and stopping",
                cfg.force_limit
            );
            if let Err(e) = hw.hold() {
                break Err(e);
            }
            report.stopped = "force_limit".into();
            report.detail = Some(format!("{mag:.1} N > {:.1} N", cfg.force_limit));
            break Ok(());
        }
    };
    if let Err(e) = &result {
        report.stopped = "robot_error".into();
        report.detail = Some(e.to_string());
        let _ = hw.hold();
    }
    report.ticks = k;
    report.seconds = start.elapsed().as_secs_f64();
    drop(job_tx);
    drop(done_rx);
    // The policy thread ends after its current call.
    let _ = worker.join();
    report.jitter_us = Spread::of(&mut jitter);
    report.tick_us = Spread::of(&mut work);
    report.infer_ms = Spread::of(&mut infer);
    report.chunk_age_ms = Spread::of(&mut ages);
    tracing::info!(
        "run: {} after {:.2} s; {} ticks, jitter p50 {:.0} us p99 {:.0} us max {:.0} us; {} chunks used, {} stale, {} refused; {} watchdog holds; chunk age p50 {:.0} ms",
        report.stopped,
        report.seconds,
        report.ticks,
        report.jitter_us.p50,
        report.jitter_us.p99,
        report.jitter_us.max,
        report.chunks_used,
        report.chunks_stale,
        report.chunks_refused,
        report.watchdog_holds,
        report.chunk_age_ms.p50
    );
    Ok(report)
}
