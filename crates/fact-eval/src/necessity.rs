//! Does a task need force? The force demonstrator against families of agents that never read
//! the F/T sensor ([`fact_sim::agents`]), each tuned over a parameter sweep whose values are
//! taken from the demonstrations (the push force, depth and time at which the demonstrator
//! released), on the same seeded episodes, without cameras.
//!
//! A task needs force when the best force-free agent stays well below the demonstrator. The
//! sweep picks each family's best on the evaluation episodes themselves, which flatters the
//! force-free agents: the figures are upper bounds of what such an agent reaches.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use fact_core::TaskId;
use fact_sim::agents::{AgentSpec, Family, ForceFree};
use fact_sim::demonstrators::push_force;
use fact_sim::{Env, EnvConfig, Status, demonstrator_for};

use crate::EvalError;
use crate::stats::{Counts, Z95, wilson};

/// Settings of a necessity check.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NecessityConfig {
    /// Evaluation episodes per agent.
    pub episodes: usize,
    /// Demonstrations the sweep's values are taken from (seeds 0..n, as `fact collect`'s).
    pub calibration: usize,
    /// Seed of the first evaluation episode.
    pub seed: u64,
    /// Parallel workers.
    pub workers: usize,
    /// Episode time limit (s): the demonstrators finish in under 20 s.
    pub timeout: f64,
}

impl Default for NecessityConfig {
    fn default() -> Self {
        Self {
            episodes: 50,
            calibration: 20,
            seed: 2_000_000,
            workers: 2,
            timeout: 30.0,
        }
    }
}

/// What the demonstrations say about one task's push: per successful demonstration, the push
/// force (N), the depth below the surface first pushed on (m), the height below the entry point
/// (m) and the time since the push began (s) at which the demonstrator released.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Calibration {
    /// Push forces at release (N).
    pub forces: Vec<f64>,
    /// Depths at release (m).
    pub depths: Vec<f64>,
    /// Push times at release (s).
    pub times: Vec<f64>,
    /// Heights below the entry point at release (m).
    pub heights: Vec<f64>,
}

/// One agent's outcome.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AgentResult {
    /// The agent.
    pub spec: AgentSpec,
    /// Its parameters, printed.
    pub description: String,
    /// Successes out of episodes.
    pub counts: Counts,
}

/// One task's check.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TaskResult {
    /// The task.
    pub task: TaskId,
    /// The force demonstrator on the evaluation episodes.
    pub demonstrator: Counts,
    /// The values the sweep was built from.
    pub calibration: Calibration,
    /// Every force-free agent of the sweep.
    pub agents: Vec<AgentResult>,
}

impl TaskResult {
    /// The family's best agent (ties: the first in sweep order).
    pub fn best(&self, family: Family) -> Option<&AgentResult> {
        self.agents.iter().filter(|a| a.spec.family == family).fold(
            None,
            |best: Option<&AgentResult>, a| match best {
                Some(b) if b.counts.successes >= a.counts.successes => Some(b),
                _ => Some(a),
            },
        )
    }

    /// The best force-free agent of all families.
    pub fn best_force_free(&self) -> Option<&AgentResult> {
        Family::ALL.iter().filter_map(|&f| self.best(f)).fold(
            None,
            |best: Option<&AgentResult>, a| match best {
                Some(b) if b.counts.successes >= a.counts.successes => Some(b),
                _ => Some(a),
            },
        )
    }
}

/// A success rate with its Wilson 95 % interval.
pub fn rate_interval(c: Counts) -> (f64, f64, f64) {
    let (lo, hi) = wilson(c, Z95);
    (c.rate(), lo, hi)
}

/// The `q` quantile of `v` (nearest rank on the sorted values; `None` when empty).
fn quantile(v: &[f64], q: f64) -> Option<f64> {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let i = ((s.len() as f64 - 1.0) * q).round() as usize;
    s.get(i).copied()
}

/// The agents tried on `task`: offsets around the demonstrations' median push force (0.7 to
/// 1.3 times it), depths, heights and times at their 10 to 90 % quantiles, probing steps of 1 to
/// 4 mm, and force scales of 0.8 to 1.25 for the reconstruction.
pub fn sweep(task: TaskId, cal: &Calibration, stiffness: f64) -> Vec<AgentSpec> {
    let median_force = quantile(&cal.forces, 0.5).unwrap_or(5.0);
    let offset = |k: f64| k * median_force / stiffness;
    let quantiles = [0.1, 0.3, 0.5, 0.7, 0.9];
    let mut out = Vec::new();
    let mut add = |family: Family, offset: f64, param: f64| {
        if family.applies(task) {
            out.push(AgentSpec {
                family,
                offset,
                param,
            });
        }
    };
    for k in [0.7, 0.85, 1.0, 1.15, 1.3] {
        for still in [3.0, 8.0] {
            add(Family::Stall, offset(k), still);
        }
    }
    for q in quantiles {
        if let Some(d) = quantile(&cal.depths, q) {
            add(Family::Depth, offset(1.1), d);
        }
        if let Some(h) = quantile(&cal.heights, q) {
            add(Family::Height, offset(1.1), h);
        }
        if let Some(t) = quantile(&cal.times, q) {
            add(Family::Time, offset(1.0), t);
        }
    }
    for k in [0.85, 1.0, 1.15] {
        for on in [1.0, 3.0] {
            add(Family::Periodic, offset(k), on);
        }
    }
    for k in [1.0, 1.3] {
        for step in [0.001, 0.002, 0.003, 0.004] {
            add(Family::Probe, offset(k), step);
        }
    }
    for scale in [0.8, 0.9, 1.0, 1.1, 1.25] {
        add(Family::Reconstruct, 0.0, scale);
    }
    out
}

/// Steps an agent that has released for good is given for the task to register the release.
const AFTER_RELEASE: usize = 23;

/// One demonstration: whether it succeeded, and its release (force, depth, time) if it had one.
fn demonstration(env: &mut Env, task: TaskId, seed: u64) -> Result<Outcome, EvalError> {
    let mut obs = env.reset(seed)?;
    // The demonstrator as it records datasets, slips included.
    let mut demonstrator = demonstrator_for(task, seed);
    let mut start: Option<(f64, f64)> = None;
    let mut release = None;
    let mut t = 0.0;
    loop {
        let goal = env
            .goal()
            .cloned()
            .ok_or(EvalError::Config("no goal".into()))?;
        let mut a = demonstrator.act(&obs, &goal);
        let z = obs.state[2] as f64;
        if demonstrator.pushing() {
            let (t0, z0) = *start.get_or_insert((t, z));
            // The step on which the demonstrator decided to let go, from what it felt then.
            if release.is_none() && demonstrator.released() {
                release = Some([push_force(&obs, 6), z0 - z, t - t0, goal.entry[2] - z]);
            }
        }
        env.from_measured(&mut a)?;
        let (o, st) = env.step(&a)?;
        obs = o;
        t += 1.0 / fact_core::POLICY_HZ;
        if st.done() {
            return Ok((st == Status::Success, release));
        }
    }
}

/// One episode of a force-free agent: whether it succeeded.
fn agent_episode(
    env: &mut Env,
    task: TaskId,
    spec: AgentSpec,
    seed: u64,
) -> Result<bool, EvalError> {
    let mut obs = env.reset(seed)?;
    let mut agent = ForceFree::new(task, spec, seed, env.config().control.stiffness_pos);
    let mut after = 0;
    loop {
        let goal = env
            .goal()
            .cloned()
            .ok_or(EvalError::Config("no goal".into()))?;
        let mut a = agent.act(&obs, &goal);
        env.from_measured(&mut a)?;
        let (o, st) = env.step(&a)?;
        obs = o;
        if st.done() {
            return Ok(st == Status::Success);
        }
        if agent.finished() {
            after += 1;
            if after > AFTER_RELEASE {
                return Ok(false);
            }
        }
    }
}

/// One episode's outcome: success, and for a demonstration its release (force, depth, time,
/// height).
type Outcome = (bool, Option<[f64; 4]>);

enum Job {
    Demo(u64),
    Agent(usize, u64),
}

/// Runs `jobs` on `workers` threads, each with its own environment.
fn run_jobs(
    task: TaskId,
    env_cfg: &EnvConfig,
    workers: usize,
    jobs: Vec<Job>,
    specs: &[AgentSpec],
    progress: &(dyn Fn() + Sync),
) -> Result<Vec<Outcome>, EvalError> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(workers.max(1))
        .build()
        .map_err(|e| EvalError::Config(format!("thread pool: {e}")))?;
    pool.install(|| {
        jobs.par_iter()
            .map_init(
                || Env::new(task, env_cfg.clone()),
                |env, job| {
                    let env = env.as_mut().map_err(|e| EvalError::Config(e.to_string()))?;
                    let out = match *job {
                        Job::Demo(seed) => demonstration(env, task, seed)?,
                        Job::Agent(i, seed) => (agent_episode(env, task, specs[i], seed)?, None),
                    };
                    progress();
                    Ok(out)
                },
            )
            .collect()
    })
}

/// The number of episodes [`check_task`] runs for `task` (for progress bars).
pub fn episode_count(task: TaskId, cfg: &NecessityConfig) -> usize {
    // The sweep's size does not depend on the calibration's values, only on which are present.
    let cal = Calibration {
        forces: vec![1.0],
        depths: vec![0.01],
        times: vec![1.0],
        heights: vec![0.01],
    };
    cfg.calibration + cfg.episodes * (1 + sweep(task, &cal, 1500.0).len())
}

/// The necessity check of one task: calibration demonstrations, the demonstrator and every
/// agent of the sweep on the evaluation episodes. `progress` is called after each episode.
pub fn check_task(
    task: TaskId,
    cfg: &NecessityConfig,
    progress: &(dyn Fn() + Sync),
) -> Result<TaskResult, EvalError> {
    if cfg.episodes == 0 {
        return Err(EvalError::Config("episodes must be at least 1".into()));
    }
    let env_cfg = EnvConfig {
        cameras: false,
        timeout: cfg.timeout,
        ..Default::default()
    };
    let stiffness = env_cfg.control.stiffness_pos;
    let calib = run_jobs(
        task,
        &env_cfg,
        cfg.workers,
        (0..cfg.calibration as u64).map(Job::Demo).collect(),
        &[],
        progress,
    )?;
    let mut cal = Calibration::default();
    for (ok, rel) in &calib {
        if let (true, Some([f, d, t, h])) = (ok, rel) {
            cal.forces.push(*f);
            cal.depths.push(*d);
            cal.times.push(*t);
            cal.heights.push(*h);
        }
    }
    let specs = sweep(task, &cal, stiffness);
    let seeds: Vec<u64> = (0..cfg.episodes as u64).map(|i| cfg.seed + i).collect();
    let mut jobs: Vec<Job> = seeds.iter().map(|&s| Job::Demo(s)).collect();
    for i in 0..specs.len() {
        jobs.extend(seeds.iter().map(|&s| Job::Agent(i, s)));
    }
    let out = run_jobs(task, &env_cfg, cfg.workers, jobs, &specs, progress)?;
    let n = cfg.episodes;
    let count = |chunk: &[Outcome]| {
        Counts::new(
            chunk.iter().filter(|r| r.0).count() as u32,
            chunk.len() as u32,
        )
    };
    let agents = specs
        .iter()
        .enumerate()
        .map(|(i, s)| AgentResult {
            spec: *s,
            description: s.describe(),
            counts: count(&out[n * (i + 1)..n * (i + 2)]),
        })
        .collect();
    Ok(TaskResult {
        task,
        demonstrator: count(&out[..n]),
        calibration: cal,
        agents,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cal() -> Calibration {
        Calibration {
            forces: vec![6.0, 6.4, 6.2],
            depths: vec![0.012, 0.02, 0.016],
            times: vec![2.0, 4.0, 3.0],
            heights: vec![0.014, 0.022, 0.018],
        }
    }

    #[test]
    fn the_sweep_takes_its_values_from_the_demonstrations() {
        let specs = sweep(TaskId::Key, &cal(), 1500.0);
        let of = |f: Family| specs.iter().filter(|s| s.family == f).count();
        assert_eq!(
            Family::ALL.map(of),
            [10, 5, 5, 5, 6, 8, 5],
            "stall, depth, height, time, periodic, probe, reconstruct"
        );
        // Offsets around the median force (6.2 N at 1.5 kN/m: 4.13 mm).
        let stall: Vec<f64> = specs
            .iter()
            .filter(|s| s.family == Family::Stall)
            .map(|s| s.offset)
            .collect();
        assert!((stall[4] - 6.2 / 1500.0).abs() < 1e-12, "{stall:?}");
        // Depths and times are the demonstrations' quantiles.
        let depths: Vec<f64> = specs
            .iter()
            .filter(|s| s.family == Family::Depth)
            .map(|s| s.param)
            .collect();
        assert_eq!(depths, vec![0.012, 0.016, 0.016, 0.016, 0.02]);
        // Erasing has nothing to stop: only the periodic push and the reconstruction.
        let erase = sweep(TaskId::Erase, &cal(), 1500.0);
        assert!(
            erase
                .iter()
                .all(|s| matches!(s.family, Family::Periodic | Family::Reconstruct))
        );
        assert_eq!(erase.len(), 11);
    }

    #[test]
    fn the_best_agent_is_the_most_successful() {
        let specs = sweep(TaskId::Button, &cal(), 1500.0);
        let agents: Vec<AgentResult> = specs
            .iter()
            .enumerate()
            .map(|(i, s)| AgentResult {
                spec: *s,
                description: s.describe(),
                counts: Counts::new((i % 7) as u32, 10),
            })
            .collect();
        let r = TaskResult {
            task: TaskId::Button,
            demonstrator: Counts::new(10, 10),
            calibration: cal(),
            agents,
        };
        for f in Family::ALL {
            let best = r.best(f).unwrap().counts.successes;
            let max = r
                .agents
                .iter()
                .filter(|a| a.spec.family == f)
                .map(|a| a.counts.successes)
                .max()
                .unwrap();
            assert_eq!(best, max, "{f:?}");
        }
        assert_eq!(r.best_force_free().unwrap().counts.successes, 6);
    }
}
