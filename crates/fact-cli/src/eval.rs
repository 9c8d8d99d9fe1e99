//! `fact eval` (closed-loop rollouts of a checkpoint in simulation, with a summary and
//! Fisher's exact test against a baseline) and `fact diagnose` (failure modes from force
//! traces, of a rollout log or a dataset).

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{Context, Result, bail};
use clap::Args;
use fact_core::TaskId;
use fact_data::Dataset;
use fact_eval::diagnose::{CLASSES, map_label};
use fact_eval::rollout::read_log;
use fact_eval::{
    Agreement, DiagnoseConfig, EVAL_SEED, EvalSpec, ForceTrace, Summary, diagnose,
    fisher_one_sided, fisher_two_sided,
};

use fact_bench::collect::default_workers;
use fact_bench::eval::{LOCALISATION_PLOT, env_for, read_summary, run_eval};

/// What defines a simulated episode, shared by `fact eval` and `fact run`.
#[derive(Debug, Args)]
pub struct EpisodeArgs {
    /// Task: plug, usb, button, erase, key.
    #[arg(long)]
    pub task: String,
    /// Seed of the (first) episode; rollout i of `fact eval` uses seed + i (default: far from
    /// the demonstrations').
    #[arg(long, default_value_t = EVAL_SEED)]
    pub seed: u64,
    /// Actions executed from each chunk before replanning.
    #[arg(long, default_value_t = 8)]
    pub execute: usize,
    /// Episode time limit (s): the paper's 60 s.
    #[arg(long, default_value_t = 60.0)]
    pub timeout: f64,
    /// Object placement area `X,Y` (m). Default: the area the checkpoint's training data was
    /// recorded with (its `meta/simulator.json`), else the paper's 0.20,0.32 (with a policy
    /// server, give the training data's).
    #[arg(long)]
    pub workspace: Option<String>,
}

impl EpisodeArgs {
    /// The `--workspace` given, if any.
    pub fn workspace(&self) -> Result<Option<fact_sim::Workspace>> {
        self.workspace
            .as_deref()
            .map(|w| crate::sim::parse_workspace(Some(w)))
            .transpose()
    }
}

/// `fact eval` settings.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Policy checkpoint.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// The episodes.
    #[command(flatten)]
    pub episode: EpisodeArgs,
    /// Rollouts (the paper: 40).
    #[arg(long, default_value_t = 40)]
    pub rollouts: usize,
    /// Parallel rollouts (default: one per core).
    #[arg(long)]
    pub workers: Option<usize>,
    /// Output folder: rollouts.jsonl (resumed when present) and summary.json; default
    /// <checkpoint folder>/eval-<task>.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Compare with this baseline's summary.json (or its folder): Fisher's exact test.
    #[arg(long)]
    pub baseline: Option<PathBuf>,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
    /// What the policy is given of the F/T sensor: `sensor`, or `zero` (zeros in place of every
    /// window, as if the sensor were unplugged: does a force-aware policy's success rest on
    /// what it reads?), `zero-history` or `zero-current` (zeros in place of the history
    /// windows or of the current one only: which does it act on?). A log is resumed only with
    /// the same setting.
    #[arg(long, default_value = "sensor")]
    pub force_input: String,
    /// Smooth the executed translations: an exponential moving average with this weight on
    /// each new action, across chunk boundaries too (in (0, 1]; 1: none). Damps the policy's
    /// own step-to-step jitter, which in the measured action frame is the push force's. A log is
    /// resumed only with the same setting.
    #[arg(long, default_value_t = 1.0)]
    pub smooth: f32,
    #[command(flatten)]
    pub device: crate::args::DeviceArgs,
}

/// Human-readable lines of a summary.
pub fn print_summary(s: &Summary) {
    println!(
        "{}: {}/{} succeeded ({:.1} %, Wilson 95 % [{:.1}, {:.1}] %)",
        s.task,
        s.successes,
        s.rollouts,
        100.0 * s.rate,
        100.0 * s.ci95.0,
        100.0 * s.ci95.1
    );
    if let Some(d) = s.mean_success_duration {
        println!("  mean successful episode {d:.1} s");
    }
    println!("  mean peak sustained force {:.1} N", s.mean_peak_force);
    if let Some(d) = s.median_closest_failed_mm {
        println!("  failed rollouts came within {d:.1} mm of the entry point (median)");
    }
    for (l, n) in &s.failures {
        println!("  failed ({l}): {n}");
    }
    print_agreement(&s.diagnosis);
}

fn print_agreement(a: &Agreement) {
    if a.diagnosed.is_empty() {
        return;
    }
    let d: Vec<String> = a
        .diagnosed
        .iter()
        .map(|(k, v)| format!("{k} {v}"))
        .collect();
    println!("  force-trace diagnosis of the failures: {}", d.join(", "));
    if let Some(r) = a.rate() {
        println!(
            "  agreement with the simulator's labels: {}/{} ({:.0} %)",
            a.agreed,
            a.labelled,
            100.0 * r
        );
        println!(
            "    {:<12} {}",
            "truth \\ diag",
            CLASSES.map(|c| format!("{c:>12}")).join("")
        );
        for (t, row) in &a.confusion {
            let cells: String = CLASSES
                .iter()
                .map(|c| format!("{:>12}", row.get(*c).copied().unwrap_or(0)))
                .collect();
            println!("    {t:<12} {cells}");
        }
    }
}

/// `fact eval`.
pub fn eval(a: EvalArgs) -> Result<ExitCode> {
    let task: TaskId = a.episode.task.parse()?;
    if a.rollouts == 0 {
        bail!("--rollouts must be at least 1");
    }
    if a.episode.execute == 0 {
        bail!("--execute must be at least 1");
    }
    let spec = EvalSpec {
        task,
        rollouts: a.rollouts,
        seed: a.episode.seed,
        execute: a.episode.execute,
        env: env_for(&a.checkpoint, a.episode.timeout, a.episode.workspace()?)?,
        evaluated: None,
        force_input: a.force_input.parse()?,
        smooth: a.smooth,
    };
    let out = a.out.clone().unwrap_or_else(|| {
        a.checkpoint
            .parent()
            .unwrap_or(Path::new("."))
            .join(format!("eval-{task}"))
    });
    let workers = a.workers.unwrap_or_else(default_workers);
    let ws = spec.env.workspace;
    eprintln!(
        "{} rollouts of {task} from seed {}, objects over {:.0} x {:.0} cm around ({:.2}, {:.2}) m, {} s limit",
        spec.rollouts,
        spec.seed,
        100.0 * ws.size[0],
        100.0 * ws.size[1],
        ws.center[0],
        ws.center[1],
        spec.env.timeout
    );
    if let Some(hidden) = spec.force_input.hidden() {
        eprintln!("the policy is given zeros in place of {hidden}");
    }
    let started = std::time::Instant::now();
    let s = run_eval(
        &a.checkpoint,
        &spec,
        workers,
        a.device.device,
        &out,
        &format!("eval {task}"),
    )?;
    let baseline = a.baseline.as_deref().map(read_summary).transpose()?;
    if a.json {
        let mut v = serde_json::to_value(&s)?;
        if let Some(b) = &baseline {
            v["fisher_one_sided"] = fisher_one_sided(s.counts(), b.counts()).into();
            v["fisher_two_sided"] = fisher_two_sided(s.counts(), b.counts()).into();
        }
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        print_summary(&s);
        if let Some(b) = &baseline {
            println!(
                "  against the baseline's {}/{}: Fisher's exact test p = {:.3} one-sided (this method succeeds more often; the paper's tables), {:.3} two-sided",
                b.successes,
                b.rollouts,
                fisher_one_sided(s.counts(), b.counts()),
                fisher_two_sided(s.counts(), b.counts())
            );
        }
        println!(
            "rollouts: {} ({:.0} s on {workers} workers)",
            out.join("rollouts.jsonl").display(),
            started.elapsed().as_secs_f64()
        );
        if out.join(LOCALISATION_PLOT).exists() {
            println!(
                "localisation: {} (where each object stood, and how near failures came)",
                out.join(LOCALISATION_PLOT).display()
            );
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// `fact diagnose` settings.
#[derive(Debug, Args)]
pub struct DiagnoseArgs {
    /// A rollout log (rollouts.jsonl, or the folder holding it) or a LeRobot dataset folder.
    pub path: PathBuf,
    /// Print one line per failed episode too.
    #[arg(long)]
    pub each: bool,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

/// One episode to diagnose: its task, outcome when known, label when known, trace.
struct Case {
    name: String,
    task: TaskId,
    success: Option<bool>,
    label: Option<String>,
    trace: ForceTrace,
}

fn dataset_cases(dir: &Path) -> Result<Vec<Case>> {
    let ds = Dataset::open(dir)?;
    let mut out = Vec::new();
    for ep in ds.episodes() {
        let task = TaskId::from_instruction(&ep.task).with_context(|| {
            format!(
                "{}: episode {} has task {:?}, not one of the simulator's instructions",
                dir.display(),
                ep.index,
                ep.task
            )
        })?;
        let mut trace = ForceTrace {
            hz: ds.fps(),
            force: Vec::with_capacity(ep.frames.len()),
        };
        for f in ep.frames.clone() {
            trace.push_mean(fact_core::window_mean(ds.wrench(f)));
        }
        out.push(Case {
            name: format!("episode {}", ep.index),
            task,
            success: ep.success,
            label: ep.failure.clone(),
            trace,
        });
    }
    Ok(out)
}

/// `fact diagnose`.
pub fn diagnose_cmd(a: DiagnoseArgs) -> Result<ExitCode> {
    let log = if a.path.is_dir() {
        a.path.join("rollouts.jsonl")
    } else {
        a.path.clone()
    };
    let cases: Vec<Case> = if log.is_file() {
        read_log(&log, None)?
            .into_iter()
            .map(|r| Case {
                name: format!("rollout {} (seed {})", r.index, r.seed),
                task: r.task,
                success: Some(r.success),
                label: r.failure,
                trace: r.trace,
            })
            .collect()
    } else if fact_data::format::info_file(&a.path).is_file() {
        dataset_cases(&a.path)?
    } else {
        bail!(
            "{}: neither a rollout log (rollouts.jsonl) nor a LeRobot dataset (meta/info.json)",
            a.path.display()
        );
    };
    let cfg = DiagnoseConfig::default();
    let mut agreement = Agreement::default();
    let mut rows = Vec::new();
    let mut successes = 0;
    for c in &cases {
        if c.success == Some(true) {
            successes += 1;
            continue;
        }
        let d = diagnose(&c.trace, c.task, &cfg);
        agreement.add(d, c.label.as_deref());
        rows.push(serde_json::json!({
            "episode": c.name, "task": c.task, "diagnosis": d,
            "label": c.label, "label_class": c.label.as_deref().map(map_label),
        }));
    }
    if a.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::json!({
                "episodes": cases.len(), "successes": successes,
                "failures": rows, "agreement": agreement,
            }))?
        );
        return Ok(ExitCode::SUCCESS);
    }
    println!(
        "{}: {} episodes, {} successful, {} diagnosed (rules: fact-eval/src/diagnose.rs)",
        a.path.display(),
        cases.len(),
        successes,
        rows.len()
    );
    if a.each {
        for r in &rows {
            println!(
                "  {:<24} {:<10} (label: {})",
                r["episode"].as_str().unwrap_or(""),
                r["diagnosis"].as_str().unwrap_or(""),
                r["label"].as_str().unwrap_or("none")
            );
        }
    }
    print_agreement(&agreement);
    Ok(ExitCode::SUCCESS)
}
