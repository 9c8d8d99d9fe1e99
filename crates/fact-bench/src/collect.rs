//! Scripted demonstrations into a LeRobot v3.0 dataset (`fact collect`, a protocol's data
//! stage), and the simulator settings a dataset or checkpoint records.

use std::path::Path;
use std::time::Instant;

use fact_core::{Observation, TaskId};
use fact_data::{Dataset, DatasetSpec, DatasetWriter, EpisodeRecord, Frame};
use fact_sim::{ACTION_DIM, Env, EnvConfig, Status, demonstrator_aiming};
use indicatif::{ProgressBar, ProgressStyle};

use crate::{BenchError, Context, Result};

/// Names of the state dimensions the simulator writes.
pub const STATE_NAMES: [&str; 14] = [
    "x", "y", "z", "qw", "qx", "qy", "qz", "q1", "q2", "q3", "q4", "q5", "q6", "q7",
];
/// Names of the action dimensions.
pub const ACTION_NAMES: [&str; ACTION_DIM] = ["dx", "dy", "dz", "dax", "day", "daz", "gripper"];

/// A progress bar labelled `what`, in the style of every long job here.
pub fn bar(len: u64, what: &str) -> ProgressBar {
    let b = ProgressBar::new(len);
    b.set_style(
        ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} {elapsed_precise} eta {eta}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    b.set_message(what.to_string());
    b
}

/// Runs one demonstration; returns the record and the wall time.
pub fn demonstrate(env: &mut Env, task: TaskId, seed: u64, far_aim: f64) -> Result<EpisodeRecord> {
    let mut obs: Observation = env.reset(seed)?;
    let mut demonstrator = demonstrator_aiming(task, seed, far_aim);
    let mut frames = Vec::new();
    let status = loop {
        let goal = env.goal().context("episode running")?.clone();
        let mut action = demonstrator.act(&obs, &goal);
        // Where the demonstrator slipped, the recording keeps what it meant (DART).
        let mut recorded = demonstrator.intended().unwrap_or(action);
        // Both in the dataset's action frame, converted before the step (from the same pose).
        env.from_measured(&mut action)?;
        env.from_measured(&mut recorded)?;
        let (next, status) = env.step(&action)?;
        frames.push(Frame {
            images: std::mem::take(&mut obs.images),
            state: std::mem::take(&mut obs.state),
            wrench: obs.wrench.clone(),
            action: recorded.to_vec(),
        });
        obs = next;
        if status.done() {
            break status;
        }
    };
    let (success, failure) = match status {
        Status::Success => (true, None),
        Status::Failed(f) => (false, Some(f.name().to_string())),
        Status::Running => unreachable!("loop ends when done"),
    };
    Ok(EpisodeRecord {
        task: task.instruction().to_string(),
        frames,
        success,
        failure,
        seed,
    })
}

/// The dataset spec of a simulated recording. A demonstrator aiming from afar (`far_aim` > 0,
/// m) is recorded beside the simulator's settings (`meta/simulator.json`'s `demonstrator`) and
/// in what the collection is, so a resume with another aim is refused; without it both are
/// as they always were.
pub(crate) fn spec(cfg: &EnvConfig, task: TaskId, seed: u64, far_aim: f64) -> DatasetSpec {
    let mut recording = serde_json::json!({ "task": task.name(), "seed": seed });
    let mut simulator = serde_json::json!({ "env": cfg });
    if far_aim > 0.0 {
        recording["far_aim"] = far_aim.into();
        simulator["demonstrator"] = serde_json::json!({ "far_aim": far_aim });
    }
    DatasetSpec {
        recording: Some(recording),
        fps: fact_core::POLICY_HZ as u32,
        image_size: [cfg.image_size, cfg.image_size],
        state_names: STATE_NAMES.iter().map(|s| s.to_string()).collect(),
        action_names: ACTION_NAMES.iter().map(|s| s.to_string()).collect(),
        simulator: Some(simulator),
        video: false,
    }
}

/// The simulator settings a dataset was recorded with (none for other datasets).
pub fn recorded_env(dataset: &Path) -> Result<Option<EnvConfig>> {
    let Some(v) = Dataset::open(dataset)?.simulator()? else {
        return Ok(None);
    };
    env_of(&v, &format!("{}: meta/simulator.json", dataset.display())).map(Some)
}

/// The `env` of recorded simulator settings (a dataset's `meta/simulator.json`, a checkpoint's
/// `fact.simulator`); `what` names where they were read.
pub fn env_of(simulator: &serde_json::Value, what: &str) -> Result<EnvConfig> {
    serde_json::from_value(simulator["env"].clone())
        .with_context(|| format!("{what} has no valid `env`"))
}

/// Parallel workers by default: one per core.
pub fn default_workers() -> usize {
    std::thread::available_parallelism().map_or(2, |n| n.get())
}

/// How a collection writes: without a progress bar, and with the cameras as video.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct CollectOptions {
    /// No progress bar or resume message.
    pub quiet: bool,
    /// The cameras as AV1 MP4 video ([`DatasetSpec::video`]) instead of PNG images.
    pub video: bool,
    /// The demonstrators' aim error from afar (m per horizontal axis, corrected as they close
    /// in; [`fact_sim::FarAim`]); 0: none.
    pub far_aim: f64,
}

/// Records `episodes` demonstrations into `out` with `workers` threads; resumes a staged run.
/// Returns the wall time and the outcomes.
pub fn collect_into(
    task: TaskId,
    episodes: usize,
    seed: u64,
    out: &Path,
    workers: usize,
    cfg: EnvConfig,
    options: CollectOptions,
) -> Result<(f64, Vec<fact_data::EpisodeInfo>)> {
    let far_aim = options.far_aim;
    let make: &Recorders = &|| {
        Ok(Box::new(move |env: &mut Env, s| {
            demonstrate(env, task, s, far_aim)
        }))
    };
    let run = Recording {
        task,
        episodes,
        seed,
        out,
        workers,
        spec: DatasetSpec {
            video: options.video,
            ..spec(&cfg, task, seed, far_aim)
        },
        cfg,
        quiet: options.quiet,
        what: "collect",
    };
    run.record(make)
}

/// What records one episode of a worker's environment from its seed.
pub(crate) type Recorder<'a> = Box<dyn FnMut(&mut Env, u64) -> Result<EpisodeRecord> + 'a>;
/// What makes each worker's [`Recorder`].
pub(crate) type Recorders<'a> = dyn Fn() -> Result<Recorder<'a>> + Sync + 'a;

/// A resumable, parallel recording of episodes `seed..seed + episodes` into a dataset.
pub(crate) struct Recording<'a> {
    pub task: TaskId,
    pub episodes: usize,
    pub seed: u64,
    pub out: &'a Path,
    pub workers: usize,
    pub spec: DatasetSpec,
    pub cfg: EnvConfig,
    pub quiet: bool,
    /// The progress bar's verb.
    pub what: &'a str,
}

impl Recording<'_> {
    /// Records the episodes not yet staged, each worker with its own environment and
    /// recorder from `make` (and a one-thread pool for any network it runs: workers are the
    /// parallelism); returns the wall time and the outcomes.
    pub(crate) fn record(self, make: &Recorders<'_>) -> Result<(f64, Vec<fact_data::EpisodeInfo>)> {
        let Recording {
            task,
            episodes,
            seed,
            out,
            workers,
            spec,
            cfg,
            quiet,
            what,
        } = self;
        cfg.validate()?;
        let writer = DatasetWriter::create(out, spec)?;
        let done: std::collections::BTreeSet<usize> = writer.staged()?.into_iter().collect();
        let todo: Vec<usize> = (0..episodes).filter(|i| !done.contains(i)).collect();
        if !done.is_empty() && !quiet {
            eprintln!(
                "resuming: {} of {episodes} episodes already recorded in {}",
                done.len(),
                out.display()
            );
        }
        let started = Instant::now();
        let pb = if quiet {
            ProgressBar::hidden()
        } else {
            bar(episodes as u64, &format!("{what} {task}"))
        };
        pb.set_position(done.len() as u64);
        let result = fact_core::work::for_each_item(
            &todo,
            workers,
            || Ok((Env::new(task, cfg.clone())?, make()?)),
            |(env, recorder), &i| {
                let seed = seed + i as u64;
                recorder(env, seed)
                    .and_then(|ep| writer.stage(i, &ep).map_err(Into::into))
                    .map_err(|e| BenchError::Context {
                        context: format!("episode {i} (seed {seed})"),
                        cause: Box::new(e),
                    })?;
                pb.inc(1);
                Ok(())
            },
            BenchError::Invalid,
        );
        pb.finish_and_clear();
        result?;
        writer.finalize()?;
        let wall = started.elapsed().as_secs_f64();
        Ok((wall, Dataset::open(out)?.episodes().to_vec()))
    }
}
