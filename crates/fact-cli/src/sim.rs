//! Simulator commands: `fact collect` (scripted demonstrations into a LeRobot v3.0 dataset),
//! `fact dataset inspect|plot`, and `fact bench sim`.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use fact_core::{Image, TaskId};
use fact_data::Dataset;
use fact_sim::{Env, EnvConfig};
use serde::Serialize;

use fact_bench::collect::{CollectOptions, collect_into, default_workers, demonstrate};
use fact_bench::plot::{self, Panel, Series};

/// Collection settings.
#[derive(Debug, Args)]
pub struct CollectArgs {
    /// Task: plug, usb, button, erase, key.
    #[arg(long)]
    task: String,
    /// Episodes to record.
    #[arg(long, default_value_t = 100)]
    episodes: usize,
    /// Seed of episode 0; episode i uses seed + i, so results do not depend on the workers.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output folder (a LeRobot v3.0 dataset); a killed run resumes when started again.
    #[arg(long)]
    out: PathBuf,
    /// Parallel episodes (default: one per core).
    #[arg(long)]
    workers: Option<usize>,
    /// Square image size (pixels).
    #[arg(long, default_value_t = 64)]
    image_size: usize,
    /// Object placement area `X,Y` (m, centred at x = 0.5, y = 0); default the paper's
    /// 0.20,0.32 (32 x 20 cm).
    #[arg(long)]
    workspace: Option<String>,
    /// What the recorded actions' translation is relative to: `measured` (the tool's measured
    /// pose) or `reference` (the controller's reference: a delta of the commanded target).
    #[arg(long, default_value_t = fact_sim::ActionFrame::Measured)]
    action_frame: fact_sim::ActionFrame,
    /// Store the cameras as AV1 video in MP4, as LeRobot records by default (one file per
    /// episode and camera), instead of PNG images in the data files.
    #[arg(long)]
    video: bool,
    /// The demonstrators' aim error from afar (mm, standard deviation per horizontal axis):
    /// they fly towards a place this far off the object and correct as they close in, all
    /// of it gone within 5 mm, as a person aiming from a distance does (0: straight flights
    /// to the place perceived within 1-2 mm).
    #[arg(long, default_value_t = 0.0)]
    far_aim: f64,
}

/// `--far-aim` (mm) in metres, refused unless finite and in [0, 50].
fn far_aim_m(mm: f64) -> Result<f64> {
    if !(0.0..=50.0).contains(&mm) {
        bail!("--far-aim: {mm} mm is not in [0, 50]");
    }
    Ok(mm / 1000.0)
}

/// `fact dagger` settings.
#[derive(Debug, Args)]
pub struct DaggerArgs {
    /// The policy that drives the rollouts.
    #[arg(long)]
    checkpoint: PathBuf,
    /// Task: plug, usb, button, erase, key.
    #[arg(long)]
    task: String,
    /// Rollouts to record.
    #[arg(long, default_value_t = 100)]
    episodes: usize,
    /// Seed of rollout 0; rollout i uses seed + i (default: away from the demonstrations' and
    /// the evaluations' seeds).
    #[arg(long, default_value_t = fact_bench::dagger::DAGGER_SEED)]
    seed: u64,
    /// Actions executed from each chunk before the policy is asked again.
    #[arg(long, default_value_t = 8)]
    execute: usize,
    /// Episode time limit (s).
    #[arg(long, default_value_t = 60.0)]
    timeout: f64,
    /// Output folder (a LeRobot v3.0 dataset); a killed run resumes when started again.
    #[arg(long)]
    out: PathBuf,
    /// Parallel rollouts (default: one per core).
    #[arg(long)]
    workers: Option<usize>,
    #[command(flatten)]
    device: crate::args::DeviceArgs,
}

/// `fact dagger`.
pub fn dagger(a: DaggerArgs) -> Result<ExitCode> {
    let task: TaskId = a.task.parse()?;
    if a.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    let workers = a.workers.unwrap_or_else(default_workers);
    let r = fact_bench::dagger::Relabelling {
        checkpoint: &a.checkpoint,
        task,
        episodes: a.episodes,
        seed: a.seed,
        execute: a.execute,
        env: fact_bench::eval::env_for(&a.checkpoint, a.timeout, None)?,
        device: a.device.device,
    };
    let (wall, outcomes) = fact_bench::dagger::relabel_into(&r, &a.out, workers, false)?;
    report_outcomes(&a.out, task, &outcomes, wall, workers, "the policy");
    Ok(ExitCode::SUCCESS)
}

/// What a recording printed: episodes, frames, wall time, the successes of `who` and the
/// failure labels.
fn report_outcomes(
    out: &Path,
    task: TaskId,
    outcomes: &[fact_data::EpisodeInfo],
    wall: f64,
    workers: usize,
    who: &str,
) {
    let ok = outcomes.iter().filter(|e| e.success == Some(true)).count();
    let frames: usize = outcomes.iter().map(|e| e.frames.len()).sum();
    println!(
        "{}: {} episodes, {} frames, in {:.1} s on {workers} workers",
        out.display(),
        outcomes.len(),
        frames,
        wall
    );
    println!(
        "{task}: {who} succeeded in {ok}/{} ({:.1} %); mean episode {:.1} s",
        outcomes.len(),
        100.0 * ok as f64 / outcomes.len() as f64,
        frames as f64 / outcomes.len() as f64 / fact_core::POLICY_HZ
    );
    let mut labels: std::collections::BTreeMap<&str, usize> = Default::default();
    for o in outcomes {
        if let Some(f) = &o.failure {
            *labels.entry(f.as_str()).or_default() += 1;
        }
    }
    for (l, n) in labels {
        println!("  failed ({l}): {n}");
    }
}

/// `X,Y` in metres to a workspace centred where the paper's is (none: the paper's).
pub fn parse_workspace(text: Option<&str>) -> Result<fact_sim::Workspace> {
    let mut ws = fact_sim::Workspace::default();
    if let Some(t) = text {
        let v: Vec<f64> = t
            .split(',')
            .map(|x| x.trim().parse::<f64>())
            .collect::<std::result::Result<_, _>>()
            .with_context(|| format!("--workspace {t:?}: write X,Y in metres, e.g. 0.06,0.06"))?;
        let [x, y] = v[..] else {
            bail!("--workspace {t:?}: write X,Y in metres, e.g. 0.06,0.06");
        };
        ws.size = [x, y];
        ws.validate()
            .with_context(|| format!("--workspace {t:?}"))?;
    }
    Ok(ws)
}

/// Dataset commands.
#[derive(Debug, Subcommand)]
pub enum DatasetCommand {
    /// Summary: episodes, frames, lengths, outcomes, tasks.
    Inspect {
        /// The dataset folder.
        dir: PathBuf,
        /// A training config whose source's `features` say which keys to read (default
        /// fact's own names); its policy's image size is what the cameras are resized to.
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// A PNG of one episode's end-effector deltas and force with the contact onset marked.
    Plot {
        /// The dataset folder.
        dir: PathBuf,
        /// Episode index.
        #[arg(long, default_value_t = 0)]
        episode: usize,
        /// Output file (.png or .svg); default DIR/episode-N.png.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Contact threshold on the window's mean force magnitude (N).
        #[arg(long, default_value_t = 1.0)]
        contact: f64,
    },
    /// A PNG contact sheet of what the cameras saw in one episode: evenly spaced frames from
    /// first to last, the exterior camera above the wrist camera.
    Frames {
        /// The dataset folder.
        dir: PathBuf,
        /// Episode index.
        #[arg(long, default_value_t = 0)]
        episode: usize,
        /// Frames shown (the first and the last among them).
        #[arg(long, default_value_t = 8)]
        frames: usize,
        /// Pixels per image pixel.
        #[arg(long, default_value_t = 3)]
        scale: usize,
        /// Output file (.png); default DIR/frames-N.png.
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

/// `fact collect`.
pub fn collect(a: CollectArgs) -> Result<ExitCode> {
    let task: TaskId = a.task.parse()?;
    if a.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    let workers = a.workers.unwrap_or_else(default_workers);
    let (wall, outcomes) = collect_into(
        task,
        a.episodes,
        a.seed,
        &a.out,
        workers,
        EnvConfig {
            image_size: a.image_size,
            workspace: parse_workspace(a.workspace.as_deref())?,
            control: fact_sim::ControlConfig {
                action_frame: a.action_frame,
                ..Default::default()
            },
            ..Default::default()
        },
        CollectOptions {
            quiet: false,
            video: a.video,
            far_aim: far_aim_m(a.far_aim)?,
        },
    )?;
    report_outcomes(&a.out, task, &outcomes, wall, workers, "the demonstrator");
    Ok(ExitCode::SUCCESS)
}

/// `fact dataset ...`.
pub fn dataset(cmd: DatasetCommand) -> Result<ExitCode> {
    match cmd {
        DatasetCommand::Inspect { dir, config } => inspect(&dir, config.as_deref()),
        DatasetCommand::Plot {
            dir,
            episode,
            out,
            contact,
        } => {
            let out = out.unwrap_or_else(|| dir.join(format!("episode-{episode}.png")));
            plot_episode(&dir, episode, &out, contact)?;
            println!("wrote {}", out.display());
            Ok(ExitCode::SUCCESS)
        }
        DatasetCommand::Frames {
            dir,
            episode,
            frames,
            scale,
            out,
        } => {
            if frames == 0 || !(1..=16).contains(&scale) {
                bail!(
                    "--frames must be at least 1 and --scale in 1..=16, got {frames} and {scale}"
                );
            }
            let out = out.unwrap_or_else(|| dir.join(format!("frames-{episode}.png")));
            let sheet = contact_sheet(&dir, episode, frames, scale)?;
            fact_core::atomic_write(&out, &fact_data::encode_png(&sheet)?)?;
            println!("wrote {}", out.display());
            Ok(ExitCode::SUCCESS)
        }
    }
}

fn inspect(dir: &Path, config: Option<&Path>) -> Result<ExitCode> {
    let (features, image_size) = match config {
        Some(c) => {
            let cfg = fact_train::TrainConfig::from_file(c)?;
            let size = cfg.policy_config()?.vision.image_size;
            match cfg.source {
                fact_train::SourceConfig::Lerobot { features, .. } => (features, Some(size)),
                fact_train::SourceConfig::Synthetic(_) => {
                    bail!(
                        "{}: its source is synthetic, not a LeRobot dataset",
                        c.display()
                    )
                }
            }
        }
        None => (Default::default(), None),
    };
    let ds = Dataset::open_with(dir, &features)?;
    let eps = ds.episodes();
    let lens: Vec<usize> = eps.iter().map(|e| e.frames.len()).collect();
    let fps = ds.fps();
    println!(
        "{}: LeRobot v3.0, {} episodes, {} frames at {fps} fps",
        dir.display(),
        eps.len(),
        ds.len()
    );
    println!("  what a policy reads:");
    for line in ds.mapping().describe(image_size).lines() {
        println!("    {line}");
    }
    if let (Some(min), Some(max)) = (lens.iter().min(), lens.iter().max()) {
        let mean = lens.iter().sum::<usize>() as f64 / lens.len() as f64;
        println!(
            "  episode length: min {:.1} s, mean {:.1} s, max {:.1} s",
            *min as f64 / fps,
            mean / fps,
            *max as f64 / fps
        );
    }
    let mut tasks: std::collections::BTreeMap<&str, (usize, usize)> = Default::default();
    let mut labels: std::collections::BTreeMap<String, usize> = Default::default();
    for e in eps {
        let t = tasks.entry(e.task.as_str()).or_default();
        t.0 += 1;
        if e.success == Some(true) {
            t.1 += 1;
        }
        let l = match (&e.success, &e.failure) {
            (Some(true), _) => "success".to_string(),
            (_, Some(f)) => f.clone(),
            _ => "unlabelled".to_string(),
        };
        *labels.entry(l).or_default() += 1;
    }
    let labelled = eps.iter().any(|e| e.success.is_some());
    for (t, (n, ok)) in &tasks {
        if labelled {
            println!("  task {t:?}: {n} episodes, {ok} successful");
        } else {
            println!("  task {t:?}: {n} episodes");
        }
    }
    let outcome: Vec<String> = labels.iter().map(|(l, n)| format!("{l} {n}")).collect();
    println!("  outcomes: {}", outcome.join(", "));
    Ok(ExitCode::SUCCESS)
}

/// First frame whose window's mean force magnitude exceeds `threshold` (N).
fn contact_onset(ds: &Dataset, frames: std::ops::Range<usize>, threshold: f64) -> Option<usize> {
    frames.clone().position(|f| {
        let w = fact_core::ForceWindow(ds.wrench(f).to_vec()).mean();
        ((w[0] * w[0] + w[1] * w[1] + w[2] * w[2]) as f64).sqrt() > threshold
    })
}

/// Episode `episode` of `ds` (at `dir`), or an error naming what the dataset has.
fn find_episode(ds: &Dataset, dir: &Path, episode: usize) -> Result<fact_data::EpisodeInfo> {
    Ok(ds
        .episodes()
        .iter()
        .find(|e| e.index == episode)
        .with_context(|| {
            format!(
                "{}: no episode {episode} (it has {})",
                dir.display(),
                ds.episodes().len()
            )
        })?
        .clone())
}

/// `frames` evenly spaced frames of one episode, one column each, the cameras one above the
/// other, every pixel drawn `scale` x `scale`, on a white grid of 2-pixel gaps.
fn contact_sheet(dir: &Path, episode: usize, frames: usize, scale: usize) -> Result<Image> {
    const GAP: usize = 2;
    let ds = Dataset::open(dir)?;
    let ep = find_episode(&ds, dir, episode)?;
    let n = ep.frames.len();
    let picks: Vec<usize> = (0..frames.min(n))
        .map(|k| ep.frames.start + k * (n - 1) / (frames.min(n) - 1).max(1))
        .collect();
    let shapes: Vec<[usize; 2]> = ds.mapping().cameras.iter().map(|c| c.shape).collect();
    let cams = shapes.len();
    let cw = shapes.iter().map(|s| s[1]).max().unwrap_or(0) * scale;
    // Camera rows from the top, each as tall as its camera.
    let mut row_y = vec![GAP];
    for s in &shapes {
        row_y.push(row_y.last().copied().unwrap_or(0) + s[0] * scale + GAP);
    }
    let height = row_y[cams];
    let width = picks.len() * cw + (picks.len() + 1) * GAP;
    let mut sheet = Image {
        height,
        width,
        rgb: vec![255; height * width * 3],
    };
    for (col, &f) in picks.iter().enumerate() {
        for (cam, &[h, w]) in shapes.iter().enumerate() {
            let what = format!("{}: frame {f}, camera {cam}", dir.display());
            let img = fact_data::decode_png(ds.png(cam, f), &what)?;
            if (img.height, img.width) != (h, w) {
                bail!(
                    "{what}: {} x {} pixels, the dataset says {h} x {w}",
                    img.height,
                    img.width
                );
            }
            let (y0, x0) = (row_y[cam], GAP + col * (cw + GAP));
            for y in 0..h * scale {
                for x in 0..w * scale {
                    let src = 3 * ((y / scale) * w + x / scale);
                    let dst = 3 * ((y0 + y) * width + x0 + x);
                    sheet.rgb[dst..dst + 3].copy_from_slice(&img.rgb[src..src + 3]);
                }
            }
        }
    }
    Ok(sheet)
}

fn plot_episode(dir: &Path, episode: usize, out: &Path, threshold: f64) -> Result<()> {
    let ds = Dataset::open(dir)?;
    let ep = find_episode(&ds, dir, episode)?;
    let fps = ds.fps();
    let t = |k: usize| k as f64 / fps;
    let mut deltas: Vec<Series> = ["dx", "dy", "dz"]
        .iter()
        .map(|l| Series {
            label: format!("{l} (mm)"),
            points: Vec::new(),
        })
        .collect();
    let mut force: Vec<Series> = ["fx", "fy", "fz", "|F|"]
        .iter()
        .map(|l| Series {
            label: l.to_string(),
            points: Vec::new(),
        })
        .collect();
    for (k, f) in ep.frames.clone().enumerate() {
        if f + 1 < ep.frames.end {
            let (a, b) = (ds.state(f), ds.state(f + 1));
            for (c, s) in deltas.iter_mut().enumerate() {
                s.points.push((t(k), (b[c] - a[c]) as f64 * 1e3));
            }
        }
        let w = fact_core::ForceWindow(ds.wrench(f).to_vec()).mean();
        for (c, s) in force.iter_mut().take(3).enumerate() {
            s.points.push((t(k), w[c] as f64));
        }
        force[3].points.push((
            t(k),
            ((w[0] * w[0] + w[1] * w[1] + w[2] * w[2]) as f64).sqrt(),
        ));
    }
    let onset: Vec<f64> = contact_onset(&ds, ep.frames.clone(), threshold)
        .map(t)
        .into_iter()
        .collect();
    let outcome = match (&ep.success, &ep.failure) {
        (Some(true), _) => "success".to_string(),
        (_, Some(f)) => format!("failed: {f}"),
        _ => "unlabelled".into(),
    };
    Ok(plot::draw(
        out,
        &[
            Panel {
                title: format!(
                    "{}: episode {episode} ({outcome}), end-effector deltas per 15 Hz step",
                    ep.task
                ),
                x_label: "time (s)".into(),
                y_label: "delta (mm)".into(),
                series: deltas,
                vlines: onset.clone(),
                log_y: false,
            },
            Panel {
                title: format!(
                    "F/T window mean (sensor frame; contact onset at |F| > {threshold} N)"
                ),
                x_label: "time (s)".into(),
                y_label: "force (N)".into(),
                series: force,
                vlines: onset,
                log_y: false,
            },
        ],
    )?)
}

/// `fact bench sim` settings.
#[derive(Debug, Args)]
pub struct BenchSimArgs {
    /// Tasks (comma-separated, or all).
    #[arg(long, default_value = "all")]
    tasks: String,
    /// Simulated seconds timed per task and configuration (whole demonstrations).
    #[arg(long, default_value_t = 30.0)]
    seconds: f64,
    /// Demonstrations collected per task for the collection timing (0 skips it).
    #[arg(long, default_value_t = 100)]
    episodes: usize,
    /// Workers for the collection timing.
    #[arg(long, default_value_t = 2)]
    workers: usize,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Serialize)]
struct SimRow {
    task: String,
    rtf_physics: f64,
    rtf_cameras: f64,
    collect_s: Option<f64>,
    collect_episodes: usize,
    collect_success: usize,
}

/// Real-time factor of whole demonstrations on this thread until `seconds` are simulated.
fn real_time_factor(task: TaskId, cameras: bool, seconds: f64) -> Result<f64> {
    let mut env = Env::new(
        task,
        EnvConfig {
            cameras,
            ..Default::default()
        },
    )?;
    let (mut sim, mut wall, mut seed) = (0.0, 0.0, 1000u64);
    while sim < seconds {
        let t = Instant::now();
        let _ = demonstrate(&mut env, task, seed, 0.0)?;
        wall += t.elapsed().as_secs_f64();
        sim += env.info().map_or(0.0, |i| i.time);
        seed += 1;
    }
    Ok(sim / wall)
}

/// `fact bench sim`.
pub fn bench_sim(a: BenchSimArgs) -> Result<ExitCode> {
    let tasks: Vec<TaskId> = if a.tasks == "all" {
        TaskId::ALL.to_vec()
    } else {
        a.tasks
            .split(',')
            .map(|s| s.trim().parse())
            .collect::<Result<_, _>>()?
    };
    let mut rows = Vec::new();
    for task in tasks {
        let rtf_physics = real_time_factor(task, false, a.seconds)?;
        let rtf_cameras = real_time_factor(task, true, a.seconds)?;
        let (collect_s, collect_success) = if a.episodes > 0 {
            let dir =
                std::env::temp_dir().join(format!("fact-bench-sim-{}-{task}", std::process::id()));
            let _ = std::fs::remove_dir_all(&dir);
            let (wall, outcomes) = collect_into(
                task,
                a.episodes,
                0,
                &dir,
                a.workers,
                EnvConfig::default(),
                CollectOptions {
                    quiet: true,
                    ..Default::default()
                },
            )?;
            let _ = std::fs::remove_dir_all(&dir);
            (
                Some(wall),
                outcomes.iter().filter(|e| e.success == Some(true)).count(),
            )
        } else {
            (None, 0)
        };
        if !a.json {
            eprintln!("{task}: done");
        }
        rows.push(SimRow {
            task: task.to_string(),
            rtf_physics,
            rtf_cameras,
            collect_s,
            collect_episodes: a.episodes,
            collect_success,
        });
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
        return Ok(ExitCode::SUCCESS);
    }
    println!(
        "fact bench sim: real-time factor on one core over {} s of demonstrations per row; collection on {} workers",
        a.seconds, a.workers
    );
    println!(
        "{:<8} {:>14} {:>16} {:>22}",
        "task", "physics (x RT)", "+2 cameras (x RT)", "collect (s / success)"
    );
    for r in &rows {
        let c = r.collect_s.map_or("-".to_string(), |s| {
            format!("{s:.1} / {}/{}", r.collect_success, r.collect_episodes)
        });
        println!(
            "{:<8} {:>14.1} {:>16.1} {:>22}",
            r.task, r.rtf_physics, r.rtf_cameras, c
        );
    }
    println!(
        "targets: physics >= 50x, with cameras >= 10x, 100 demonstrations < 300 s per task on 2 cores"
    );
    Ok(ExitCode::SUCCESS)
}
