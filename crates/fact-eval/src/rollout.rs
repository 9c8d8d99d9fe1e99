//! Closed-loop rollouts of a policy in the simulator: one seeded episode per rollout, run in
//! parallel across workers, each finished rollout appended to a JSONL log so that a killed
//! evaluation resumes where it stopped.
//!
//! Seeds: rollout `i` resets the environment with `seed + i` and draws the sampler's noise at
//! its `k`-th policy call from `mix(seed + i, k)`, so a rollout's outcome depends on its own
//! seed only, never on the number of workers or on which worker ran it.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use fact_core::{Observation, POLICY_HZ, TaskId};
use fact_sim::{Env, EnvConfig, SimError, Status};
use serde::{Deserialize, Serialize};

use crate::EvalError;

pub use fact_core::{Actor, call_seed};

/// The force the policy saw, one entry per policy step (15 Hz): the mean over each 27-sample
/// F/T window of the force in the sensor frame (N, bias removed by the tare), rounded to
/// 0.01 N. This is all a real robot's log has, so failure diagnosis reads only this.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ForceTrace {
    /// Samples per second.
    pub hz: f64,
    /// Force x, y, z (N) per step.
    pub force: Vec<[f32; 3]>,
}

impl ForceTrace {
    /// An empty trace at the policy rate.
    pub fn new() -> Self {
        Self {
            hz: POLICY_HZ,
            force: Vec::new(),
        }
    }

    /// Append the mean force of one observation's current window.
    pub fn push(&mut self, obs: &Observation) {
        self.push_mean(obs.wrench.mean());
    }

    /// Append one window's mean wrench (its force part, rounded to 0.01 N).
    pub fn push_mean(&mut self, m: [f32; fact_core::WRENCH_DIM]) {
        let r = |v: f32| (v * 100.0).round() / 100.0;
        self.force.push([r(m[0]), r(m[1]), r(m[2])]);
    }

    /// Force magnitude per step (N).
    pub fn magnitude(&self) -> Vec<f32> {
        self.force
            .iter()
            .map(|f| (f[0] * f[0] + f[1] * f[1] + f[2] * f[2]).sqrt())
            .collect()
    }
}

/// One finished rollout, as a line of the JSONL log.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RolloutRecord {
    /// Rollout index within the evaluation.
    pub index: usize,
    /// Environment seed (`seed + index`).
    pub seed: u64,
    /// Task.
    pub task: TaskId,
    /// Whether the task was achieved.
    pub success: bool,
    /// Ground-truth failure label from the simulator (`precision`, `force`, `approach`: never
    /// touched the part, `timeout`, or `unstable` if the physics diverged); none on success.
    pub failure: Option<String>,
    /// Episode duration (s).
    pub duration: f64,
    /// Largest sustained contact force on the tool (N, 100 ms low-pass).
    pub peak_force: f64,
    /// Time of first tool contact (s).
    pub contact_onset: Option<f64>,
    /// Policy steps executed.
    pub steps: usize,
    /// Policy calls (action chunks sampled).
    pub calls: usize,
    /// Closest horizontal approach of the tool centre point to the task's entry point over the
    /// episode (mm, at the 15 Hz steps): how far off a rollout that never engaged stayed. None
    /// in logs written before it was recorded.
    #[serde(default)]
    pub closest_mm: Option<f64>,
    /// Where the object stood: its entry point's x and y (m, world). None in logs written
    /// before it was recorded.
    #[serde(default)]
    pub object_xy: Option<[f64; 2]>,
    /// The force the policy saw.
    pub trace: ForceTrace,
}

/// What the policy is given of the F/T sensor during an evaluation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ForceInput {
    /// The sensor's windows, as a robot records them.
    #[default]
    Sensor,
    /// Zeros in place of the current window and every history window, as if the sensor were
    /// unplugged: a test-time ablation that tells whether a force-aware policy's success rests
    /// on what it reads. (The rollout's force trace and failure diagnosis still see the sensor.)
    Zero,
    /// Zeros in place of the history windows only; the current window is the sensor's.
    ZeroHistory,
    /// Zeros in place of the current window only; the history windows are the sensor's.
    ZeroCurrent,
}

impl ForceInput {
    /// Whether this is the sensor (left out of a stored spec, so specs written before this
    /// setting existed read and write back unchanged).
    pub fn is_sensor(&self) -> bool {
        *self == Self::Sensor
    }

    /// Whether the policy is given zeros in place of the current window.
    pub fn hides_current(&self) -> bool {
        matches!(self, Self::Zero | Self::ZeroCurrent)
    }

    /// Whether the policy is given zeros in place of the history windows.
    pub fn hides_history(&self) -> bool {
        matches!(self, Self::Zero | Self::ZeroHistory)
    }

    /// What the policy is given zeros in place of, in words (none for the sensor).
    pub fn hidden(&self) -> Option<&'static str> {
        match self {
            Self::Sensor => None,
            Self::Zero => Some("the F/T sensor's windows"),
            Self::ZeroHistory => Some("the F/T history windows"),
            Self::ZeroCurrent => Some("the current F/T window"),
        }
    }
}

/// The setting's name, as on the command line: `sensor`, `zero`.
impl std::fmt::Display for ForceInput {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            ForceInput::Sensor => "sensor",
            ForceInput::Zero => "zero",
            ForceInput::ZeroHistory => "zero-history",
            ForceInput::ZeroCurrent => "zero-current",
        })
    }
}

/// A setting by its name; the inverse of `Display`.
impl std::str::FromStr for ForceInput {
    type Err = EvalError;
    fn from_str(name: &str) -> Result<Self, Self::Err> {
        match name {
            "sensor" => Ok(ForceInput::Sensor),
            "zero" => Ok(ForceInput::Zero),
            "zero-history" => Ok(ForceInput::ZeroHistory),
            "zero-current" => Ok(ForceInput::ZeroCurrent),
            _ => Err(EvalError::Config(format!(
                "unknown force input {name:?}: use sensor, zero, zero-history or zero-current"
            ))),
        }
    }
}

/// An actor given zeros in place of the F/T windows that `input` hides.
struct ZeroForce {
    actor: Box<dyn Actor>,
    input: ForceInput,
}

impl Actor for ZeroForce {
    fn reset(&mut self) -> Result<(), fact_core::ActorError> {
        self.actor.reset()
    }

    fn act(
        &mut self,
        obs: &Observation,
        seed: u64,
    ) -> Result<fact_core::ActionChunk, fact_core::ActorError> {
        // Once per policy call, not per control tick: a copy costs nothing beside the call.
        let mut seen = obs.clone();
        if self.input.hides_current() {
            seen.wrench.0.fill(0.0);
        }
        if self.input.hides_history() {
            for w in &mut seen.history {
                w.0.fill(0.0);
            }
        }
        self.actor.act(&seen, seed)
    }
}

/// An actor whose translations are smoothed over the executed steps, an exponential moving
/// average with weight `alpha` on each new action ([`EvalSpec::smooth`]): the policy's own
/// step-to-step jitter, which in the measured frame is the push force's, is damped, across
/// the chunk boundary too (the new chunk starts from the last action executed of the old one).
struct Smoothed {
    actor: Box<dyn Actor>,
    alpha: f32,
    execute: usize,
    last: Option<[f32; 3]>,
}

impl Actor for Smoothed {
    fn reset(&mut self) -> Result<(), fact_core::ActorError> {
        self.last = None;
        self.actor.reset()
    }

    fn act(
        &mut self,
        obs: &Observation,
        seed: u64,
    ) -> Result<fact_core::ActionChunk, fact_core::ActorError> {
        let mut chunk = self.actor.act(obs, seed)?;
        let dim = chunk.action_dim;
        if dim < 3 {
            return Ok(chunk);
        }
        let mut prev = self.last;
        for h in 0..chunk.horizon {
            let a = &mut chunk.data[h * dim..h * dim + 3];
            if let Some(p) = prev {
                for (v, q) in a.iter_mut().zip(p) {
                    *v = self.alpha * *v + (1.0 - self.alpha) * q;
                }
            }
            prev = Some([a[0], a[1], a[2]]);
            if h + 1 == self.execute.min(chunk.horizon) {
                self.last = prev;
            }
        }
        Ok(chunk)
    }
}

/// `actor` with the executed actions smoothed ([`Smoothed`]) when `alpha` is below 1.
fn with_smoothing(actor: Box<dyn Actor>, alpha: f32, execute: usize) -> Box<dyn Actor> {
    if alpha >= 1.0 {
        actor
    } else {
        Box::new(Smoothed {
            actor,
            alpha,
            execute,
            last: None,
        })
    }
}

/// `actor` as the evaluation gives it the sensor: unchanged, or behind [`ZeroForce`].
fn with_force_input(actor: Box<dyn Actor>, input: ForceInput) -> Box<dyn Actor> {
    if input.is_sensor() {
        actor
    } else {
        Box::new(ZeroForce { actor, input })
    }
}

/// What to evaluate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalSpec {
    /// Task.
    pub task: TaskId,
    /// Rollouts.
    pub rollouts: usize,
    /// Seed of rollout 0 (rollout `i` uses `seed + i`). Keep it away from the demonstration
    /// seeds (collection uses 0, 1, ...) so the policy is tested on unseen episodes.
    pub seed: u64,
    /// Actions executed from each chunk before the policy is asked again.
    pub execute: usize,
    /// Simulator settings (the paper's 60 s timeout by default).
    pub env: EnvConfig,
    /// What is evaluated, e.g. `checkpoint sha256:...` (none for actors without an identity):
    /// a log is never resumed against another policy.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub evaluated: Option<String>,
    /// What the policy is given of the F/T sensor (the sensor by default).
    #[serde(default, skip_serializing_if = "ForceInput::is_sensor")]
    pub force_input: ForceInput,
    /// Weight of each new action in an exponential moving average of the executed
    /// translations, in (0, 1]; 1, the default, is none. Damps the policy's step-to-step jitter.
    #[serde(default = "no_smoothing", skip_serializing_if = "is_no_smoothing")]
    pub smooth: f32,
}

fn no_smoothing() -> f32 {
    1.0
}

fn is_no_smoothing(alpha: &f32) -> bool {
    *alpha == 1.0
}

/// Default first evaluation seed: far from the demonstrations' 0, 1, 2, ...
pub const EVAL_SEED: u64 = 1_000_000;

/// Run one episode with `actor`; the simulator's divergence ends the rollout as a failure
/// labelled `unstable` rather than aborting the evaluation.
pub fn run_episode(
    env: &mut Env,
    actor: &mut dyn Actor,
    index: usize,
    seed: u64,
    execute: usize,
) -> Result<RolloutRecord, EvalError> {
    run_episode_traced(env, actor, index, seed, execute, None)
}

/// One 15 Hz step of a rollout, for a step-by-step look at what a policy did: the action it
/// sent, where that left the arm, what the F/T window showed and how far the task got.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StepRow {
    /// Policy step (1 for the first executed action).
    pub step: usize,
    /// Episode time after the step (s).
    pub time: f64,
    /// Policy call whose chunk this action came from (0 for the first).
    pub call: usize,
    /// Index of the action within its chunk (0: the step right after a replan).
    pub h: usize,
    /// Commanded translation (mm, relative to the measured pose, base frame).
    pub action_mm: [f32; 3],
    /// Tool centre point height after the step (mm).
    pub tcp_z_mm: f64,
    /// The controller's reference height after the step (mm): the commanded offset is its
    /// difference to the TCP's.
    pub reference_z_mm: f64,
    /// Mean push force over the new F/T window (N, along the tool axis, positive pressing).
    pub push_n: f64,
    /// Largest fall of the push force within the new window (N): a click shows as a fall.
    pub fall_n: f64,
    /// True contact force on the tool (N; ground truth, not observable).
    pub contact_n: f64,
    /// Task progress in [0, 1] (ground truth).
    pub progress: f64,
}

/// CSV header of [`StepRow`]s, one line per step with [`StepRow::csv`].
pub const STEP_CSV_HEADER: &str =
    "step,time,call,h,dx_mm,dy_mm,dz_mm,tcp_z_mm,reference_z_mm,push_n,fall_n,contact_n,progress";

impl StepRow {
    /// The row as one CSV line (no newline), in [`STEP_CSV_HEADER`]'s order.
    pub fn csv(&self) -> String {
        format!(
            "{},{:.4},{},{},{:.4},{:.4},{:.4},{:.4},{:.4},{:.3},{:.3},{:.3},{:.4}",
            self.step,
            self.time,
            self.call,
            self.h,
            self.action_mm[0],
            self.action_mm[1],
            self.action_mm[2],
            self.tcp_z_mm,
            self.reference_z_mm,
            self.push_n,
            self.fall_n,
            self.contact_n,
            self.progress
        )
    }
}

/// [`run_episode`], appending one [`StepRow`] per executed step to `rows` when given.
pub fn run_episode_traced(
    env: &mut Env,
    actor: &mut dyn Actor,
    index: usize,
    seed: u64,
    execute: usize,
    rows: Option<&mut Vec<StepRow>>,
) -> Result<RolloutRecord, EvalError> {
    run_episode_observed(env, actor, index, seed, execute, rows, None)
}

/// What sees each step of a rollout before it is taken: the environment, the observation the
/// policy's action answers and that action (a relabelling demonstrator, DAgger).
pub type StepHook<'a> = &'a mut dyn FnMut(&Env, &Observation, &[f32]) -> Result<(), EvalError>;

/// [`run_episode_traced`], calling `hook` before every step with the observation and the
/// action the policy takes on it.
pub fn run_episode_observed(
    env: &mut Env,
    actor: &mut dyn Actor,
    index: usize,
    seed: u64,
    execute: usize,
    mut rows: Option<&mut Vec<StepRow>>,
    mut hook: Option<StepHook<'_>>,
) -> Result<RolloutRecord, EvalError> {
    if execute == 0 {
        return Err(EvalError::Config("execute must be at least 1".into()));
    }
    let mut obs = env.reset(seed)?;
    let object_xy = env.goal().map(|g| [g.entry[0], g.entry[1]]);
    actor.reset()?;
    let mut trace = ForceTrace::new();
    trace.push(&obs);
    let mut closest = Closest::new(env);
    let mut calls = 0usize;
    let status = 'episode: loop {
        let chunk = actor.act(&obs, call_seed(seed, calls as u64))?;
        calls += 1;
        if chunk.horizon == 0 {
            return Err(EvalError::Actor("the actor returned an empty chunk".into()));
        }
        for h in 0..execute.min(chunk.horizon) {
            let action = chunk.step(h);
            if let Some(hook) = hook.as_deref_mut() {
                hook(env, &obs, action)?;
            }
            match env.step(action) {
                Ok((o, st)) => {
                    obs = o;
                    trace.push(&obs);
                    closest.update(env);
                    if let Some(rows) = rows.as_deref_mut() {
                        rows.push(step_row(env, &obs, action, rows.len() + 1, calls - 1, h));
                    }
                    if st.done() {
                        break 'episode Some(st);
                    }
                }
                Err(SimError::Unstable { time, seed }) => {
                    tracing::warn!(
                        "rollout {index}: physics diverged at {time:.3} s (seed {seed})"
                    );
                    break 'episode None;
                }
                Err(e) => return Err(e.into()),
            }
        }
    };
    let info = env
        .info()
        .ok_or_else(|| EvalError::Actor("the episode vanished".into()))?;
    let (success, failure) = match status {
        Some(Status::Success) => (true, None),
        Some(Status::Failed(m)) => (false, Some(m.name().to_string())),
        Some(Status::Running) => unreachable!("loop exits on done statuses only"),
        None => (false, Some("unstable".to_string())),
    };
    Ok(RolloutRecord {
        index,
        seed,
        task: env.task(),
        success,
        failure,
        duration: info.time,
        peak_force: info.peak_force,
        contact_onset: info.contact_onset,
        steps: info.steps,
        calls,
        closest_mm: closest.mm(),
        object_xy,
        trace,
    })
}

fn step_row(
    env: &Env,
    obs: &Observation,
    action: &[f32],
    step: usize,
    call: usize,
    h: usize,
) -> StepRow {
    let info = env.info();
    let (tcp, reference) = env.tcp_and_reference().unwrap_or(([0.0; 3], [0.0; 3]));
    StepRow {
        step,
        time: info.map_or(0.0, |i| i.time),
        call,
        h,
        action_mm: [action[0] * 1e3, action[1] * 1e3, action[2] * 1e3],
        tcp_z_mm: tcp[2] * 1e3,
        reference_z_mm: reference[2] * 1e3,
        push_n: obs.wrench.mean()[2] as f64,
        fall_n: obs.wrench.largest_fall(2, f64::NEG_INFINITY),
        contact_n: info.map_or(0.0, |i| i.contact_force),
        progress: info.map_or(0.0, |i| i.progress),
    }
}

/// The smallest horizontal distance between the tool centre point and the goal's entry point.
struct Closest {
    entry: Option<[f64; 2]>,
    best: f64,
}

impl Closest {
    fn new(env: &Env) -> Self {
        let entry = env.goal().map(|g| [g.entry[0], g.entry[1]]);
        let mut c = Self {
            entry,
            best: f64::INFINITY,
        };
        c.update(env);
        c
    }

    fn update(&mut self, env: &Env) {
        if let (Some(e), Some((tcp, _))) = (self.entry, env.tcp_and_reference()) {
            self.best = self.best.min((tcp[0] - e[0]).hypot(tcp[1] - e[1]));
        }
    }

    fn mm(&self) -> Option<f64> {
        self.best.is_finite().then_some(1e3 * self.best)
    }
}

/// Read a JSONL rollout log. A torn last line (a kill mid-write) is dropped; any other bad
/// line is an error naming the file and line. Records of another task or seed are refused.
pub fn read_log(path: &Path, spec: Option<&EvalSpec>) -> Result<Vec<RolloutRecord>, EvalError> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(EvalError::io(path, e)),
    };
    let lines: Vec<&str> = text.lines().collect();
    let mut out = Vec::new();
    for (n, line) in lines.iter().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let r: RolloutRecord = match serde_json::from_str(line) {
            Ok(r) => r,
            Err(_) if n + 1 == lines.len() && !text.ends_with('\n') => break,
            Err(e) => {
                return Err(EvalError::Log {
                    path: path.display().to_string(),
                    line: n + 1,
                    message: e.to_string(),
                });
            }
        };
        if let Some(s) = spec
            && (r.task != s.task || r.seed != s.seed + r.index as u64)
        {
            return Err(EvalError::Log {
                path: path.display().to_string(),
                line: n + 1,
                message: format!(
                    "rollout {} is task {} seed {}, but this evaluation is task {} from seed {}: use another --out",
                    r.index, r.task, r.seed, s.task, s.seed
                ),
            });
        }
        out.push(r);
    }
    Ok(out)
}

/// The settings of the evaluation whose rollouts a log holds: `<log>.spec.json`.
pub fn spec_path(log: &Path) -> PathBuf {
    let mut name = log.file_name().unwrap_or_default().to_os_string();
    name.push(".spec.json");
    log.with_file_name(name)
}

/// Record `spec` beside the log, or check that it is the one recorded: a log resumed with
/// other settings (rollout count aside) would mix two evaluations.
fn check_spec(log: &Path, spec: &EvalSpec) -> Result<(), EvalError> {
    let path = spec_path(log);
    let mut mine = serde_json::to_value(spec).map_err(|e| EvalError::Config(e.to_string()))?;
    mine.as_object_mut().map(|o| o.remove("rollouts"));
    match std::fs::read_to_string(&path) {
        Ok(text) => {
            let old: serde_json::Value =
                serde_json::from_str(&text).map_err(|e| EvalError::Log {
                    path: path.display().to_string(),
                    line: 1,
                    message: e.to_string(),
                })?;
            // Logs from before specs named what they evaluated cannot be checked: adopt this
            // evaluation's identity, and say so.
            let adopt = old.get("evaluated").is_none() && mine.get("evaluated").is_some();
            let mut compared = old.clone();
            if adopt && let (Some(o), Some(e)) = (compared.as_object_mut(), mine.get("evaluated")) {
                o.insert("evaluated".into(), e.clone());
            }
            if compared != mine {
                let diffs = fact_core::json_differences(&compared, &mine, "this evaluation");
                let hint = if diffs.iter().any(|d| d.starts_with("evaluated ")) {
                    " (the policy changed since these rollouts: a resumed or retrained run?)"
                } else {
                    ""
                };
                return Err(EvalError::Log {
                    path: path.display().to_string(),
                    line: 1,
                    message: format!(
                        "the rollouts here were run with other settings: {}{hint}; use another --out",
                        diffs.join(", ")
                    ),
                });
            }
            if adopt {
                tracing::warn!(
                    "{}: recorded before evaluations named their policy; its rollouts are taken to be of {}",
                    path.display(),
                    mine.get("evaluated")
                        .map(|e| e.to_string())
                        .unwrap_or_default()
                );
                let text = serde_json::to_string_pretty(&mine)
                    .map_err(|e| EvalError::Config(e.to_string()))?;
                fact_core::atomic_write(&path, text.as_bytes())
                    .map_err(|e| EvalError::io(&path, e))?;
            }
            Ok(())
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            let text = serde_json::to_string_pretty(&mine)
                .map_err(|e| EvalError::Config(e.to_string()))?;
            fact_core::atomic_write(&path, text.as_bytes()).map_err(|e| EvalError::io(&path, e))
        }
        Err(e) => Err(EvalError::io(&path, e)),
    }
}

/// Write records to a JSONL file atomically, sorted by index (so the bytes do not depend on
/// the order in which workers finished).
pub fn write_log(path: &Path, records: &[RolloutRecord]) -> Result<(), EvalError> {
    let mut sorted: Vec<&RolloutRecord> = records.iter().collect();
    sorted.sort_by_key(|r| r.index);
    let mut text = String::new();
    for r in sorted {
        text.push_str(&serde_json::to_string(r).map_err(|e| EvalError::Config(e.to_string()))?);
        text.push('\n');
    }
    fact_core::atomic_write(path, text.as_bytes()).map_err(|e| EvalError::io(path, e))
}

/// The lock of rollout log `log` (`<log>.lock`), taken for the whole evaluation.
fn take_log_lock(log: &Path) -> Result<fact_core::PidLock, EvalError> {
    if let Some(dir) = log.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| EvalError::io(dir, e))?;
    }
    let lock = log.with_extension("jsonl.lock");
    fact_core::PidLock::take(&lock).map_err(|e| match e {
        fact_core::LockError::Held { pid } => EvalError::Busy {
            path: log.display().to_string(),
            pid,
        },
        fact_core::LockError::Io(e) => EvalError::io(&lock, e),
    })
}

/// Run `spec.rollouts` rollouts on `workers` threads, each with its own environment and an
/// actor from `make_actor`. With `log`, rollouts already in it are skipped (resume) and each
/// new one is appended as it finishes; at the end the log is rewritten sorted by index. A log
/// holding more rollouts than asked for keeps them all (they were paid for); the first
/// `spec.rollouts` are returned.
/// `on_done` sees each finished rollout (for progress bars). Returns all records by index.
pub fn evaluate(
    spec: &EvalSpec,
    workers: usize,
    make_actor: &(dyn Fn() -> Result<Box<dyn Actor>, EvalError> + Sync),
    log: Option<&Path>,
    on_done: &(dyn Fn(&RolloutRecord) + Sync),
) -> Result<Vec<RolloutRecord>, EvalError> {
    spec.env
        .validate()
        .map_err(|e| EvalError::Config(e.to_string()))?;
    if spec.execute == 0 {
        return Err(EvalError::Config("execute must be at least 1".into()));
    }
    if !(spec.smooth > 0.0 && spec.smooth <= 1.0) {
        return Err(EvalError::Config(format!(
            "smooth must be in (0, 1], got {}",
            spec.smooth
        )));
    }
    let mut done: BTreeMap<usize, RolloutRecord> = BTreeMap::new();
    // Rollouts of the log beyond `spec.rollouts`: kept in it, not returned.
    let mut beyond: Vec<RolloutRecord> = Vec::new();
    // One process at a time per log: two appending to it would mix their rollouts, and the
    // spec beside it could name the other one's policy.
    let _lock = match log {
        Some(p) => Some(take_log_lock(p)?),
        None => None,
    };
    if let Some(p) = log {
        // What killed writes of the summary or spec left beside the log.
        if let Some(dir) = p.parent().filter(|d| !d.as_os_str().is_empty()) {
            fact_core::remove_stale_temps(dir).map_err(|e| EvalError::io(dir, e))?;
        }
        check_spec(p, spec)?;
        for r in read_log(p, Some(spec))? {
            if r.index < spec.rollouts {
                done.insert(r.index, r);
            } else {
                beyond.push(r);
            }
        }
        // Drop a torn line now, so appends start on a clean line.
        let all: Vec<RolloutRecord> = done.values().chain(&beyond).cloned().collect();
        write_log(p, &all)?;
    }
    let todo: Vec<usize> = (0..spec.rollouts)
        .filter(|i| !done.contains_key(i))
        .collect();
    let appender = match log {
        Some(p) => Some(Mutex::new(
            std::fs::OpenOptions::new()
                .append(true)
                .create(true)
                .open(p)
                .map_err(|e| EvalError::io(p, e))?,
        )),
        None => None,
    };
    let results: Mutex<Vec<RolloutRecord>> = Mutex::new(Vec::new());
    let log_path: PathBuf = log.map(Path::to_path_buf).unwrap_or_default();
    fact_core::work::for_each_item(
        &todo,
        workers,
        || {
            let env = Env::new(spec.task, spec.env.clone())?;
            let actor = with_force_input(make_actor()?, spec.force_input);
            Ok((env, with_smoothing(actor, spec.smooth, spec.execute)))
        },
        |(env, actor), &i| {
            let seed = spec.seed + i as u64;
            let r = run_episode(env, actor.as_mut(), i, seed, spec.execute).map_err(|e| {
                EvalError::Rollout {
                    index: i,
                    seed,
                    message: e.to_string(),
                }
            })?;
            if let Some(a) = &appender {
                let line = serde_json::to_string(&r).expect("serialisable") + "\n";
                let mut f = a.lock().expect("lock");
                f.write_all(line.as_bytes())
                    .and_then(|_| f.flush())
                    .map_err(|e| EvalError::io(&log_path, e))?;
            }
            on_done(&r);
            results.lock().expect("lock").push(r);
            Ok(())
        },
        EvalError::Actor,
    )?;
    for r in results.into_inner().expect("lock") {
        done.insert(r.index, r);
    }
    let all: Vec<RolloutRecord> = done.into_values().collect();
    if let Some(p) = log {
        let kept: Vec<RolloutRecord> = all.iter().chain(&beyond).cloned().collect();
        write_log(p, &kept)?;
    }
    Ok(all)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Chunks of 4 actions whose z alternates -2, -1 mm from one call to the next and within.
    struct Jitter(f32);

    impl Actor for Jitter {
        fn reset(&mut self) -> Result<(), fact_core::ActorError> {
            self.0 = 0.0;
            Ok(())
        }

        fn act(
            &mut self,
            _obs: &Observation,
            _seed: u64,
        ) -> Result<fact_core::ActionChunk, fact_core::ActorError> {
            self.0 += 1.0;
            let mut data = vec![0.0f32; 4 * 7];
            for h in 0..4 {
                data[h * 7] = self.0;
                data[h * 7 + 2] = if h % 2 == 0 { -2.0 } else { -1.0 };
                data[h * 7 + 6] = 9.0;
            }
            Ok(fact_core::ActionChunk::new(4, 7, data).unwrap())
        }
    }

    #[test]
    fn smoothing_averages_the_executed_translations_across_chunks() {
        let obs = Observation::blank(0, 8, 14, "");
        let mut a = with_smoothing(Box::new(Jitter(0.0)), 0.5, 2);
        let first = a.act(&obs, 0).unwrap();
        let z: Vec<f32> = (0..4).map(|h| first.step(h)[2]).collect();
        // The first action is the policy's own; then each is half the new one and half the last.
        assert_eq!(z, vec![-2.0, -1.5, -1.75, -1.375]);
        // The next chunk starts from the last action executed of this one (its second), not
        // from its unexecuted tail; only the translation is averaged.
        let second = a.act(&obs, 1).unwrap();
        assert_eq!(second.step(0)[2], 0.5 * -2.0 + 0.5 * -1.5);
        assert_eq!(second.step(0)[0], 0.5 * 2.0 + 0.5 * 1.0);
        assert_eq!(second.step(0)[6], 9.0);
        // A reset forgets the last action; a weight of 1 changes nothing.
        a.reset().unwrap();
        assert_eq!(a.act(&obs, 0).unwrap().step(0)[2], -2.0);
        let mut plain = with_smoothing(Box::new(Jitter(0.0)), 1.0, 2);
        assert_eq!(plain.act(&obs, 0).unwrap().step(1)[2], -1.0);
    }

    #[test]
    fn records_round_trip_through_json_bit_for_bit() {
        // A resumed evaluation compares records read back from its log with fresh ones.
        let mut x = 0.123_456_789_f64;
        for i in 0..10_000 {
            x = (x * 3.987_654_321 + 0.5).fract() * 10f64.powi(i % 7 - 2);
            let back: f64 = serde_json::from_str(&serde_json::to_string(&x).unwrap()).unwrap();
            assert_eq!(back.to_bits(), x.to_bits(), "{x:?}");
        }
    }
}
