//! `fact bench necessity`: does each task need force? The force demonstrator against the best
//! of each family of force-free agents (`fact_eval::necessity`), with Wilson intervals, a
//! Markdown table, JSON and a plot.

use std::fmt::Write as _;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Args;
use fact_core::TaskId;
use fact_eval::necessity::{NecessityConfig, TaskResult, check_task, episode_count, rate_interval};
use fact_sim::agents::Family;

use fact_bench::plot::{IntervalPanel, draw_intervals};

/// Target of the force-critical tasks: the best force-free agent at most this share.
const FORCE_FREE_TARGET: f64 = 0.40;
/// Target of every task's demonstrator.
const DEMONSTRATOR_TARGET: f64 = 0.95;

/// `fact bench necessity` settings.
#[derive(Debug, Args)]
pub struct NecessityArgs {
    /// Tasks (comma-separated, or all).
    #[arg(long, default_value = "all")]
    tasks: String,
    /// Evaluation episodes per agent and task.
    #[arg(long, default_value_t = 50)]
    episodes: usize,
    /// Demonstrations the sweeps' values are taken from.
    #[arg(long, default_value_t = 20)]
    calibration: usize,
    /// Seed of the first evaluation episode.
    #[arg(long, default_value_t = 2_000_000)]
    seed: u64,
    /// Parallel workers.
    #[arg(long, default_value_t = 2)]
    workers: usize,
    /// Episode time limit (s).
    #[arg(long, default_value_t = 30.0)]
    timeout: f64,
    /// Folder for necessity.json, necessity.md and necessity.png.
    #[arg(long, default_value = "runs/necessity")]
    out: PathBuf,
}

fn parse_tasks(s: &str) -> Result<Vec<TaskId>> {
    if s == "all" {
        return Ok(TaskId::ALL.to_vec());
    }
    s.split(',')
        .map(|t| {
            t.trim()
                .parse::<TaskId>()
                .map_err(|e| anyhow::anyhow!("--tasks: {e}"))
        })
        .collect()
}

fn pct(c: fact_eval::Counts) -> String {
    let (r, lo, hi) = rate_interval(c);
    format!(
        "{}/{} ({:.0} %, {:.0}-{:.0})",
        c.successes,
        c.trials,
        100.0 * r,
        100.0 * lo,
        100.0 * hi
    )
}

/// The table as Markdown: per task the demonstrator, each family's best (its parameters below),
/// and the best force-free agent.
pub fn table(results: &[TaskResult]) -> String {
    let mut s = String::from("| task | force demonstrator |");
    for f in Family::ALL {
        let _ = write!(s, " {} |", f.name());
    }
    s.push_str(" best force-free |\n|---|---|");
    for _ in Family::ALL {
        s.push_str("---|");
    }
    s.push_str("---|\n");
    for r in results {
        let _ = write!(s, "| {} | {} |", r.task, pct(r.demonstrator));
        for f in Family::ALL {
            match r.best(f) {
                Some(a) => {
                    let _ = write!(s, " {}<br>{} |", pct(a.counts), a.description);
                }
                None => s.push_str(" - |"),
            }
        }
        match r.best_force_free() {
            Some(a) => {
                let _ = writeln!(s, " {} |", pct(a.counts));
            }
            None => s.push_str(" - |\n"),
        }
    }
    s
}

/// `fact bench necessity`.
pub fn run(a: NecessityArgs) -> Result<ExitCode> {
    let tasks = parse_tasks(&a.tasks)?;
    let cfg = NecessityConfig {
        episodes: a.episodes,
        calibration: a.calibration,
        seed: a.seed,
        workers: a.workers,
        timeout: a.timeout,
    };
    let total: usize = tasks.iter().map(|&t| episode_count(t, &cfg)).sum();
    let bar = fact_bench::collect::bar(total as u64, "necessity");
    let started = Instant::now();
    let mut results = Vec::new();
    for &task in &tasks {
        bar.set_message(format!("necessity: {task}"));
        let r = check_task(task, &cfg, &|| bar.inc(1))
            .with_context(|| format!("necessity check of {task}"))?;
        results.push(r);
    }
    bar.finish_and_clear();
    let wall = started.elapsed().as_secs_f64();
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let md = table(&results);
    let mut doc = format!(
        "# Does each task need force?\n\nThe force demonstrator against agents that never read the F/T sensor, each family \
         tuned over its sweep (best shown, with its parameters); {} episodes per agent (seeds from {}), values of the sweeps \
         from {} demonstrations, success with Wilson 95 % intervals. `fact bench necessity --episodes {} --calibration {}` \
         ({:.0} s on {} workers).\n\n",
        a.episodes, a.seed, a.calibration, a.episodes, a.calibration, wall, a.workers
    );
    doc.push_str(&md);
    fact_core::atomic_write(&a.out.join("necessity.md"), doc.as_bytes())?;
    fact_core::atomic_write(
        &a.out.join("necessity.json"),
        serde_json::to_string_pretty(&results)?.as_bytes(),
    )?;
    let categories: Vec<String> = results.iter().map(|r| r.task.to_string()).collect();
    let mut groups = vec![(
        "force demonstrator".to_string(),
        results
            .iter()
            .map(|r| Some(rate_interval(r.demonstrator)))
            .collect(),
    )];
    for f in Family::ALL {
        groups.push((
            f.name().to_string(),
            results
                .iter()
                .map(|r| r.best(f).map(|b| rate_interval(b.counts)))
                .collect(),
        ));
    }
    let plot = a.out.join("necessity.png");
    draw_intervals(
        &plot,
        &[IntervalPanel {
            title: "Success without reading the F/T sensor (best of each family)".into(),
            y_label: "success rate".into(),
            categories,
            groups,
        }],
    )?;
    println!("{md}");
    for r in &results {
        let demo = r.demonstrator.rate();
        let best = r.best_force_free().map_or(0.0, |b| b.counts.rate());
        let critical = matches!(r.task, TaskId::Key | TaskId::Button);
        println!(
            "{}: demonstrator {:.0} % (target >= {:.0} %: {}), best force-free {:.0} %{}",
            r.task,
            100.0 * demo,
            100.0 * DEMONSTRATOR_TARGET,
            if demo >= DEMONSTRATOR_TARGET {
                "met"
            } else {
                "MISSED"
            },
            100.0 * best,
            if critical {
                format!(
                    " (target <= {:.0} %: {})",
                    100.0 * FORCE_FREE_TARGET,
                    if best <= FORCE_FREE_TARGET {
                        "met"
                    } else {
                        "MISSED"
                    }
                )
            } else {
                String::new()
            }
        );
    }
    println!("{:.0} s; table, JSON and plot in {}", wall, a.out.display());
    Ok(ExitCode::SUCCESS)
}
