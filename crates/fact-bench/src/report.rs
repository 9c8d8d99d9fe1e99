//! The report of a protocol bench: the paper's tables as Markdown (success rate, one-sided
//! Fisher p-value against the table's baseline, the "All" column), CSV and JSON of every
//! number, and PNG plots (schedule densities, the LN sweep, success rates with intervals,
//! failure modes per method, force profiles of a success, a precision and a force failure).
//! `fact report merge` joins the folders of several shards first.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use crate::{Context, Result};
use fact_core::TaskId;
use fact_eval::diagnose::CLASSES;
use fact_eval::rollout::read_log;
use fact_eval::{
    RolloutRecord, Summary, fisher_one_sided, fisher_power, fisher_two_sided, rollouts_for_power,
};
use fact_policy::NoiseSchedule;
use serde_json::json;

use crate::eval::read_summary;
use crate::plot::{self, IntervalPanel, Panel, Series, StackPanel};
use crate::protocol::{Layout, Protocol, Table};

/// The summaries of a bench folder, by (method, task).
pub type Results = BTreeMap<(String, TaskId), Summary>;

/// Load every finished evaluation of the protocol's methods.
pub fn load_results(p: &Protocol, layout: &Layout) -> Result<Results> {
    let mut out = Results::new();
    for m in &p.methods {
        for &t in &p.tasks {
            let f = layout.eval(&m.name, t).join("summary.json");
            if f.is_file() {
                let s = read_summary(&f)?;
                if s.rollouts as usize == p.rollouts {
                    out.insert((m.name.clone(), t), s);
                }
            }
        }
    }
    Ok(out)
}

/// One cell of a table.
struct Cell {
    rate: f64,
    n: u32,
    p_one: Option<f64>,
    p_two: Option<f64>,
    /// Where the method measured above its baseline: the power of the one-sided test at the
    /// measured rates and rollouts, and the rollouts per arm that 80 % power would take (none
    /// within 5,000).
    power: Option<(f64, Option<u32>)>,
}

/// The level the report's power figures are for.
const POWER_ALPHA: f64 = 0.05;

fn cells(p: &Protocol, t: &Table, r: &Results) -> Rows {
    let tasks = p.table_tasks(t);
    t.methods
        .iter()
        .map(|m| {
            let row: Vec<Option<Cell>> = tasks
                .iter()
                .map(|&task| {
                    let s = r.get(&(m.clone(), task))?;
                    let base = t.baseline_of(m).and_then(|b| r.get(&(b.to_string(), task)));
                    Some(Cell {
                        rate: s.rate,
                        n: s.rollouts,
                        p_one: base.map(|b| fisher_one_sided(s.counts(), b.counts())),
                        p_two: base.map(|b| fisher_two_sided(s.counts(), b.counts())),
                        power: base.filter(|b| s.rate > b.rate).map(|b| {
                            (
                                fisher_power(s.rate, s.rollouts, b.rate, b.rollouts, POWER_ALPHA),
                                rollouts_for_power(s.rate, b.rate, 0.8, POWER_ALPHA, 5_000)
                                    .map(|(n, _)| n),
                            )
                        }),
                    })
                })
                .collect();
            let all = row
                .iter()
                .all(Option::is_some)
                .then(|| row.iter().flatten().map(|c| c.rate).sum::<f64>() / row.len() as f64);
            (m.clone(), row, all)
        })
        .collect()
}

/// A p-value the paper's way: `.055`, `<.001`, `1.00`.
pub fn fmt_p(p: f64) -> String {
    if p < 0.001 {
        "<.001".into()
    } else if p >= 0.995 {
        "1.00".into()
    } else {
        let s = format!("{p:.3}");
        s.trim_start_matches('0').to_string()
    }
}

fn label_of<'a>(p: &'a Protocol, m: &'a str) -> &'a str {
    p.method(m).map(|x| x.label.as_str()).unwrap_or(m)
}

/// A method's row label in table `t`: its label, and in a sweep that does not name the
/// method's sweep value already, that value (the sweep's m = 1.5 row is FACT itself, and reads
/// "FACT, LN location m = 1.5").
fn row_label(p: &Protocol, t: &Table, m: &str) -> String {
    let label = label_of(p, m);
    let value = t.sweep.as_ref().and_then(|xs| {
        t.methods
            .iter()
            .position(|x| x == m)
            .and_then(|i| xs.get(i))
    });
    match (value, &t.sweep_label) {
        (Some(v), Some(name)) if !label.contains('=') => format!("{label}, {name} = {v}"),
        _ => label.to_string(),
    }
}

/// A table as Markdown.
/// A table's cells as [`cells`] gives them, computed once per table and shared by its
/// Markdown and its JSON (each cell's power takes a search over rollout counts).
type Rows = Vec<(String, Vec<Option<Cell>>, Option<f64>)>;

fn table_markdown(p: &Protocol, t: &Table, rows: &Rows) -> String {
    let tasks = p.table_tasks(t);
    let with_p = t.methods.iter().any(|m| t.baseline_of(m).is_some());
    let mut s = format!("### {}: {}\n\n", t.name, t.title);
    let mut head = String::from("| Method |");
    let mut rule = String::from("|---|");
    for task in &tasks {
        head.push_str(&format!(" {task} SR [%] |"));
        rule.push_str("---:|");
        if with_p {
            head.push_str(" p |");
            rule.push_str("---:|");
        }
    }
    head.push_str(" All [%] |");
    rule.push_str("---:|");
    s.push_str(&head);
    s.push('\n');
    s.push_str(&rule);
    s.push('\n');
    let has_paper = !t.paper.is_empty();
    for (m, row, all) in rows {
        let _ = write!(s, "| {} |", row_label(p, t, m));
        let paper = t.paper.get(m);
        let bracket = |i: Option<usize>| -> String {
            match (paper, i) {
                (Some(v), Some(i)) => format!(" ({:.1})", v[i]),
                (Some(v), None) => format!(" ({:.1})", v.iter().sum::<f64>() / v.len() as f64),
                _ => String::new(),
            }
        };
        for (i, c) in row.iter().enumerate() {
            match c {
                Some(c) => {
                    let _ = write!(s, " {:.1}{} |", 100.0 * c.rate, bracket(Some(i)));
                    if with_p {
                        let _ = write!(s, " {} |", c.p_one.map(fmt_p).unwrap_or("--".into()));
                    }
                }
                None => {
                    let _ = write!(s, " (not run){} |", bracket(Some(i)));
                    if with_p {
                        s.push_str(" |");
                    }
                }
            }
        }
        match all {
            Some(a) => {
                let _ = write!(s, " {:.1}{} |", 100.0 * a, bracket(None));
            }
            None => {
                let _ = write!(s, "{} |", bracket(None));
            }
        }
        s.push('\n');
    }
    let n = rows
        .iter()
        .flat_map(|(_, row, _)| row.iter().flatten().map(|c| c.n))
        .next()
        .unwrap_or(p.rollouts as u32);
    s.push_str(&format!("\nSR: success rate over {n} rollouts per cell. "));
    if with_p {
        let against = match (&t.baseline, &t.baselines) {
            (_, Some(_)) => {
                "each row's paired baseline (rows marked -- are the baselines)".to_string()
            }
            (Some(b), None) => label_of(p, b).to_string(),
            (None, None) => unreachable!("with_p needs a baseline"),
        };
        s.push_str(&format!(
            "p: Fisher's exact test against {against}, **one-sided** (alternative: the method succeeds more often), the way the paper's tables are computed; two-sided values are in `tables/{}.csv`. ",
            t.name
        ));
    }
    s.push_str("All: the mean success rate over the table's tasks.");
    if has_paper {
        s.push_str(
            " In brackets: the paper's success rate for the same cell (its real-robot experiment).",
        );
    }
    s.push_str(&power_paragraph(p, t, rows, n));
    s.push_str("\n\n");
    s
}

/// The power line under a table: for every cell above its baseline, how often a rerun with
/// new evaluation seeds would reach p < .05 if the measured rates were the true ones, and the
/// rollouts 80 % would take; so that one significant draw is not read as a sure effect (nor a
/// miss as none). Empty when no cell is above its baseline.
fn power_paragraph(p: &Protocol, t: &Table, rows: &Rows, n: u32) -> String {
    let tasks = p.table_tasks(t);
    let mut parts = Vec::new();
    for (m, row, _) in rows {
        for (task, c) in tasks.iter().zip(row) {
            if let Some((power, need)) = c.as_ref().and_then(|c| c.power) {
                let need = match need {
                    Some(k) => format!(", 80 % at {k} each"),
                    None => ", 80 % beyond 5000 each".into(),
                };
                parts.push(format!(
                    "{} on {task}: {:.0} %{need}",
                    row_label(p, t, m),
                    100.0 * power
                ));
            }
        }
    }
    if parts.is_empty() {
        return String::new();
    }
    format!(
        "\n\nPower, where a method measured above its baseline (the probability that the same comparison, rerun with {n} rollouts each from new evaluation seeds, gives one-sided p < .05 if the rates measured here are the true ones; exact, over the binomial outcomes; `fact report power` computes it for any rates): {}.",
        parts.join("; ")
    )
}

fn table_csv(p: &Protocol, t: &Table, r: &Results) -> String {
    let mut s = String::from(
        "method,label,task,successes,rollouts,rate,ci95_low,ci95_high,p_one_sided,p_two_sided,paper_rate\n",
    );
    for m in &t.methods {
        for (i, task) in p.table_tasks(t).into_iter().enumerate() {
            let Some(x) = r.get(&(m.clone(), task)) else {
                continue;
            };
            let base = t.baseline_of(m).and_then(|b| r.get(&(b.to_string(), task)));
            let (p1, p2) = match base {
                Some(b) => (
                    format!("{:.6}", fisher_one_sided(x.counts(), b.counts())),
                    format!("{:.6}", fisher_two_sided(x.counts(), b.counts())),
                ),
                None => (String::new(), String::new()),
            };
            let paper = t
                .paper
                .get(m)
                .map(|v| format!("{:.4}", v[i] / 100.0))
                .unwrap_or_default();
            let _ = writeln!(
                s,
                "{m},{:?},{task},{},{},{:.4},{:.4},{:.4},{p1},{p2},{paper}",
                row_label(p, t, m),
                x.successes,
                x.rollouts,
                x.rate,
                x.ci95.0,
                x.ci95.1
            );
        }
    }
    s
}

/// Where the report came from: the commands and commits that produced the bench folder.
fn provenance(layout: &Layout) -> Vec<serde_json::Value> {
    std::fs::read_to_string(layout.0.join("provenance.jsonl"))
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect()
}

/// One `provenance.jsonl` record as a sentence: the command, the commit its binary was built
/// from and, where it differs, the checkout it ran in. Records without `checkout` come from
/// binaries older than that field, which wrote the checkout's commit as `commit` and did not
/// know their own; they are printed as such rather than as a build commit.
fn provenance_entry(line: &serde_json::Value) -> String {
    let command = line["command"].as_str().unwrap_or("");
    let commit = line["commit"].as_str().unwrap_or("unknown");
    let dirty = if line["dirty"].as_bool() == Some(true) {
        " (with uncommitted changes)"
    } else {
        ""
    };
    match line["checkout"].as_str() {
        None => format!(
            "`{command}` run in a checkout at commit `{commit}`{dirty} (a record from before \
             provenance named the binary's build commit)"
        ),
        Some(c) if c != commit => {
            format!(
                "`{command}` by a binary built at commit `{commit}`{dirty}, run in a checkout at `{c}`"
            )
        }
        Some(_) => format!("`{command}` by a binary built at commit `{commit}`{dirty}"),
    }
}

/// Append this invocation (command line, the commit the binary was built from, time) to
/// `<out>/provenance.jsonl`; `checkout` is the commit of the folder it ran in, which may differ
/// (a binary kept from an earlier commit).
pub fn record_provenance(out: &Path) -> Result<()> {
    let git = |args: &[&str]| {
        std::process::Command::new("git")
            .args(args)
            .output()
            .ok()
            .filter(|o| o.status.success())
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
    };
    let checkout = git(&["rev-parse", "HEAD"]).unwrap_or_else(|| "unknown".into());
    let built = crate::BUILD_COMMIT;
    let (commit, dirty) = if built.is_empty() {
        // Built outside a git checkout: the folder's commit is the best guess.
        let dirty =
            git(&["status", "--porcelain", "--untracked-files=no"]).is_some_and(|s| !s.is_empty());
        (checkout.clone(), dirty)
    } else {
        (built.to_string(), env!("FACT_BUILD_DIRTY") == "true")
    };
    let line = json!({
        "command": std::env::args().collect::<Vec<_>>().join(" "),
        "commit": commit,
        "dirty": dirty,
        "checkout": checkout,
        "version": env!("CARGO_PKG_VERSION"),
        "started_unix": std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs())
            .unwrap_or(0),
        "cores": std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
    });
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let path = out.join("provenance.jsonl");
    let mut text = std::fs::read_to_string(&path).unwrap_or_default();
    text.push_str(&line.to_string());
    text.push('\n');
    fact_core::atomic_write(&path, text.as_bytes())
        .with_context(|| format!("writing {}", path.display()))
}

/// Pick, per task, the force profile of a success, a precision failure and a force failure
/// (by ground-truth label) from the rollouts of the methods in protocol order.
/// Per task, named example rollouts.
type Profiles = Vec<(TaskId, Vec<(String, RolloutRecord)>)>;

fn profiles(p: &Protocol, layout: &Layout) -> Result<Profiles> {
    let mut out = Vec::new();
    for &task in &p.tasks {
        let mut found: BTreeMap<&str, (String, RolloutRecord)> = BTreeMap::new();
        // With none of the three, the first rollout at all, so the figure is never empty.
        let mut fallback: Option<(String, RolloutRecord)> = None;
        for m in &p.methods {
            let log = layout.eval(&m.name, task).join("rollouts.jsonl");
            if !log.is_file() {
                continue;
            }
            for r in read_log(&log, None)? {
                let kind = if r.success {
                    "success"
                } else {
                    match r.failure.as_deref() {
                        Some("precision") => "precision failure",
                        Some("force") => "force failure",
                        _ => {
                            if fallback.is_none() {
                                fallback = Some((m.label.clone(), r));
                            }
                            continue;
                        }
                    }
                };
                found.entry(kind).or_insert_with(|| (m.label.clone(), r));
            }
            if found.len() == 3 {
                break;
            }
        }
        if found.is_empty()
            && let Some((m, r)) = fallback
        {
            let label = format!("{} failure", r.failure.as_deref().unwrap_or("other"));
            out.push((task, vec![(format!("{label} ({m}, seed {})", r.seed), r)]));
            continue;
        }
        if !found.is_empty() {
            out.push((
                task,
                found
                    .into_iter()
                    .map(|(k, (m, r))| (format!("{k} ({m}, seed {})", r.seed), r))
                    .collect(),
            ));
        }
    }
    Ok(out)
}

/// What every section of a report reads: the protocol, its results, the bench folder and the
/// report folder.
struct Cx<'a> {
    p: &'a Protocol,
    r: &'a Results,
    layout: &'a Layout,
    dir: PathBuf,
}

impl Cx<'_> {
    /// Write `text` atomically to `name` in the report folder.
    fn write(&self, name: &str, text: &str) -> Result<()> {
        let f = self.dir.join(name);
        fact_core::atomic_write(&f, text.as_bytes())
            .with_context(|| format!("writing {}", f.display()))
    }
}

/// A figure of the report: its file and caption.
type Figure = (String, &'static str);

/// The tables in Markdown (appended to `md`), each as CSV; returns their JSON.
fn tables_section(cx: &Cx<'_>, md: &mut String) -> Result<Vec<serde_json::Value>> {
    let (p, r) = (cx.p, cx.r);
    let mut tables_json = Vec::new();
    for t in &p.tables {
        let table_rows = cells(p, t, r);
        md.push_str(&table_markdown(p, t, &table_rows));
        cx.write(&format!("tables/{}.csv", t.name), &table_csv(p, t, r))?;
        let rows: Vec<serde_json::Value> = table_rows
            .into_iter()
            .map(|(m, row, all)| {
                let cells: Vec<serde_json::Value> = p
                    .table_tasks(t)
                    .iter()
                    .zip(row)
                    .enumerate()
                    .map(|(i, (task, c))| {
                        let paper = t.paper.get(&m).map(|v| v[i] / 100.0);
                        match c {
                            Some(c) => json!({"task": task, "rate": c.rate, "rollouts": c.n, "p_one_sided": c.p_one, "p_two_sided": c.p_two, "power": c.power.map(|w| w.0), "rollouts_for_power_80": c.power.and_then(|w| w.1), "paper_rate": paper}),
                            None => json!({"task": task, "rate": null, "paper_rate": paper}),
                        }
                    })
                    .collect();
                json!({"method": m, "label": row_label(p, t, &m), "cells": cells, "all": all})
            })
            .collect();
        tables_json
            .push(json!({"name": t.name, "title": t.title, "baseline": t.baseline, "rows": rows}));
    }
    Ok(tables_json)
}

/// The failure modes and their diagnosis per (method, task), appended to `md`.
fn failures_section(cx: &Cx<'_>, md: &mut String) {
    let (p, r) = (cx.p, cx.r);
    md.push_str("### Failure modes\n\nGround-truth labels from the simulator, and the force-trace diagnosis (`fact diagnose`, which reads only the F/T stream) beside them. Closest: the failed rollouts' median closest horizontal approach to the entry point, in millimetres (tens of millimetres would mean the policy never found the part).\n\n| Method | Task | failures | labels | diagnosis | agreement | closest (mm) |\n|---|---|---:|---|---|---:|---:|\n");
    for ((m, task), s) in r {
        let failed = s.rollouts - s.successes;
        if failed == 0 {
            continue;
        }
        let labels: Vec<String> = s.failures.iter().map(|(k, v)| format!("{k} {v}")).collect();
        let diag: Vec<String> = s
            .diagnosis
            .diagnosed
            .iter()
            .map(|(k, v)| format!("{k} {v}"))
            .collect();
        let _ = writeln!(
            md,
            "| {} | {task} | {failed} | {} | {} | {} | {} |",
            label_of(p, m),
            labels.join(", "),
            diag.join(", "),
            s.diagnosis
                .rate()
                .map(|x| format!("{:.0} %", 100.0 * x))
                .unwrap_or_default(),
            s.median_closest_failed_mm
                .map(|x| format!("{x:.1}"))
                .unwrap_or_default()
        );
    }
    md.push('\n');
}

/// Every summary as one CSV row (`results.csv`).
fn results_csv(cx: &Cx<'_>) -> Result<()> {
    let r = cx.r;
    let mut csv = String::from(
        "method,task,successes,rollouts,rate,ci95_low,ci95_high,mean_success_duration,mean_peak_force,failures_precision,failures_force,failures_approach,failures_timeout,diagnosis_agreement,median_closest_failed_mm\n",
    );
    for ((m, task), s) in r {
        let f = |k: &str| s.failures.get(k).copied().unwrap_or(0);
        let _ = writeln!(
            csv,
            "{m},{task},{},{},{:.4},{:.4},{:.4},{},{:.3},{},{},{},{},{},{}",
            s.successes,
            s.rollouts,
            s.rate,
            s.ci95.0,
            s.ci95.1,
            s.mean_success_duration
                .map(|d| format!("{d:.3}"))
                .unwrap_or_default(),
            s.mean_peak_force,
            f("precision"),
            f("force"),
            f("approach"),
            f("timeout"),
            s.diagnosis
                .rate()
                .map(|x| format!("{x:.4}"))
                .unwrap_or_default(),
            s.median_closest_failed_mm
                .map(|x| format!("{x:.2}"))
                .unwrap_or_default()
        );
    }
    cx.write("results.csv", &csv)?;
    Ok(())
}

/// The densities of the protocol's schedules (`schedules.csv`, `schedules.png`).
fn schedule_figure(cx: &Cx<'_>, figures: &mut Vec<Figure>) -> Result<()> {
    let (p, dir) = (cx.p, &cx.dir);
    let schedules: Vec<NoiseSchedule> = {
        let mut v: Vec<NoiseSchedule> = Vec::new();
        for m in &p.methods {
            if !v.contains(&m.schedule) {
                v.push(m.schedule);
            }
        }
        v
    };
    let mut sched_csv = String::from("tau");
    for s in &schedules {
        let _ = write!(sched_csv, ",{}", s.label().replace(',', ";"));
    }
    sched_csv.push('\n');
    for i in 1..200 {
        let x = i as f64 / 200.0;
        let _ = write!(sched_csv, "{x:.3}");
        for s in &schedules {
            let _ = write!(sched_csv, ",{:.6}", s.pdf(x));
        }
        sched_csv.push('\n');
    }
    cx.write("schedules.csv", &sched_csv)?;
    plot::draw(
        &dir.join("schedules.png"),
        &[Panel {
            title:
                "Noise-level densities of the protocol's schedules (tau < 0.2: contact correction)"
                    .into(),
            x_label: "tau (0 = clean, 1 = noise)".into(),
            y_label: "density".into(),
            series: schedules
                .iter()
                .map(|s| Series {
                    label: format!("{}: {:.1}% below 0.2", s.label(), 100.0 * s.cdf(0.2)),
                    points: (1..500)
                        .map(|i| (i as f64 / 500.0, s.pdf(i as f64 / 500.0)))
                        .collect(),
                })
                .collect(),
            vlines: vec![0.2],
            log_y: false,
        }],
    )?;
    figures.push((
        "schedules.png".to_string(),
        "Noise-level densities (paper fig. 3a)",
    ));
    Ok(())
}

/// Success rates with Wilson intervals, one panel per table (`success.png`).
fn success_figure(cx: &Cx<'_>, figures: &mut Vec<Figure>) -> Result<()> {
    let (p, r, dir) = (cx.p, cx.r, &cx.dir);
    let mut panels = Vec::new();
    for t in p.tables.iter().filter(|t| t.sweep.is_none()) {
        let tasks = p.table_tasks(t);
        panels.push(IntervalPanel {
            title: format!("{}: success rate with Wilson 95 % intervals", t.name),
            y_label: "success rate".into(),
            categories: tasks.iter().map(|t| t.name().to_string()).collect(),
            groups: t
                .methods
                .iter()
                .map(|m| {
                    (
                        label_of(p, m).to_string(),
                        tasks
                            .iter()
                            .map(|&task| {
                                r.get(&(m.clone(), task))
                                    .map(|s| (s.rate, s.ci95.0, s.ci95.1))
                            })
                            .collect(),
                    )
                })
                .collect(),
        });
    }
    if !panels.is_empty() {
        plot::draw_intervals(&dir.join("success.png"), &panels)?;
        figures.push((
            "success.png".to_string(),
            "Success rates with Wilson 95 % intervals",
        ));
    }
    Ok(())
}

/// Each sweep table as CSV and a plot; returns their points as JSON.
fn sweep_figures(cx: &Cx<'_>, figures: &mut Vec<Figure>) -> Result<Vec<serde_json::Value>> {
    let (p, r, dir) = (cx.p, cx.r, &cx.dir);
    let mut sweep_json = Vec::new();
    for t in p.tables.iter().filter(|t| t.sweep.is_some()) {
        let xs = t.sweep.as_ref().expect("filtered");
        let mut sweep_csv = format!(
            "{},task,method,rate,ci95_low,ci95_high\n",
            t.sweep_label.as_deref().unwrap_or("x")
        );
        let mut series = Vec::new();
        for task in p.table_tasks(t) {
            let mut pts = Vec::new();
            let mut lo = Vec::new();
            let mut hi = Vec::new();
            for (x, m) in xs.iter().zip(&t.methods) {
                if let Some(s) = r.get(&(m.clone(), task)) {
                    pts.push((*x, s.rate));
                    lo.push((*x, s.ci95.0));
                    hi.push((*x, s.ci95.1));
                    let _ = writeln!(
                        sweep_csv,
                        "{x},{task},{m},{:.4},{:.4},{:.4}",
                        s.rate, s.ci95.0, s.ci95.1
                    );
                    sweep_json.push(json!({"table": t.name, "x": x, "task": task, "method": m, "rate": s.rate, "ci95": s.ci95}));
                }
            }
            series.push(Series {
                label: format!("{task}: success rate"),
                points: pts,
            });
            series.push(Series {
                label: format!("{task}: Wilson 95 % low"),
                points: lo,
            });
            series.push(Series {
                label: format!("{task}: Wilson 95 % high"),
                points: hi,
            });
        }
        cx.write(&format!("{}.csv", t.name), &sweep_csv)?;
        let file = format!("{}.png", t.name);
        plot::draw(
            &dir.join(&file),
            &[Panel {
                title: t.title.clone(),
                x_label: t.sweep_label.clone().unwrap_or_else(|| "x".into()),
                y_label: "success rate".into(),
                series,
                vlines: vec![],
                log_y: false,
            }],
        )?;
        figures.push((file, "Logit-Normal location sweep"));
    }
    Ok(sweep_json)
}

/// Outcomes per method over every task it ran (`failures.png`).
fn outcome_figure(cx: &Cx<'_>, figures: &mut Vec<Figure>) -> Result<()> {
    let (p, r, dir) = (cx.p, cx.r, &cx.dir);
    let methods: Vec<&str> = p
        .methods
        .iter()
        .map(|m| m.name.as_str())
        .filter(|m| r.keys().any(|(x, _)| x == m))
        .collect();
    if !methods.is_empty() {
        // Success green, precision red, force blue, then the rest.
        let labels = [
            ("success", 2),
            ("precision", 1),
            ("force", 0),
            ("approach", 3),
            ("timeout", 4),
            ("unstable", 5),
        ];
        let parts = labels
            .iter()
            .map(|(l, color)| {
                (
                    l.to_string(),
                    *color,
                    methods
                        .iter()
                        .map(|m| {
                            let (mut k, mut n) = (0usize, 0usize);
                            for ((x, _), s) in r {
                                if x == m {
                                    n += s.rollouts as usize;
                                    k += if *l == "success" {
                                        s.successes as usize
                                    } else {
                                        s.failures.get(*l).copied().unwrap_or(0)
                                    };
                                }
                            }
                            k as f64 / n.max(1) as f64
                        })
                        .collect(),
                )
            })
            .filter(|(_, _, v): &(String, usize, Vec<f64>)| v.iter().any(|x| *x > 0.0))
            .collect();
        plot::draw_stacked(
            &dir.join("failures.png"),
            &StackPanel {
                title: "Outcomes per method (share of all its rollouts; failure labels from the simulator)".into(),
                y_label: "share of rollouts".into(),
                categories: methods.iter().map(|m| label_of(p, m).to_string()).collect(),
                parts,
            },
        )?;
        figures.push(("failures.png".to_string(), "Failure modes per method"));
    }
    Ok(())
}

/// Force profiles of a success, a precision and a force failure per task (`forces.png`).
fn force_figure(cx: &Cx<'_>, figures: &mut Vec<Figure>) -> Result<()> {
    let (p, dir) = (cx.p, &cx.dir);
    let prof = profiles(p, cx.layout)?;
    if !prof.is_empty() {
        let mut prof_csv = String::from("task,case,seed,t,fx,fy,fz,magnitude\n");
        let panels: Vec<Panel> = prof
            .iter()
            .map(|(task, cases)| Panel {
                title: format!("{task}: force the policy saw (|F|, window means)"),
                x_label: "time (s)".into(),
                y_label: "|F| (N)".into(),
                series: cases
                    .iter()
                    .map(|(name, rec)| {
                        for (i, f) in rec.trace.force.iter().enumerate() {
                            let m = (f[0] * f[0] + f[1] * f[1] + f[2] * f[2]).sqrt();
                            let _ = writeln!(
                                prof_csv,
                                "{task},{:?},{},{:.4},{},{},{},{m:.3}",
                                name,
                                rec.seed,
                                i as f64 / rec.trace.hz,
                                f[0],
                                f[1],
                                f[2]
                            );
                        }
                        Series {
                            label: name.clone(),
                            points: rec
                                .trace
                                .magnitude()
                                .iter()
                                .enumerate()
                                .map(|(i, &m)| (i as f64 / rec.trace.hz, m as f64))
                                .collect(),
                        }
                    })
                    .collect(),
                vlines: vec![],
                log_y: false,
            })
            .collect();
        plot::draw(&dir.join("forces.png"), &panels)?;
        cx.write("forces.csv", &prof_csv)?;
        figures.push(("forces.png".to_string(), "Force profiles: a success, a precision failure and a force failure per task (paper fig. 2, A.3)"));
    }
    Ok(())
}

/// Where each object stood and how each rollout ended, one panel per method, per task
/// (`localisation-<task>.png`), when the protocol placed objects over an area.
fn localisation_figures(cx: &Cx<'_>, figures: &mut Vec<Figure>) -> Result<()> {
    let ws = cx.p.workspace;
    if ws.size.iter().all(|&s| s == 0.0) {
        return Ok(());
    }
    for &task in &cx.p.tasks {
        let mut panels = Vec::new();
        for m in &cx.p.methods {
            let log = cx.layout.eval(&m.name, task).join("rollouts.jsonl");
            if !log.is_file() {
                continue;
            }
            let records = read_log(&log, None)?;
            panels.push(crate::eval::localisation_panel(
                &format!("{task}: {}", m.label),
                &records,
                &ws,
            ));
        }
        if panels.is_empty() {
            continue;
        }
        let file = format!("localisation-{task}.png");
        plot::draw_localisation(&cx.dir.join(&file), &panels)?;
        figures.push((
            file,
            "Localisation: where each object stood (green: succeeded; red: failed, with its closest approach in mm). Failures that stay centimetres away did not find the object",
        ));
    }
    Ok(())
}

/// Render the report of the bench folder `out` into `out/report`; returns the Markdown file.
pub fn render(out: &Path) -> Result<PathBuf> {
    let layout = Layout(out.to_path_buf());
    let p = Protocol::from_file(&layout.protocol())
        .with_context(|| format!("{} is not a bench folder", out.display()))?;
    let r = load_results(&p, &layout)?;
    let dir = layout.report();
    std::fs::create_dir_all(dir.join("tables"))
        .with_context(|| format!("creating {}", dir.display()))?;
    let cx = Cx {
        p: &p,
        r: &r,
        layout: &layout,
        dir: dir.clone(),
    };
    let mut md = format!("# fact bench report: {}\n\n", p.name);
    if !p.notes.is_empty() {
        md.push_str(&p.notes);
        md.push_str("\n\n");
    }
    let expected = p.jobs(&[])?.len();
    md.push_str(&format!(
        "{} of {} (method, task) evaluations finished; {} demonstrations per task, {} rollouts per evaluation (seeds {}..), {} s timeout, {} actions executed per chunk.\n\n",
        r.len(),
        expected,
        p.demos,
        p.rollouts,
        p.eval_seed,
        p.timeout,
        p.execute
    ));
    let tables_json = tables_section(&cx, &mut md)?;
    failures_section(&cx, &mut md);
    results_csv(&cx)?;
    let summaries: Vec<serde_json::Value> = r
        .iter()
        .map(|((m, _), s)| json!({"method": m, "summary": s}))
        .collect();
    let mut figures = Vec::new();
    schedule_figure(&cx, &mut figures)?;
    success_figure(&cx, &mut figures)?;
    let sweep_json = sweep_figures(&cx, &mut figures)?;
    outcome_figure(&cx, &mut figures)?;
    force_figure(&cx, &mut figures)?;
    localisation_figures(&cx, &mut figures)?;
    md.push_str("### Figures\n\n");
    for (f, caption) in &figures {
        let _ = writeln!(md, "**{caption}**\n\n![{caption}]({f})\n");
    }
    md.push_str("### Provenance\n\n");
    let prov = provenance(&layout);
    for line in &prov {
        let _ = writeln!(md, "- {}", provenance_entry(line));
    }
    md.push_str(&format!("\nDiagnosis classes: {}.\n", CLASSES.join(", ")));
    cx.write("README.md", &md)?;
    let report = json!({
        "protocol": p, "finished": r.len(), "expected": expected,
        "tables": tables_json, "sweeps": sweep_json, "summaries": summaries, "provenance": prov,
    });
    cx.write("report.json", &serde_json::to_string_pretty(&report)?)?;
    Ok(dir.join("README.md"))
}

/// Join shard folders into `out`: the protocol must be the same; each evaluation (and its
/// rollout log) is copied; then the report is rendered.
pub fn merge(out: &Path, shards: &[PathBuf]) -> Result<PathBuf> {
    if shards.is_empty() {
        bail!("give the shard folders to merge");
    }
    let first = Protocol::from_file(&Layout(shards[0].clone()).protocol())?;
    let text = std::fs::read_to_string(Layout(shards[0].clone()).protocol())?;
    let dest = Layout(out.to_path_buf());
    if dest.protocol().is_file() {
        if Protocol::from_file(&dest.protocol())? != first {
            bail!("{}: a bench of another protocol", out.display());
        }
    } else {
        fact_core::atomic_write(&dest.protocol(), text.as_bytes())?;
    }
    let mut prov = String::new();
    for s in shards {
        let l = Layout(s.clone());
        let p = Protocol::from_file(&l.protocol())?;
        if p != first {
            bail!(
                "{} was run with another protocol than {}",
                s.display(),
                shards[0].display()
            );
        }
        for m in &p.methods {
            for &t in &p.tasks {
                let src = l.eval(&m.name, t);
                if !src.join("summary.json").is_file() || src == dest.eval(&m.name, t) {
                    continue;
                }
                for f in ["summary.json", "rollouts.jsonl"] {
                    let bytes = std::fs::read(src.join(f))
                        .with_context(|| format!("reading {}", src.join(f).display()))?;
                    fact_core::atomic_write(&dest.eval(&m.name, t).join(f), &bytes)?;
                }
            }
        }
        if l.0 != dest.0 {
            prov.push_str(
                &std::fs::read_to_string(l.0.join("provenance.jsonl")).unwrap_or_default(),
            );
        }
    }
    if !prov.is_empty() {
        let path = dest.0.join("provenance.jsonl");
        let mut text = std::fs::read_to_string(&path).unwrap_or_default();
        for line in prov.lines() {
            if !text.lines().any(|l| l == line) {
                text.push_str(line);
                text.push('\n');
            }
        }
        fact_core::atomic_write(&path, text.as_bytes())?;
    }
    render(out)
}

#[cfg(test)]
mod tests {
    use super::{provenance_entry, row_label};
    use serde_json::json;

    #[test]
    fn the_sweeps_fact_row_is_labelled_with_its_location() {
        let path =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/paper.toml");
        let p = crate::protocol::Protocol::from_file(&path).unwrap();
        let table = |name: &str| p.tables.iter().find(|t| t.name == name).unwrap();
        let sweep = table("sweep");
        assert_eq!(row_label(&p, sweep, "fact"), "FACT, LN location m = 1.5");
        assert_eq!(row_label(&p, sweep, "fact_m_neg15"), "FACT, LN m = -1.5");
        assert_eq!(row_label(&p, table("table1"), "fact"), "FACT");
    }

    #[test]
    fn provenance_names_build_and_checkout_and_reads_old_records_as_checkouts() {
        let same =
            json!({"command": "fact bench", "commit": "abc", "checkout": "abc", "dirty": false});
        assert_eq!(
            provenance_entry(&same),
            "`fact bench` by a binary built at commit `abc`"
        );
        let kept =
            json!({"command": "old/fact bench", "commit": "abc", "checkout": "def", "dirty": true});
        assert_eq!(
            provenance_entry(&kept),
            "`old/fact bench` by a binary built at commit `abc` (with uncommitted changes), run in a checkout at `def`"
        );
        // Written before `checkout` existed: its `commit` was the checkout's.
        let old = json!({"command": "old/fact bench", "commit": "def", "dirty": false});
        let entry = provenance_entry(&old);
        assert!(
            entry.starts_with("`old/fact bench` run in a checkout at commit `def`"),
            "{entry}"
        );
        assert!(!entry.contains("built at"), "{entry}");
    }
}
