//! `fact bench --protocol P.toml`: the paper's experiments end to end. Stages, each cached in
//! the output folder and resumed after a kill:
//!
//! 1. `data/<task>`: scripted demonstrations (`fact collect`);
//! 2. `base/<variant>`: the pretrained base, one per backbone variant, on every task's
//!    demonstrations with the base config (the Beta schedule: the stand-in for pi0.5 / pi0);
//! 3. `runs/<method>/<task>`: post-training from the base (LoRA or full); with `[dagger]`,
//!    then for each round `r` the post-trained policy's rollouts labelled by the demonstrator
//!    (`runs/<method>/<task>/dagger-<r>/data`) and a post-training from the base on the
//!    demonstrations and every round's rollouts so far (`dagger-<r>`); then
//!    `runs/<method>/<task>/eval`: the last policy's rollouts and their summary;
//! 4. `report/`: the tables, CSV / JSON, plots (`fact report`).
//!
//! The work of step 3 is a list of (method, task) jobs in protocol order; `--only` keeps the
//! jobs of some tables, `--shard i/N` keeps job k when k mod N = i, and each shard builds the
//! data and bases it needs (so on a shared filesystem run `--only base` once first).

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use crate::{BenchError, Context, Result};
use fact_core::TaskId;
use fact_eval::{EVAL_SEED, EvalSpec, Summary};
use fact_nn::DeviceKind;
use fact_policy::{ForceConfig, ForceMethod, ImageHead, NoiseSchedule, Variant};
use fact_sim::EnvConfig;
use fact_train::{SourceConfig, TrainConfig};
use serde::{Deserialize, Serialize};

use crate::collect::collect_into;
use crate::eval::run_eval;
use crate::train::run_training;

/// The main job's protocol, embedded so that `fact quickstart` needs no file.
pub const QUICKSTART: &str = include_str!("../../../configs/quickstart.toml");

/// One method of the protocol: a backbone variant, a schedule and a force method, parsed when
/// the protocol is read (a misspelt name is refused there, with the method's name).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "MethodFile", into = "MethodFile")]
pub struct Method {
    /// Short name (folder names, table references).
    pub name: String,
    /// Name in tables and plots.
    pub label: String,
    /// Backbone variant.
    pub variant: Variant,
    /// Post-training noise schedule.
    pub schedule: NoiseSchedule,
    /// The schedule as the protocol file writes it (`ln`, `ln:0.5`, ...).
    pub schedule_name: String,
    /// Force method.
    pub force: ForceMethod,
    /// Force-to-noise: N(0, 1) in place of the F/T stream.
    pub noise: bool,
}

/// A `[[method]]` as written in a protocol file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct MethodFile {
    name: String,
    label: String,
    /// pi05, pi0, pi0_adarms.
    #[serde(default = "default_variant")]
    variant: Variant,
    /// beta, ln, ln:M, ln:M,S, uniform, beta:A,B.
    schedule: String,
    /// One of [`ForceMethod::NAMES`].
    #[serde(default = "default_force")]
    force: String,
    #[serde(default)]
    noise: bool,
}

impl TryFrom<MethodFile> for Method {
    type Error = String;
    fn try_from(m: MethodFile) -> Result<Self, String> {
        let at =
            |what: &str, e: fact_policy::PolicyError| format!("method {:?}: {what}: {e}", m.name);
        Ok(Self {
            schedule: m.schedule.parse().map_err(|e| at("schedule", e))?,
            force: m.force.parse().map_err(|e| at("force", e))?,
            schedule_name: m.schedule,
            name: m.name,
            label: m.label,
            variant: m.variant,
            noise: m.noise,
        })
    }
}

impl From<Method> for MethodFile {
    fn from(m: Method) -> Self {
        Self {
            force: m.force.to_string(),
            name: m.name,
            label: m.label,
            variant: m.variant,
            schedule: m.schedule_name,
            noise: m.noise,
        }
    }
}

fn default_variant() -> Variant {
    Variant::Pi05
}

fn default_force() -> String {
    "none".into()
}

/// One table of the report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Table {
    /// Short name (`--only`, file names).
    pub name: String,
    /// Caption.
    pub title: String,
    /// Rows, by method name.
    pub methods: Vec<String>,
    /// The method p-values are computed against (one-sided Fisher), if any.
    #[serde(default)]
    pub baseline: Option<String>,
    /// Per-row baselines instead (same order as `methods`, "" for none): the paired tests
    /// of the paper's force-to-noise table.
    #[serde(default)]
    pub baselines: Option<Vec<String>>,
    /// Columns (default: every protocol task).
    #[serde(default)]
    pub tasks: Option<Vec<TaskId>>,
    /// For sweeps: the x value of each method (same order), plotted as success rate over x.
    #[serde(default)]
    pub sweep: Option<Vec<f64>>,
    /// The x axis name of a sweep.
    #[serde(default)]
    pub sweep_label: Option<String>,
    /// The paper's success rates (%) for this table, by method: one per table task, in the
    /// table's task order. The report prints them in brackets beside the measured ones.
    #[serde(default)]
    pub paper: std::collections::BTreeMap<String, Vec<f64>>,
}

impl Table {
    /// The method row `m` is tested against, if any (never itself).
    pub fn baseline_of(&self, m: &str) -> Option<&str> {
        let b = match &self.baselines {
            Some(v) => self
                .methods
                .iter()
                .position(|x| x == m)
                .and_then(|i| v.get(i))
                .map(String::as_str),
            None => self.baseline.as_deref(),
        };
        b.filter(|b| !b.is_empty() && *b != m)
    }
}

fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

/// A whole protocol file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Protocol {
    /// Name, shown in the report.
    pub name: String,
    /// Why these sizes (shown in the report).
    #[serde(default)]
    pub notes: String,
    /// Tasks with demonstrations (and the base's training data).
    pub tasks: Vec<TaskId>,
    /// Demonstrations per task.
    pub demos: usize,
    /// Seed of demonstration 0.
    #[serde(default)]
    pub demo_seed: u64,
    /// The demonstrators' aim error from afar (m, standard deviation per horizontal axis):
    /// they fly towards a place this far off and correct as they close in
    /// ([`fact_sim::FarAim`]); 0 (the default): straight flights.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub demo_far_aim: f64,
    /// Square image size of data and policy.
    #[serde(default = "default_image")]
    pub image_size: usize,
    /// Rollouts per (method, task).
    pub rollouts: usize,
    /// Seed of rollout 0.
    #[serde(default = "default_eval_seed")]
    pub eval_seed: u64,
    /// Actions executed per chunk.
    #[serde(default = "default_execute")]
    pub execute: usize,
    /// Episode time limit (s).
    #[serde(default = "default_timeout")]
    pub timeout: f64,
    /// Object placement, for demonstrations and rollouts (default the paper's 32 x 20 cm).
    #[serde(default)]
    pub workspace: fact_sim::Workspace,
    /// What the actions' translation is relative to, in demonstrations and rollouts (default
    /// the measured pose; see [`fact_sim::ActionFrame`]).
    #[serde(default, skip_serializing_if = "fact_sim::ActionFrame::is_measured")]
    pub action_frame: fact_sim::ActionFrame,
    /// The image encoder of every policy, base and post-trained alike (default the grid);
    /// it replaces any `[base.policy.vision]` or `[post.policy.vision]`, as `image_size` does.
    #[serde(default, skip_serializing_if = "ImageHead::is_default")]
    pub vision: ImageHead,
    /// Pretrain the image encoder to localise the objects before the base (`[vision_pretrain]`;
    /// none by default): the stand-in for the web-scale pretraining of pi0.5's vision-language
    /// backbone, which includes object localisation. See [`VisionPretrain`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vision_pretrain: Option<VisionPretrain>,
    /// Base pretraining (its `source` is set by the bench; `schedule` should stay Beta).
    pub base: TrainConfig,
    /// Post-training (its `schedule` and force method are set per method).
    pub post: TrainConfig,
    /// DAgger rounds after each post-training (`[dagger]`; none by default). See [`Dagger`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dagger: Option<Dagger>,
    /// The methods.
    #[serde(rename = "method")]
    pub methods: Vec<Method>,
    /// The tables.
    #[serde(rename = "table")]
    pub tables: Vec<Table>,
}

fn default_image() -> usize {
    64
}

/// Localisation pretraining of the image encoder (`fact probe localise` on every task's
/// demonstrations, the objects' places read from the simulator): the CNN and its token head
/// learn to regress the offset from the tool to the object, and the bases start from that
/// encoder (`init_vision`). A flow-matching loss alone teaches a CPU-sized encoder to find an
/// object slowly (most of a base's budget), and a LoRA post-training never changes it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VisionPretrain {
    /// Optimizer steps.
    #[serde(default = "default_pretrain_steps")]
    pub steps: u64,
    /// Frames per step.
    #[serde(default = "default_pretrain_batch")]
    pub batch_size: usize,
    /// Seed of the weights and the batches.
    #[serde(default)]
    pub seed: u64,
}

/// DAgger after post-training (Ross, Gordon and Bagnell, AISTATS 2011; [`crate::dagger`]):
/// each method's post-trained policy drives `episodes` rollouts of its task, the demonstrator
/// labels every state they visit, and the method is post-trained again from the base, with the
/// post-training's config, on its demonstrations and those rollouts. Every method gets the same
/// rounds, each on its own rollouts. The stand-in for the on-policy corrections a teleoperator
/// gives a real robot's policy (HG-DAgger, Kelly et al., ICRA 2019): behaviour cloning alone
/// never shows a policy the states its own mistakes lead to.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Dagger {
    /// Rounds (each: rollouts, then a post-training on everything so far).
    #[serde(default = "default_rounds")]
    pub rounds: usize,
    /// Labelled rollouts per round.
    pub episodes: usize,
    /// Seed of round 1's rollout 0; round `r` starts at `seed + (r - 1) x episodes` (default
    /// away from the demonstrations' and the evaluations' seeds).
    #[serde(default = "default_dagger_seed")]
    pub seed: u64,
}

fn default_rounds() -> usize {
    1
}

fn default_dagger_seed() -> u64 {
    crate::dagger::DAGGER_SEED
}

fn default_pretrain_steps() -> u64 {
    1500
}

fn default_pretrain_batch() -> usize {
    32
}
fn default_eval_seed() -> u64 {
    EVAL_SEED
}
fn default_execute() -> usize {
    8
}
fn default_timeout() -> f64 {
    60.0
}

/// A (method, task) job.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
pub struct Job {
    /// Method name.
    pub method: String,
    /// Task.
    pub task: TaskId,
}

impl Protocol {
    /// Read and check a protocol file; errors name the file and the field.
    pub fn from_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading protocol {}", path.display()))?;
        Self::from_toml(&text).with_context(|| format!("protocol {}", path.display()))
    }

    /// Parse and check TOML text.
    pub fn from_toml(text: &str) -> Result<Self> {
        let raw: toml::Table = toml::from_str(text)?;
        fact_train::reject_non_finite(&raw).map_err(|e| BenchError::Invalid(e.to_string()))?;
        let p: Self = toml::from_str(text)?;
        p.validate()?;
        Ok(p)
    }

    /// Check references and values.
    pub fn validate(&self) -> Result<()> {
        if self.tasks.is_empty() || self.demos == 0 || self.rollouts == 0 || self.execute == 0 {
            bail!("tasks, demos, rollouts and execute must be non-empty / at least 1");
        }
        if !(0.0..=0.05).contains(&self.demo_far_aim) {
            bail!("demo_far_aim: {} m is not in [0, 0.05]", self.demo_far_aim);
        }
        self.base.validate().context("[base]")?;
        self.env()
            .validate()
            .context("workspace / timeout / image_size")?;
        self.post.validate().context("[post]")?;
        if let Some(d) = &self.dagger
            && (d.rounds == 0 || d.episodes == 0)
        {
            bail!(
                "[dagger]: rounds ({}) and episodes ({}) must be at least 1",
                d.rounds,
                d.episodes
            );
        }
        let mut names = BTreeSet::new();
        for m in &self.methods {
            if !names.insert(m.name.as_str()) {
                bail!("method {:?} is defined twice", m.name);
            }
            if m.name.is_empty() || m.name.contains(['/', '\\', '.']) {
                bail!("method name {:?} must be a plain folder name", m.name);
            }
        }
        for t in &self.tables {
            if let Some(b) = &t.baselines
                && b.len() != t.methods.len()
            {
                bail!(
                    "table {:?}: baselines has {} entries for {} methods",
                    t.name,
                    b.len(),
                    t.methods.len()
                );
            }
            let pairs = t.baselines.iter().flatten().filter(|b| !b.is_empty());
            for m in t.methods.iter().chain(&t.baseline).chain(pairs) {
                if !names.contains(m.as_str()) {
                    bail!(
                        "table {:?} names method {m:?}, which is not defined",
                        t.name
                    );
                }
            }
            for task in t.tasks.iter().flatten() {
                if !self.tasks.contains(task) {
                    bail!("table {:?} uses task {task}, not in `tasks`", t.name);
                }
            }
            let n_tasks = self.table_tasks(t).len();
            for (m, v) in &t.paper {
                if !t.methods.contains(m) {
                    bail!(
                        "table {:?}: paper names method {m:?}, which is not a row of the table",
                        t.name
                    );
                }
                if v.len() != n_tasks {
                    bail!(
                        "table {:?}: paper.{m} has {} values for {n_tasks} tasks",
                        t.name,
                        v.len()
                    );
                }
                if let Some(x) = v.iter().find(|x| !(0.0..=100.0).contains(*x)) {
                    bail!(
                        "table {:?}: paper.{m} holds {x}, not a success rate in percent",
                        t.name
                    );
                }
            }
            if let Some(x) = &t.sweep
                && x.len() != t.methods.len()
            {
                bail!(
                    "table {:?}: sweep has {} values for {} methods",
                    t.name,
                    x.len(),
                    t.methods.len()
                );
            }
        }
        Ok(())
    }

    /// What decides the jobs' results: the protocol without its presentation (notes, method
    /// labels and tables). Two protocols with the same experiment share a bench folder.
    pub fn experiment(&self) -> Self {
        let mut e = self.clone();
        e.notes.clear();
        e.tables.clear();
        for m in &mut e.methods {
            m.label.clear();
        }
        e
    }

    /// A method by name.
    pub fn method(&self, name: &str) -> Option<&Method> {
        self.methods.iter().find(|m| m.name == name)
    }

    /// A table's tasks.
    pub fn table_tasks(&self, t: &Table) -> Vec<TaskId> {
        t.tasks.clone().unwrap_or_else(|| self.tasks.clone())
    }

    /// Every job of the selected tables (all when `only` is empty), in protocol order, each
    /// once.
    pub fn jobs(&self, only: &[String]) -> Result<Vec<Job>> {
        for o in only {
            if !self.tables.iter().any(|t| &t.name == o) {
                bail!(
                    "--only {o:?}: no such table (tables: {})",
                    self.tables
                        .iter()
                        .map(|t| t.name.as_str())
                        .collect::<Vec<_>>()
                        .join(", ")
                );
            }
        }
        let mut out: Vec<Job> = Vec::new();
        for t in &self.tables {
            if !only.is_empty() && !only.contains(&t.name) {
                continue;
            }
            let pairs = t.baselines.iter().flatten().filter(|b| !b.is_empty());
            for m in t.methods.iter().chain(&t.baseline).chain(pairs) {
                for task in self.table_tasks(t) {
                    let j = Job {
                        method: m.clone(),
                        task,
                    };
                    if !out.contains(&j) {
                        out.push(j);
                    }
                }
            }
        }
        Ok(out)
    }

    /// The base training config of a variant, reading `datasets`, its image encoder started
    /// from `encoder` when given (the localisation pretraining's).
    pub fn base_config(
        &self,
        variant: Variant,
        datasets: &[PathBuf],
        encoder: Option<&Path>,
    ) -> Result<TrainConfig> {
        let mut c = self.base.clone();
        let mut p = c.policy_config()?.with_variant(variant);
        p.vision.image_size = self.image_size;
        p.vision.set_head(&self.vision);
        c.policy = Some(p);
        c.source = SourceConfig::Lerobot {
            paths: datasets.iter().map(|d| d.display().to_string()).collect(),
            features: Default::default(),
        };
        c.init = None;
        c.init_vision = encoder.map(|e| e.display().to_string());
        c.lora = None;
        c.validate()?;
        Ok(c)
    }

    /// The post-training config of a method on one task's dataset, from `base`.
    pub fn post_config(&self, m: &Method, dataset: &Path, base: &Path) -> Result<TrainConfig> {
        self.post_config_on(m, &[dataset.to_path_buf()], base)
    }

    /// [`Protocol::post_config`] on several datasets (a DAgger round's).
    pub fn post_config_on(
        &self,
        m: &Method,
        datasets: &[PathBuf],
        base: &Path,
    ) -> Result<TrainConfig> {
        let mut c = self.post.clone();
        let mut p = c.policy_config()?.with_variant(m.variant);
        p.vision.image_size = self.image_size;
        p.vision.set_head(&self.vision);
        p.force = ForceConfig {
            method: m.force.clone(),
            noise: m.noise,
        };
        c.policy = Some(p);
        c.schedule = m.schedule;
        c.source = SourceConfig::Lerobot {
            paths: datasets.iter().map(|d| d.display().to_string()).collect(),
            features: Default::default(),
        };
        c.init = Some(base.display().to_string());
        c.validate()?;
        Ok(c)
    }

    /// The simulator settings of demonstrations and rollouts.
    pub fn env(&self) -> EnvConfig {
        EnvConfig {
            image_size: self.image_size,
            timeout: self.timeout,
            workspace: self.workspace,
            control: fact_sim::ControlConfig {
                action_frame: self.action_frame,
                ..Default::default()
            },
            ..Default::default()
        }
    }

    /// The evaluation of one job.
    pub fn eval_spec(&self, task: TaskId) -> EvalSpec {
        EvalSpec {
            task,
            rollouts: self.rollouts,
            seed: self.eval_seed,
            execute: self.execute,
            env: self.env(),
            evaluated: None,
            force_input: Default::default(),
            smooth: 1.0,
        }
    }
}

/// The layout of a bench folder.
pub struct Layout(pub PathBuf);

impl Layout {
    /// The protocol as run.
    pub fn protocol(&self) -> PathBuf {
        self.0.join("protocol.toml")
    }
    /// A task's demonstrations.
    pub fn data(&self, task: TaskId) -> PathBuf {
        self.0.join("data").join(task.name())
    }
    /// The image encoder of the localisation pretraining.
    pub fn encoder(&self) -> PathBuf {
        self.0.join("base").join("encoder.safetensors")
    }
    /// A variant's base run.
    pub fn base(&self, variant: Variant) -> PathBuf {
        self.0.join("base").join(variant.to_string())
    }
    /// A job's training run.
    pub fn run(&self, method: &str, task: TaskId) -> PathBuf {
        self.0.join("runs").join(method).join(task.name())
    }
    /// A job's DAgger round `round` (from 1): its post-training run; its labelled rollouts
    /// are in `data` inside it.
    pub fn dagger(&self, method: &str, task: TaskId, round: usize) -> PathBuf {
        self.run(method, task).join(format!("dagger-{round}"))
    }
    /// A job's evaluation.
    pub fn eval(&self, method: &str, task: TaskId) -> PathBuf {
        self.run(method, task).join("eval")
    }
    /// The report.
    pub fn report(&self) -> PathBuf {
        self.0.join("report")
    }
    /// The wall time of each stage that ran, one [`StageTime`] a line, over every invocation.
    pub fn timings(&self) -> PathBuf {
        self.0.join("timings.jsonl")
    }
}

/// The stages of a protocol, in the order they run.
pub const STAGES: [&str; 7] = [
    "collection",
    "encoder",
    "base",
    "post-training",
    "dagger rollouts",
    "dagger post-training",
    "rollouts",
];

/// One stage's wall time in one invocation: a line of [`Layout::timings`]. A stage found done
/// writes none; one killed midway writes none either (its time up to the kill is lost, the
/// invocation that finishes it writes the rest).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StageTime {
    /// One of [`STAGES`].
    pub stage: String,
    /// What it was: a task, a variant, `method task`.
    pub what: String,
    /// Seconds.
    pub seconds: f64,
}

/// Append `stage`'s time since `t` to the folder's timings.
fn log_time(layout: &Layout, stage: &str, what: &str, t: std::time::Instant) -> Result<()> {
    use std::io::Write as _;
    let line = serde_json::to_string(&StageTime {
        stage: stage.into(),
        what: what.into(),
        seconds: t.elapsed().as_secs_f64(),
    })? + "\n";
    let path = layout.timings();
    std::fs::OpenOptions::new()
        .append(true)
        .create(true)
        .open(&path)
        .and_then(|mut f| f.write_all(line.as_bytes()))
        .with_context(|| format!("appending to {}", path.display()))
}

/// Every stage time recorded in `layout` (a torn last line, from a kill while it was
/// written, is skipped).
pub fn stage_times(layout: &Layout) -> Result<Vec<StageTime>> {
    let path = layout.timings();
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
    };
    Ok(text
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect())
}

/// The wall time per stage of every invocation into `layout`, one line per stage that ran
/// and the total, e.g. `post-training   3.2 h (64 runs)`.
pub fn breakdown(layout: &Layout) -> Result<String> {
    use std::fmt::Write as _;
    let times = stage_times(layout)?;
    let fmt = |s: f64| {
        if s >= 5400.0 {
            format!("{:.1} h", s / 3600.0)
        } else {
            format!("{:.1} min", s / 60.0)
        }
    };
    let mut out = String::new();
    let mut total = 0.0;
    for stage in STAGES {
        let of: Vec<&StageTime> = times.iter().filter(|t| t.stage == stage).collect();
        if of.is_empty() {
            continue;
        }
        let s: f64 = of.iter().map(|t| t.seconds).sum();
        total += s;
        let _ = writeln!(out, "  {stage:<20} {:>9} ({} runs)", fmt(s), of.len());
    }
    let _ = writeln!(out, "  {:<20} {:>9}", "total", fmt(total));
    Ok(out)
}

/// What to run of a protocol.
pub struct RunOptions {
    /// Tables to run (empty: all); `base` alone runs only the data and bases.
    pub only: Vec<String>,
    /// This shard, of how many.
    pub shard: (usize, usize),
    /// Parallel rollouts / collection workers.
    pub workers: usize,
    /// Where training and rollouts run.
    pub device: DeviceKind,
}

/// Run (or resume) a protocol into `out`; returns the jobs this shard finished.
pub fn run(p: &Protocol, text: &str, out: &Path, opt: &RunOptions) -> Result<Vec<Job>> {
    let layout = Layout(out.to_path_buf());
    let stored = layout.protocol();
    if stored.is_file() {
        let old = Protocol::from_file(&stored)?;
        if old.experiment() != p.experiment() {
            bail!(
                "{} holds a bench of a different protocol ({}); use another --out, or delete it to start over",
                out.display(),
                stored.display()
            );
        }
        if old != *p {
            // Only notes, labels or tables changed: the cached results stand, the report
            // shows the new presentation.
            fact_core::atomic_write(&stored, text.as_bytes())
                .with_context(|| format!("writing {}", stored.display()))?;
            tracing::info!(
                "{}: notes, labels or tables updated from the protocol given",
                stored.display()
            );
        }
    } else {
        fact_core::atomic_write(&stored, text.as_bytes())
            .with_context(|| format!("writing {}", stored.display()))?;
    }
    let base_only = opt.only.iter().any(|o| o == "base");
    let only: Vec<String> = opt.only.iter().filter(|o| *o != "base").cloned().collect();
    let all = if base_only && only.is_empty() {
        Vec::new()
    } else {
        p.jobs(&only)?
    };
    let mine: Vec<Job> = all
        .iter()
        .enumerate()
        .filter(|(k, _)| k % opt.shard.1 == opt.shard.0)
        .map(|(_, j)| j.clone())
        .collect();
    let mut variants: Vec<Variant> = Vec::new();
    for j in &mine {
        let v = p.method(&j.method).expect("validated").variant;
        if !variants.contains(&v) {
            variants.push(v);
        }
    }
    if base_only && variants.is_empty() {
        for m in &p.methods {
            if !variants.contains(&m.variant) {
                variants.push(m.variant);
            }
        }
    }
    let started = std::time::Instant::now();
    // 1. Demonstrations (every task: the bases train on all of them).
    let mut datasets = Vec::new();
    for &task in &p.tasks {
        let dir = layout.data(task);
        if !fact_data::format::info_file(&dir).is_file() {
            eprintln!("[data] {task}: {} demonstrations", p.demos);
            let t = std::time::Instant::now();
            collect_into(
                task,
                p.demos,
                p.demo_seed,
                &dir,
                opt.workers,
                p.env(),
                crate::collect::CollectOptions {
                    far_aim: p.demo_far_aim,
                    ..Default::default()
                },
            )?;
            log_time(&layout, "collection", task.name(), t)?;
        }
        datasets.push(dir);
    }
    // 2. The image encoder's localisation pretraining, then the bases.
    let encoder = match &p.vision_pretrain {
        Some(v) => {
            let (t, done) = (std::time::Instant::now(), layout.encoder().is_file());
            let path = pretrain_encoder(p, v, &datasets, &layout, opt.device)?;
            if !done {
                log_time(&layout, "encoder", "localisation pretraining", t)?;
            }
            Some(path)
        }
        None => None,
    };
    for &v in &variants {
        let dir = layout.base(v);
        let cfg = p.base_config(v, &datasets, encoder.as_deref())?;
        let t = std::time::Instant::now();
        if train_cached(cfg, &dir, opt.device, &format!("[base {v}]"))?.1 {
            log_time(&layout, "base", &v.to_string(), t)?;
        }
    }
    // 3. Post-training and evaluation.
    let n = mine.len();
    let jobs_started = std::time::Instant::now();
    let mut ran = 0usize;
    for (k, j) in mine.iter().enumerate() {
        let m = p.method(&j.method).expect("validated");
        let base = layout.base(m.variant).join("checkpoint.safetensors");
        let run_dir = layout.run(&m.name, j.task);
        let cfg = p.post_config(m, &layout.data(j.task), &base)?;
        let tag = format!("[{}/{n}] {} {}", k + 1, m.name, j.task);
        let eval_dir = layout.eval(&m.name, j.task);
        let cached = eval_dir.join("summary.json").is_file();
        let what = format!("{} {}", m.name, j.task);
        let t = std::time::Instant::now();
        let (mut ck, trained) = train_cached(cfg, &run_dir, opt.device, &format!("{tag} train"))?;
        if trained {
            log_time(&layout, "post-training", &what, t)?;
        }
        if let Some(d) = &p.dagger {
            ck = dagger_rounds(p, d, m, j.task, &layout, ck, &base, opt, &tag)?;
        }
        let spec = p.eval_spec(j.task);
        let t = std::time::Instant::now();
        let s: Summary = run_eval(
            &ck,
            &spec,
            opt.workers,
            opt.device,
            &eval_dir,
            &format!("{tag} eval"),
        )?;
        if !cached {
            log_time(&layout, "rollouts", &what, t)?;
            ran += 1;
        }
        // The rest at this invocation's pace so far (FACT's history jobs train slower than the
        // plain ones, so early estimates run short).
        let left = match ran {
            0 => String::new(),
            r => format!(
                ", about {:.0} min left",
                jobs_started.elapsed().as_secs_f64() / 60.0 / r as f64 * (n - k - 1) as f64
            ),
        };
        eprintln!(
            "{tag}: {}/{} ({:.1} %)  [{:.0} min elapsed{left}]",
            s.successes,
            s.rollouts,
            100.0 * s.rate,
            started.elapsed().as_secs_f64() / 60.0
        );
    }
    eprintln!(
        "wall time by stage, every run into {}:\n{}",
        out.display(),
        breakdown(&layout)?
    );
    Ok(mine)
}

/// A job's DAgger rounds from its post-trained checkpoint `ck`, each stage cached; returns the
/// last round's checkpoint.
#[allow(clippy::too_many_arguments)]
fn dagger_rounds(
    p: &Protocol,
    d: &Dagger,
    m: &Method,
    task: TaskId,
    layout: &Layout,
    mut ck: PathBuf,
    base: &Path,
    opt: &RunOptions,
    tag: &str,
) -> Result<PathBuf> {
    let what = format!("{} {task}", m.name);
    let mut datasets = vec![layout.data(task)];
    for r in 1..=d.rounds {
        let dir = layout.dagger(&m.name, task, r);
        let data = dir.join("data");
        if !fact_data::format::info_file(&data).is_file() {
            eprintln!("{tag} DAgger round {r}: {} labelled rollouts", d.episodes);
            let t = std::time::Instant::now();
            let relabel = crate::dagger::Relabelling {
                checkpoint: &ck,
                task,
                episodes: d.episodes,
                seed: d.seed + (r as u64 - 1) * d.episodes as u64,
                execute: p.execute,
                env: p.env(),
                device: opt.device,
            };
            crate::dagger::relabel_into(&relabel, &data, opt.workers, false)?;
            log_time(layout, "dagger rollouts", &format!("{what} round {r}"), t)?;
        }
        datasets.push(data);
        let cfg = p.post_config_on(m, &datasets, base)?;
        let t = std::time::Instant::now();
        let (next, trained) = train_cached(
            cfg,
            &dir,
            opt.device,
            &format!("{tag} DAgger round {r} train"),
        )?;
        if trained {
            log_time(
                layout,
                "dagger post-training",
                &format!("{what} round {r}"),
                t,
            )?;
        }
        ck = next;
    }
    Ok(ck)
}

/// The localisation pretraining's encoder file, trained unless it is there (minutes: a kill
/// starts it again; the file is written at the end, atomically).
fn pretrain_encoder(
    p: &Protocol,
    v: &VisionPretrain,
    datasets: &[PathBuf],
    layout: &Layout,
    device: DeviceKind,
) -> Result<PathBuf> {
    let path = layout.encoder();
    if path.is_file() {
        return Ok(path);
    }
    eprintln!(
        "[encoder] localisation pretraining: {} steps on {} tasks",
        v.steps,
        datasets.len()
    );
    let args = crate::localise::ProbeConfig {
        dataset: datasets.to_vec(),
        encoder: p.vision.encoder,
        keypoints: p.vision.keypoints,
        coords: p.vision.coords,
        image_shift: 0,
        steps: v.steps,
        batch_size: v.batch_size,
        every: 3,
        held_out: 0.2,
        seed: v.seed,
        from: None,
        frozen: false,
        save_encoder: Some(path.clone()),
        device,
    };
    std::fs::create_dir_all(layout.0.join("base"))?;
    let policy = p.base.policy_config()?;
    let r = crate::localise::probe_localise(&args, &policy)?;
    fact_core::atomic_write(
        &layout.0.join("base").join("encoder-probe.json"),
        serde_json::to_string_pretty(&r)?.as_bytes(),
    )?;
    print!("{}", crate::localise::table(&r));
    Ok(path)
}

/// Train into `dir` unless its checkpoint is complete; resume a partial one. Returns the
/// checkpoint path.
/// The run's checkpoint, trained (or resumed) unless it has its steps; and whether it trained.
fn train_cached(
    cfg: TrainConfig,
    dir: &Path,
    device: DeviceKind,
    label: &str,
) -> Result<(PathBuf, bool)> {
    let ck = dir.join("checkpoint.safetensors");
    if ck.is_file() && fact_train::trainer::checkpoint_step(&ck)?.unwrap_or(0) >= cfg.steps {
        return Ok((ck, false));
    }
    let resume = ck.is_file();
    run_training(cfg, dir, device, resume, label)?;
    Ok((ck, true))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_protocol_with_a_non_finite_number_is_refused_naming_the_field() {
        let text = QUICKSTART.replace("timeout = 60.0", "timeout = nan");
        assert_ne!(text, QUICKSTART, "the quickstart sets its timeout");
        let err = format!("{:#}", Protocol::from_toml(&text).unwrap_err());
        assert!(err.contains("timeout") && err.contains("finite"), "{err}");
    }

    #[test]
    fn the_demonstrators_aim_from_afar_is_read_checked_and_left_out_when_off() {
        let q = QUICKSTART;
        let p = Protocol::from_toml(q).unwrap();
        assert_eq!(p.demo_far_aim, 0.0);
        let with = |v: &str| {
            q.replacen(
                "demos = 100\n",
                &format!("demos = 100\ndemo_far_aim = {v}\n"),
                1,
            )
        };
        assert_ne!(with("0.008"), q, "the quickstart has 100 demonstrations");
        assert_eq!(
            Protocol::from_toml(&with("0.008")).unwrap().demo_far_aim,
            0.008
        );
        for bad in ["-0.001", "0.2", "nan"] {
            let err = format!("{:#}", Protocol::from_toml(&with(bad)).unwrap_err());
            assert!(
                err.contains("demo_far_aim") || err.contains("finite"),
                "{bad}: {err}"
            );
        }
        // Off, it is not written back: the protocols recorded before it serialise as they did.
        let text = toml::to_string(&p).unwrap();
        assert!(!text.contains("demo_far_aim"), "{text}");
    }

    #[test]
    fn a_misspelt_force_method_or_schedule_is_refused_naming_the_method() {
        let q = QUICKSTART;
        for (from, to, what) in [
            ("force = \"fact\"", "force = \"fakt\"", "fakt"),
            ("schedule = \"ln\"", "schedule = \"lnn\"", "lnn"),
        ] {
            let text = q.replacen(from, to, 1);
            assert_ne!(text, q, "the quickstart has {from}");
            let err = format!("{:#}", Protocol::from_toml(&text).unwrap_err());
            assert!(
                err.contains("method \"fact\"") && err.contains(what),
                "{err}"
            );
        }
    }

    #[test]
    fn a_protocol_file_is_written_back_as_it_names_things() {
        let text = "name = \"x\"\nlabel = \"X\"\nschedule = \"ln:0.5\"\nforce = \"fact-no-gate\"\n";
        let m: Method = toml::from_str(text).unwrap();
        assert_eq!(m.schedule, NoiseSchedule::LogitNormal { m: 0.5, s: 1.0 });
        assert!(matches!(&m.force, ForceMethod::Fact(f) if !f.gate && f.history));
        let back = toml::to_string(&m).unwrap();
        assert!(
            back.contains("schedule = \"ln:0.5\"") && back.contains("force = \"fact-no-gate\""),
            "{back}"
        );
    }

    #[test]
    fn the_quickstart_protocol_is_the_issues_main_job() {
        let p = Protocol::from_toml(QUICKSTART).unwrap();
        // One force-critical task, pi0.5 against FACT, 40 rollouts each, with a p-value.
        assert_eq!(p.tasks.len(), 1);
        assert!(matches!(
            p.tasks[0],
            TaskId::Button | TaskId::Erase | TaskId::Key
        ));
        assert_eq!(p.rollouts, 40);
        let main = &p.tables[0];
        let [a, b] = &main.methods[..] else {
            panic!("{main:?}")
        };
        let (a, b) = (p.method(a).unwrap(), p.method(b).unwrap());
        assert_eq!(
            (a.schedule, a.force.to_string()),
            (NoiseSchedule::pi05(), "none".to_string())
        );
        assert_eq!(
            (b.schedule, b.force.to_string()),
            (NoiseSchedule::fact(), "fact".to_string())
        );
        assert_eq!(main.baseline.as_deref(), Some(a.name.as_str()));
    }

    #[test]
    fn the_protocols_image_encoder_reaches_the_base_and_every_post_training() {
        let q = QUICKSTART;
        let plain = Protocol::from_toml(q).unwrap();
        let text = q.replacen(
            "[base]",
            "[vision]\nencoder = \"keypoints\"\nkeypoints = 8\ncoords = true\n\n[base]",
            1,
        );
        let p = Protocol::from_toml(&text).unwrap();
        assert_eq!(p.vision.keypoints, 8);
        let base = p
            .base_config(Variant::Pi05, &[PathBuf::from("d")], None)
            .unwrap();
        let post = p
            .post_config(&p.methods[1], Path::new("d"), Path::new("b"))
            .unwrap();
        for c in [base.policy.unwrap(), post.policy.unwrap()] {
            assert_eq!(c.vision.head(), p.vision);
            assert_eq!(c.vision.tokens(), 8);
        }
        // Without a [vision] table the policies keep the grid, and nothing new is written.
        let base = plain.base_config(Variant::Pi05, &[], None).unwrap();
        assert!(base.policy.unwrap().vision.head().is_default());
        assert!(!toml::to_string(&plain).unwrap().contains("[vision]"));
        assert!(toml::to_string(&p).unwrap().contains("[vision]"));
    }

    #[test]
    fn a_localisation_pretraining_starts_the_bases_from_its_encoder() {
        let mut plain = Protocol::from_toml(QUICKSTART).unwrap();
        plain.vision_pretrain = None;
        let text = toml::to_string(&plain).unwrap();
        assert!(!text.contains("vision_pretrain"), "{text}");
        let base = plain.base_config(Variant::Pi05, &[], None).unwrap();
        assert_eq!(base.init_vision, None);
        let p = Protocol::from_toml(&format!("{text}\n[vision_pretrain]\nsteps = 10\n")).unwrap();
        assert_eq!(
            p.vision_pretrain,
            Some(VisionPretrain {
                steps: 10,
                batch_size: 32,
                seed: 0
            })
        );
        let layout = Layout(PathBuf::from("out"));
        let base = p
            .base_config(Variant::Pi05, &[], Some(&layout.encoder()))
            .unwrap();
        assert_eq!(
            base.init_vision.as_deref(),
            Some(Path::new("out/base/encoder.safetensors").to_str().unwrap())
        );
        // The post-trainings start from the base, which carries the encoder.
        let post = p
            .post_config(&p.methods[0], Path::new("d"), Path::new("b"))
            .unwrap();
        assert_eq!(post.init_vision, None);
        let err =
            Protocol::from_toml(&format!("{text}\n[vision_pretrain]\nstep = 10\n")).unwrap_err();
        assert!(format!("{err:#}").contains("step"), "{err:#}");
    }

    #[test]
    fn every_shipped_protocol_parses_and_shards_cover_every_job_once() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs");
        for name in [
            "smoke.toml",
            "paper.toml",
            "quickstart.toml",
            "force-check.toml",
            "force-check-button.toml",
            "force-check-long.toml",
            "force-check-long-button.toml",
        ] {
            let p = Protocol::from_file(&dir.join(name)).unwrap();
            let jobs = p.jobs(&[]).unwrap();
            let mut seen: Vec<Job> = Vec::new();
            for i in 0..3 {
                seen.extend(
                    jobs.iter()
                        .enumerate()
                        .filter(|(k, _)| k % 3 == i)
                        .map(|(_, j)| j.clone()),
                );
            }
            seen.sort();
            let mut all = jobs.clone();
            all.sort();
            assert_eq!(seen, all, "{name}");
        }
    }

    #[test]
    fn presentation_is_not_the_experiment_and_paper_values_are_checked() {
        let q = QUICKSTART;
        let p = Protocol::from_toml(q).unwrap();
        // Notes, labels and tables do not change what the jobs compute.
        let text = q
            .replace("label = \"FACT\"", "label = \"FACT (ours)\"")
            .replace(
                "baseline = \"pi05\"",
                "baseline = \"pi05\"\npaper = { pi05 = [15.0], fact = [60.0] }",
            );
        let shown = Protocol::from_toml(&text).unwrap();
        assert_ne!(shown, p);
        assert_eq!(shown.experiment(), p.experiment());
        assert_eq!(shown.tables[0].paper["fact"], vec![60.0]);
        // A training change does.
        let retrained = q.replace("steps = 2000", "steps = 1999");
        assert_ne!(retrained, q, "the quickstart's post-training steps changed");
        let trained = Protocol::from_toml(&retrained).unwrap();
        assert_ne!(trained.experiment(), p.experiment());
        // Paper values: one per task, in percent, of the table's methods.
        for (bad, named) in [
            ("paper = { fact = [60.0, 1.0] }", "2 values for 1 tasks"),
            ("paper = { fact = [0.6e3] }", "600"),
            ("paper = { pi0 = [1.0] }", "\"pi0\""),
        ] {
            let text = q.replace(
                "baseline = \"pi05\"",
                &format!("baseline = \"pi05\"\n{bad}"),
            );
            let e = format!("{:#}", Protocol::from_toml(&text).unwrap_err());
            assert!(e.contains(named) && e.contains("main"), "{e}");
        }
    }

    #[test]
    fn a_bad_reference_is_named() {
        let text = QUICKSTART.replace("baseline = \"pi05\"", "baseline = \"pi9\"");
        let e = format!("{:#}", Protocol::from_toml(&text).unwrap_err());
        assert!(e.contains("pi9"), "{e}");
    }
}
