//! A policy's own rollouts labelled by the demonstrator (`fact dagger`): DAgger's data step
//! (Ross, Gordon and Bagnell, "A Reduction of Imitation Learning and Structured Prediction to
//! No-Regret Online Learning", AISTATS 2011). The policy drives every step; beside it the
//! task's demonstrator ([`fact_sim::relabeller_for`]) is fed the same observations, and told
//! by the simulator whether the tip is in the hole (or on the cap) and whether the part is
//! seated (the button latched), and says what it would do; that is what the dataset records as
//! the action. Trained on its
//! demonstrations and these, a policy learns what to do in the states its own mistakes lead
//! to: pushing on past a click it could have felt, stopping short of a seat.

use std::path::Path;

use fact_core::{Observation, TaskId};
use fact_data::{EpisodeRecord, Frame};
use fact_eval::rollout::run_episode_observed;
use fact_eval::{Actor, EvalError};
use fact_nn::DeviceKind;
use fact_sim::{Env, EnvConfig, relabeller_for};

use crate::collect::{Recorder, Recorders, Recording, spec};
use crate::eval::{checkpoint_identity, policy_actor};
use crate::{Context, Result};

/// Default first seed of relabelled rollouts: away from the demonstrations' 0, 1, ... and the
/// evaluations' 1 000 000, ...
pub const DAGGER_SEED: u64 = 500_000;

/// One rollout of `actor` from `seed`, executing `execute` actions of each chunk, every
/// frame's action the relabeller's. The episode's outcome is the policy's.
pub fn relabelled_episode(
    env: &mut Env,
    actor: &mut dyn Actor,
    task: TaskId,
    seed: u64,
    execute: usize,
) -> Result<EpisodeRecord> {
    let mut labeller = relabeller_for(task, seed);
    let mut frames: Vec<Frame> = Vec::new();
    let mut hook = |env: &Env, obs: &Observation, _taken: &[f32]| -> Result<(), EvalError> {
        let goal = env
            .goal()
            .ok_or_else(|| EvalError::Actor("the episode has no goal".into()))?;
        labeller.told(env.truth().unwrap_or_default());
        let mut label = labeller.act(obs, goal);
        // In the dataset's action frame, as a recording converts it, from the same pose.
        env.from_measured(&mut label)?;
        frames.push(Frame {
            images: obs.images.clone(),
            state: obs.state.clone(),
            wrench: obs.wrench.clone(),
            action: label.to_vec(),
        });
        Ok(())
    };
    let r = run_episode_observed(env, actor, 0, seed, execute, None, Some(&mut hook))?;
    Ok(EpisodeRecord {
        task: task.instruction().to_string(),
        frames,
        success: r.success,
        failure: r.failure,
        seed,
    })
}

/// What [`relabel_into`] records.
#[derive(Debug, Clone)]
pub struct Relabelling<'a> {
    /// The policy that drives the rollouts.
    pub checkpoint: &'a Path,
    /// Task.
    pub task: TaskId,
    /// Rollouts.
    pub episodes: usize,
    /// Seed of rollout 0 (rollout `i` uses `seed + i`).
    pub seed: u64,
    /// Actions executed from each chunk before the policy is asked again.
    pub execute: usize,
    /// The simulator, as the checkpoint's data was recorded ([`crate::eval::env_for`]).
    pub env: EnvConfig,
    /// Where the policy runs.
    pub device: DeviceKind,
}

/// Records `r.episodes` relabelled rollouts into the dataset `out` with `workers` threads;
/// resumes a staged run (the dataset's spec names the checkpoint's content hash, so a run is
/// never resumed against another policy). Returns the wall time and the outcomes.
pub fn relabel_into(
    r: &Relabelling<'_>,
    out: &Path,
    workers: usize,
    quiet: bool,
) -> Result<(f64, Vec<fact_data::EpisodeInfo>)> {
    if r.execute == 0 {
        bail!("execute must be at least 1");
    }
    let mut spec = spec(&r.env, r.task, r.seed, 0.0);
    spec.recording = Some(serde_json::json!({
        "task": r.task.name(),
        "seed": r.seed,
        "relabelled": {
            "policy": checkpoint_identity(r.checkpoint)?,
            "execute": r.execute,
        },
    }));
    let (checkpoint, device, task, execute) = (r.checkpoint, r.device, r.task, r.execute);
    let make: &Recorders = &|| {
        let mut actor = policy_actor(checkpoint, device)
            .with_context(|| format!("loading {}", checkpoint.display()))?;
        let rec: Recorder = Box::new(move |env: &mut Env, seed| {
            relabelled_episode(env, actor.as_mut(), task, seed, execute)
        });
        Ok(rec)
    };
    Recording {
        task: r.task,
        episodes: r.episodes,
        seed: r.seed,
        out,
        workers,
        spec,
        cfg: r.env.clone(),
        quiet,
        what: "relabel",
    }
    .record(make)
}
