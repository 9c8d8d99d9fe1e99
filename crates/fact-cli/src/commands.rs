//! Command-line definitions and their handlers.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand};
use fact_core::Observation;
use fact_policy::{
    Checkpoint, ForceMethod, NoiseSchedule, PolicyConfig, PolicyModel, SamplingCost, load_policy,
};
use fact_train::{SourceConfig, SyntheticSource, TrainConfig, read_metrics};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use fact_bench::plot::{self, Panel, Series};

/// fact: force-aware flow-matching policies for contact-rich manipulation.
#[derive(Debug, Parser)]
#[command(name = "fact", version, about, long_about = None)]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// The main job: a reduced reproduction of the paper's experiment: pi0.5 against FACT on a
    /// force-critical task, 40 rollouts each, Fisher's exact test, a report.
    Quickstart(QuickstartArgs),
    /// Noise schedules: probability mass below a threshold, means, densities (paper fig. 3a).
    Schedule(ScheduleArgs),
    /// Model inspection.
    Model {
        #[command(subcommand)]
        command: ModelCommand,
    },
    /// Train the base policy (the stand-in for pretrained pi0.5): a plain policy, no force
    /// encoder, no LoRA; post-train from it with `fact train --init`.
    Pretrain(TrainArgs),
    /// Train a policy from a TOML config (from scratch, or post-train with --init and --lora).
    Train(TrainArgs),
    /// One action chunk from a checkpoint and an observation.
    Sample(SampleArgs),
    /// Plots of training runs.
    Plot {
        #[command(subcommand)]
        command: PlotCommand,
    },
    /// Record scripted demonstrations in simulation into a LeRobot v3.0 dataset.
    Collect(crate::sim::CollectArgs),
    /// A policy's own rollouts with the demonstrator's actions for every state they visit
    /// (DAgger's data step), into a LeRobot v3.0 dataset to train on beside the demonstrations.
    Dagger(crate::sim::DaggerArgs),
    /// Inspect or plot a dataset.
    Dataset {
        #[command(subcommand)]
        command: crate::sim::DatasetCommand,
    },
    /// The paper's experiments from a protocol file (`fact bench --protocol
    /// configs/paper.toml`), or a speed benchmark that prints its figures (`fact bench policy`,
    /// `fact bench sim`).
    Bench(BenchArgs),
    /// Reports of protocol benches.
    Report {
        #[command(subcommand)]
        command: ReportCommand,
    },
    /// Closed-loop rollouts of a checkpoint in simulation: success rate, Wilson interval,
    /// failure labels and their force-trace diagnosis, Fisher's exact test against a baseline.
    Eval(crate::eval::EvalArgs),
    /// Failure modes from force traces alone, of a rollout log or a dataset, beside the
    /// ground-truth labels where there are any.
    Diagnose(crate::eval::DiagnoseArgs),
    /// Probes of a trained policy (`fact probe force`: how much its actions depend on F/T).
    Probe {
        #[command(subcommand)]
        command: ProbeCommand,
    },
    /// Serve a checkpoint over openpi's websocket protocol (`openpi-client` connects
    /// unchanged), with `GET /healthz`, an optional API key and one F/T history per client.
    Serve(crate::serve::ServeArgs),
    /// One simulated episode driven by a policy server (`--server ws://..`) or a checkpoint,
    /// step by step (the same outcome as `fact eval` for the seed) or through the real-time
    /// two-rate runner (`--realtime`).
    Run(crate::serve::RunArgs),
}

#[derive(Debug, Args)]
struct QuickstartArgs {
    /// Output folder.
    #[arg(long, default_value = "runs/quickstart")]
    out: PathBuf,
    /// Parallel rollouts and collection workers (default: one per core).
    #[arg(long)]
    workers: Option<usize>,
    #[command(flatten)]
    device: crate::args::DeviceArgs,
}

#[derive(Debug, Args)]
#[command(args_conflicts_with_subcommands = true)]
struct BenchArgs {
    #[command(subcommand)]
    command: Option<crate::bench::BenchCommand>,
    /// Protocol file (configs/paper.toml, configs/smoke.toml): data, bases, post-training,
    /// evaluation and the report, each stage cached and resumed.
    #[arg(long)]
    protocol: Option<PathBuf>,
    /// Bench folder (default runs/bench-<protocol name>).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Only these tables (comma-separated names from the protocol); `base` runs only the
    /// demonstrations and the pretrained bases.
    #[arg(long, value_delimiter = ',')]
    only: Vec<String>,
    /// Run shard i of N (`--shard 0/4`): every N-th (method, task) job from the i-th; join the
    /// shard folders with `fact report merge`.
    #[arg(long)]
    shard: Option<String>,
    /// Parallel rollouts and collection workers (default: one per core).
    #[arg(long)]
    workers: Option<usize>,
    #[command(flatten)]
    device: crate::args::DeviceArgs,
}

#[derive(Debug, Subcommand)]
enum ProbeCommand {
    /// How much a checkpoint's actions depend on the F/T stream, on a dataset's contact
    /// frames: the first action with its own F/T and with another episode's (all of it, the
    /// current window, the history), against the demonstrator's.
    Force(crate::probe::ProbeForceArgs),
    /// Whether an image encoder can tell where the object is: the encoder and a small head
    /// trained to regress the tool-to-object offset from a dataset's first episodes, measured
    /// on the held-out last ones (a cheap check before training a policy over a workspace).
    Localise(crate::localise::ProbeLocaliseArgs),
}

#[derive(Debug, Subcommand)]
enum ReportCommand {
    /// Re-render the report of a bench folder into <folder>/report.
    Render {
        /// The bench folder.
        dir: PathBuf,
    },
    /// Join shard folders of one protocol into one folder and render its report.
    Merge {
        /// Destination bench folder.
        #[arg(long)]
        out: PathBuf,
        /// The shard folders.
        shards: Vec<PathBuf>,
    },
    /// The exact power of the one-sided Fisher test between two success rates: how often
    /// a comparison of that many rollouts each reaches p < alpha, and how many rollouts it
    /// would take to reach a target power. Plan a check with it before running it.
    Power(PowerArgs),
}

#[derive(Debug, Args)]
struct PowerArgs {
    /// The method's success rate and the baseline's, in [0, 1] (e.g. `0.525,0.30`).
    #[arg(long, value_delimiter = ',', required = true)]
    rates: Vec<f64>,
    /// Rollouts per arm (repeatable or comma-separated).
    #[arg(long, value_delimiter = ',', default_value = "40,80,160")]
    rollouts: Vec<u32>,
    /// Level of the test.
    #[arg(long, default_value_t = 0.05)]
    alpha: f64,
    /// Power for the rollouts-needed line.
    #[arg(long, default_value_t = 0.8)]
    target: f64,
}

fn report_power(a: &PowerArgs) -> Result<()> {
    let [pm, pb] = a.rates[..] else {
        bail!(
            "--rates takes two rates, METHOD,BASELINE; got {:?}",
            a.rates
        );
    };
    for (name, v) in [("--rates", pm), ("--rates", pb), ("--target", a.target)] {
        if !(0.0..=1.0).contains(&v) {
            bail!("{name}: {v} is not in [0, 1]");
        }
    }
    if !(a.alpha > 0.0 && a.alpha < 1.0) {
        bail!("--alpha: {} is not in (0, 1)", a.alpha);
    }
    if let Some(n) = a.rollouts.iter().find(|&&n| n == 0 || n > 20_000) {
        bail!("--rollouts: {n} is not in 1..=20000");
    }
    println!(
        "one-sided Fisher at alpha = {}, method {:.1} % against baseline {:.1} %",
        a.alpha,
        100.0 * pm,
        100.0 * pb
    );
    for &n in &a.rollouts {
        let p = fact_eval::fisher_power(pm, n, pb, n, a.alpha);
        println!(
            "  {n} rollouts each: p < {} with probability {p:.3}",
            a.alpha
        );
    }
    const MAX: u32 = 5_000;
    match fact_eval::rollouts_for_power(pm, pb, a.target, a.alpha, MAX) {
        Some((n, p)) => println!(
            "  power {} needs about {n} rollouts each ({p:.3})",
            a.target
        ),
        None if pm <= pb => println!(
            "  power {} is never reached: the method's rate is not above the baseline's",
            a.target
        ),
        None => println!("  power {} needs more than {MAX} rollouts each", a.target),
    }
    Ok(())
}

#[derive(Debug, Args)]
struct ScheduleArgs {
    /// Schedules to compare: beta, beta:A,B, ln, ln:M, ln:M,S, uniform, ln+beta:SHARE,
    /// ln+beta:SHARE,M,S (repeatable; default beta, ln:1.5, uniform). Ratios are to the first.
    #[arg(short, long = "schedule")]
    schedules: Vec<String>,
    /// Threshold x of P(tau < x).
    #[arg(long, default_value_t = 0.2)]
    below: f64,
    /// Monte Carlo draws for the sampled column.
    #[arg(long, default_value_t = 1_000_000)]
    samples: usize,
    /// Seed of the draws.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Draw the densities to FILE.png or FILE.svg.
    #[arg(long)]
    plot: Option<PathBuf>,
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Subcommand)]
enum ModelCommand {
    /// Parameters per module, computed from the config (no weights are allocated), or what
    /// a pi0 / pi0.5 checkpoint folder holds (`--checkpoint`).
    Info {
        /// A LeRobot or openpi pi0 / pi0.5 checkpoint folder (`model.safetensors`,
        /// `config.json`): print its variant, widths, parameters and dtype.
        #[arg(long, conflicts_with_all = ["variant", "layers"])]
        checkpoint: Option<PathBuf>,
        /// Preset: tiny, small, pi05_base.
        #[arg(long, default_value = "small")]
        preset: String,
        /// Variant: pi05, pi0, pi0_adarms.
        #[arg(long)]
        variant: Option<String>,
        /// Force method: none, fact, fact-no-gate, fact-no-current, fact-no-history, tavla,
        /// forcevla, or
        /// `all` for the added-parameter table of every method.
        #[arg(long, default_value = "none")]
        force: String,
        /// Override the preset's layer count (as `fact bench policy --layers`).
        #[arg(long)]
        layers: Option<usize>,
        /// Print JSON: the counts, the config they were computed from, and the multiply-adds
        /// of one sampling call by part (what `bench/pytorch/replica.py` checks itself against).
        #[arg(long)]
        json: bool,
    },
}

#[derive(Debug, Args)]
struct TrainArgs {
    /// Training config (TOML); see configs/.
    #[arg(long)]
    config: PathBuf,
    /// Run folder (checkpoint.safetensors, metrics.jsonl); default runs/<config name>.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Continue the run in the folder from its checkpoint.
    #[arg(long, conflicts_with = "overwrite")]
    resume: bool,
    /// Replace the run the folder holds (its checkpoint and metrics); without it or --resume
    /// a folder with a checkpoint is refused.
    #[arg(long)]
    overwrite: bool,
    /// Override the config's total steps.
    #[arg(long)]
    steps: Option<u64>,
    #[command(flatten)]
    device: crate::args::DeviceArgs,
    /// Draw the loss curves to <out>/metrics.png at the end.
    #[arg(long)]
    plot: bool,
    /// Start from this base checkpoint (matching weights copied, base statistics kept), or
    /// post-train a pi0.5 / pi0 checkpoint folder (LeRobot's layout: `model.safetensors`,
    /// `config.json`, its processor files and `tokenizer.json`) on the config's LeRobot
    /// datasets, with --lora; the result goes to <out>/policy/.
    #[arg(long)]
    init: Option<PathBuf>,
    /// Start the image encoder from this file (`fact probe localise --save-encoder`), the rest
    /// from the config's seed.
    #[arg(long, conflicts_with = "init")]
    init_vision: Option<PathBuf>,
    /// LoRA rank for post-training (alpha = 2 x rank): the base frozen, adapters and force
    /// modules trained.
    #[arg(long)]
    lora: Option<usize>,
    /// With --lora on a pi0.5 / pi0 folder: adapters on SigLIP's projections too (the
    /// config's `[lora] vision = true`).
    #[arg(long, requires = "lora")]
    lora_vision: bool,
}

#[derive(Debug, Args)]
struct SampleArgs {
    /// Checkpoint file, or a pi0.5 / pi0 checkpoint folder.
    #[arg(long)]
    checkpoint: PathBuf,
    /// Observation as JSON (the `Observation` type).
    #[arg(long, conflicts_with = "synthetic")]
    observation: Option<PathBuf>,
    /// Use sample INDEX of the checkpoint's training source (synthetic or dataset).
    #[arg(long)]
    synthetic: Option<usize>,
    /// Sampler noise seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// A pi0.5 / pi0 folder: the sampler's initial noise from this JSON file (an array of
    /// chunk x 32 numbers), in place of the seed's (to compare with LeRobot given the same).
    #[arg(long, conflicts_with = "seed")]
    noise: Option<PathBuf>,
    /// Also write the observation used to this JSON file.
    #[arg(long)]
    save_observation: Option<PathBuf>,
    /// Print JSON.
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    device: crate::args::DeviceArgs,
}

#[derive(Debug, Subcommand)]
enum PlotCommand {
    /// Loss curves and the per-tau-bin gradient shares of a training run.
    Metrics {
        /// Run folder (holding metrics.jsonl).
        run: PathBuf,
        /// Output file (.png or .svg); default <run>/metrics.png.
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

/// Dispatch.
pub fn run(cli: Cli) -> Result<ExitCode> {
    match cli.command {
        Command::Quickstart(a) => quickstart(a),
        Command::Schedule(a) => schedule(a),
        Command::Model {
            command:
                ModelCommand::Info {
                    checkpoint: Some(dir),
                    json,
                    ..
                },
        } => pi_checkpoint_info(&dir, json),
        Command::Model {
            command:
                ModelCommand::Info {
                    checkpoint: None,
                    preset,
                    variant,
                    force,
                    layers,
                    json,
                },
        } => model_info(&preset, variant.as_deref(), &force, layers, json),
        Command::Pretrain(a) => train(a, true),
        Command::Train(a) => train(a, false),
        Command::Sample(a) => sample(a),
        Command::Plot {
            command: PlotCommand::Metrics { run, out },
        } => {
            let out = out.unwrap_or_else(|| run.join("metrics.png"));
            plot_metrics(&run, &out)?;
            println!("wrote {}", out.display());
            Ok(ExitCode::SUCCESS)
        }
        Command::Bench(a) => bench(a),
        Command::Report { command } => {
            match command {
                ReportCommand::Render { dir } => {
                    println!("report: {}", fact_bench::report::render(&dir)?.display())
                }
                ReportCommand::Merge { out, shards } => println!(
                    "report: {}",
                    fact_bench::report::merge(&out, &shards)?.display()
                ),
                ReportCommand::Power(a) => report_power(&a)?,
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Collect(a) => crate::sim::collect(a),
        Command::Dagger(a) => crate::sim::dagger(a),
        Command::Dataset { command } => crate::sim::dataset(command),
        Command::Eval(a) => crate::eval::eval(a),
        Command::Diagnose(a) => crate::eval::diagnose_cmd(a),
        Command::Probe {
            command: ProbeCommand::Force(a),
        } => crate::probe::probe(a),
        Command::Probe {
            command: ProbeCommand::Localise(a),
        } => crate::localise::run(a),
        Command::Serve(a) => crate::serve::serve(a),
        Command::Run(a) => crate::serve::run(a),
    }
}

fn bench(a: BenchArgs) -> Result<ExitCode> {
    if let Some(c) = a.command {
        return crate::bench::run(c);
    }
    let Some(path) = a.protocol else {
        bail!("give --protocol FILE.toml (e.g. configs/paper.toml), or a subcommand: policy, sim");
    };
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("reading protocol {}", path.display()))?;
    let p = fact_bench::protocol::Protocol::from_toml(&text)
        .with_context(|| format!("protocol {}", path.display()))?;
    let out = a
        .out
        .unwrap_or_else(|| PathBuf::from("runs").join(format!("bench-{}", p.name)));
    let shard = a
        .shard
        .as_deref()
        .map(parse_shard)
        .transpose()?
        .unwrap_or((0, 1));
    fact_bench::report::record_provenance(&out)?;
    let opt = fact_bench::protocol::RunOptions {
        only: a.only,
        shard,
        workers: a
            .workers
            .unwrap_or_else(fact_bench::collect::default_workers),
        device: a.device.device,
    };
    let jobs = fact_bench::protocol::run(&p, &text, &out, &opt)?;
    let md = fact_bench::report::render(&out)?;
    println!("{} jobs run in {}", jobs.len(), out.display());
    print!(
        "{}",
        std::fs::read_to_string(&md)
            .unwrap_or_default()
            .split("### Failure modes")
            .next()
            .unwrap_or("")
    );
    println!("report: {}", md.display());
    Ok(ExitCode::SUCCESS)
}

fn quickstart(a: QuickstartArgs) -> Result<ExitCode> {
    let p = fact_bench::protocol::Protocol::from_toml(fact_bench::protocol::QUICKSTART)
        .context("embedded quickstart protocol")?;
    println!("fact quickstart: {}", p.notes.lines().next().unwrap_or(""));
    println!(
        "folder: {} (a killed run resumes; delete it to start over)",
        a.out.display()
    );
    let started = std::time::Instant::now();
    fact_bench::report::record_provenance(&a.out)?;
    let opt = fact_bench::protocol::RunOptions {
        only: Vec::new(),
        shard: (0, 1),
        workers: a
            .workers
            .unwrap_or_else(fact_bench::collect::default_workers),
        device: a.device.device,
    };
    fact_bench::protocol::run(&p, fact_bench::protocol::QUICKSTART, &a.out, &opt)?;
    let md = fact_bench::report::render(&a.out)?;
    let text = std::fs::read_to_string(&md).unwrap_or_default();
    println!();
    print!("{}", text.split("### Figures").next().unwrap_or(""));
    println!(
        "report: {} ({:.1} min)",
        md.display(),
        started.elapsed().as_secs_f64() / 60.0
    );
    Ok(ExitCode::SUCCESS)
}

fn parse_schedules(names: &[String]) -> Result<Vec<NoiseSchedule>> {
    let names: Vec<String> = if names.is_empty() {
        vec!["beta".into(), "ln:1.5".into(), "uniform".into()]
    } else {
        names.to_vec()
    };
    names.iter().map(|n| Ok(NoiseSchedule::parse(n)?)).collect()
}

fn schedule(a: ScheduleArgs) -> Result<ExitCode> {
    if !(a.below > 0.0 && a.below < 1.0) {
        bail!("--below must be in (0, 1), got {}", a.below);
    }
    if a.samples == 0 {
        bail!("--samples must be at least 1");
    }
    let schedules = parse_schedules(&a.schedules)?;
    let mut rows = Vec::new();
    let first = schedules[0].cdf(a.below);
    for s in &schedules {
        let mut rng = ChaCha8Rng::seed_from_u64(a.seed);
        let hits = (0..a.samples)
            .filter(|_| s.sample(&mut rng) < a.below)
            .count();
        let exact = s.cdf(a.below);
        rows.push(serde_json::json!({
            "schedule": s,
            "label": s.label(),
            "below": a.below,
            "p_below_exact": exact,
            "p_below_sampled": hits as f64 / a.samples as f64,
            "mean": s.mean(),
            "ratio_to_first": exact / first,
        }));
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
    } else {
        // The label column as wide as the longest label (a mixture's names both parts).
        let width = rows
            .iter()
            .map(|r| r["label"].as_str().unwrap_or("").len())
            .max()
            .unwrap_or(0)
            .max(22);
        println!(
            "{:<width$} {:>14} {:>16} {:>8} {:>9}",
            "schedule",
            format!("P(tau<{}) exact", a.below),
            format!("sampled (n={})", a.samples),
            "mean",
            "ratio"
        );
        for r in &rows {
            println!(
                "{:<width$} {:>13.1}% {:>15.2}% {:>8.3} {:>8.1}x",
                r["label"].as_str().unwrap_or(""),
                r["p_below_exact"].as_f64().unwrap_or(f64::NAN) * 100.0,
                r["p_below_sampled"].as_f64().unwrap_or(f64::NAN) * 100.0,
                r["mean"].as_f64().unwrap_or(f64::NAN),
                r["ratio_to_first"].as_f64().unwrap_or(f64::NAN),
            );
        }
    }
    if let Some(path) = &a.plot {
        let series = schedules
            .iter()
            .map(|s| Series {
                label: format!(
                    "{}: {:.1}% below {}",
                    s.label(),
                    s.cdf(a.below) * 100.0,
                    a.below
                ),
                points: (1..1000)
                    .map(|i| {
                        let x = i as f64 / 1000.0;
                        (x, s.pdf(x))
                    })
                    .collect(),
            })
            .collect();
        plot::draw(
            path,
            &[Panel {
                title: format!(
                    "Noise-level densities; tau < {} is the contact-correction regime",
                    a.below
                ),
                x_label: "tau (0 = clean, 1 = noise)".into(),
                y_label: "density".into(),
                series,
                vlines: vec![a.below],
                log_y: false,
            }],
        )?;
        eprintln!("wrote {}", path.display());
    }
    Ok(ExitCode::SUCCESS)
}

/// Parameter counts by part as a JSON object.
fn counts_json(parts: &[(&str, usize)]) -> serde_json::Map<String, serde_json::Value> {
    parts
        .iter()
        .map(|(k, n)| (k.to_string(), (*n).into()))
        .collect()
}

/// `fact model info --checkpoint DIR`: what a pi0 / pi0.5 checkpoint folder holds.
fn pi_checkpoint_info(dir: &Path, json: bool) -> Result<ExitCode> {
    use burn::module::Module;
    let dev = fact_nn::device(fact_nn::DeviceKind::Flex, false);
    let ck = fact_policy::pi::load_pi(dir, &dev)?;
    let (c, m) = (&ck.config, &ck.model);
    let parts: Vec<(&str, usize)> = vec![
        ("vision", m.vision.num_params() + m.projector.num_params()),
        ("embedding", m.embed.num_params()),
        (
            "backbone.layers",
            m.backbone.iter().map(|l| l.num_params()).sum(),
        ),
        (
            "expert.layers",
            m.expert.iter().map(|l| l.num_params()).sum(),
        ),
        (
            "expert.head",
            m.expert_norm.num_params()
                + m.action_in.num_params()
                + m.action_out.num_params()
                + m.time_in.num_params()
                + m.time_out.num_params()
                + m.state_proj.as_ref().map_or(0, |s| s.num_params()),
        ),
    ];
    let layout = format!("{:?}", ck.layout).to_lowercase();
    // LeRobot's pre- and post-processor beside the weights (the prompt, the statistics).
    let processor = fact_policy::pi::PiProcessor::load(dir);
    let processor_json = match &processor {
        Ok(p) => serde_json::json!({"max_length": p.max_length, "state_dim": p.state.dims(),
            "action_dim": p.action.dims(), "state_norm": format!("{:?}", p.state.kind),
            "action_norm": format!("{:?}", p.action.kind)}),
        Err(e) => serde_json::json!({"error": e.to_string()}),
    };
    // fact's own part of a folder it post-trained: the cameras and the force method.
    let meta_path = dir.join(fact_policy::pi::FACT_JSON);
    let meta: Option<fact_policy::pi::PiMeta> = if meta_path.exists() {
        let text = std::fs::read_to_string(&meta_path)
            .with_context(|| format!("reading {}", meta_path.display()))?;
        Some(
            serde_json::from_str(&text)
                .with_context(|| format!("{}: not fact's description", meta_path.display()))?,
        )
    } else {
        None
    };
    if json {
        let p = counts_json(&parts);
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::json!({
                "checkpoint": dir.display().to_string(),
                "fact": meta.as_ref().map(|m| serde_json::json!({"cameras": m.cameras,
                    "state_dim": m.state_dim, "action_dim": m.action_dim,
                    "force": m.force.label()})),
                "variant": c.variant.name(),
                "layout": layout,
                "dtype": ck.dtype,
                "params": m.num_params(),
                "modules": p,
                "vision": {"width": c.vision.width, "mlp": c.vision.mlp, "layers": c.vision.layers,
                    "heads": c.vision.heads, "patch": c.vision.patch, "image": c.vision.image,
                    "tokens": c.vision.tokens()},
                "backbone": {"width": c.backbone.width, "mlp": c.backbone.mlp},
                "expert": {"width": c.expert.width, "mlp": c.expert.mlp},
                "attention": c.attention,
                "vocab": c.vocab,
                "action_dim": c.action_dim,
                "state_dim": c.state_dim,
                "chunk": c.chunk,
                "steps": c.steps,
                "processor": processor_json,
            }))?
        );
        return Ok(ExitCode::SUCCESS);
    }
    println!(
        "{}: {} ({layout} names, {}), {} parameters",
        dir.display(),
        c.variant.name(),
        ck.dtype,
        group_digits(m.num_params())
    );
    println!(
        "SigLIP: width {}, MLP {}, {} layers, {} heads, {} px images in {} px patches ({} tokens each)",
        c.vision.width,
        c.vision.mlp,
        c.vision.layers,
        c.vision.heads,
        c.vision.image,
        c.vision.patch,
        c.vision.tokens()
    );
    println!(
        "Gemma: width {} (MLP {}), expert width {} (MLP {}), {} layers, {} query heads and {} key/value head of {}, vocabulary {}",
        c.backbone.width,
        c.backbone.mlp,
        c.expert.width,
        c.expert.mlp,
        c.attention.layers,
        c.attention.heads,
        c.attention.kv_heads,
        c.attention.head_dim,
        group_digits(c.vocab)
    );
    println!(
        "actions: chunk {} of width {}{}, {} Euler steps",
        c.chunk,
        c.action_dim,
        c.state_dim
            .map_or(String::new(), |d| format!(", state token of width {d}")),
        c.steps
    );
    match &processor {
        Ok(p) => println!(
            "processor: prompts of {} positions, states of {} ({:?}) and actions of {} ({:?}), tokenizer.json",
            p.max_length,
            p.state.dims(),
            p.state.kind,
            p.action.dims(),
            p.action.kind
        ),
        Err(e) => println!("processor: not usable ({e})"),
    }
    if let Some(m) = &meta {
        println!(
            "post-trained by fact: cameras {}, state {}, actions {}, force {}{}",
            m.cameras.join(", "),
            m.state_dim,
            m.action_dim,
            m.force.label(),
            if m.force.enabled() {
                format!(" ({})", fact_policy::pi::FORCE_FILE)
            } else {
                String::new()
            }
        );
    }
    println!("{:<18} {:>15}", "module", "parameters");
    for (k, n) in &parts {
        println!("{k:<18} {:>15}", group_digits(*n));
    }
    Ok(ExitCode::SUCCESS)
}

fn model_info(
    preset: &str,
    variant: Option<&str>,
    force: &str,
    layers: Option<usize>,
    json: bool,
) -> Result<ExitCode> {
    let mut c = PolicyConfig::preset(preset)?;
    if let Some(v) = variant {
        c.variant = v.parse()?;
    }
    if let Some(l) = layers {
        anyhow::ensure!(l > 0, "--layers: 0 layers, expected at least 1");
        c.attention.layers = l;
    }
    if force == "all" {
        return added_params_table(&c, preset, json);
    }
    c.force.method = force.parse()?;
    let counts = PolicyModel::param_counts(&c);
    let total: usize = counts.iter().map(|(_, n)| n).sum();
    if json {
        let m = counts_json(&counts);
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::json!({
                "preset": preset,
                "variant": c.variant,
                "modules": m,
                "total": total,
                "sampling_macs": SamplingCost::of(&c),
                "config": c,
            }))?
        );
    } else {
        println!(
            "preset {preset} ({:?}): backbone width {}, expert width {}, {} layers, prefix {} tokens, horizon {}",
            c.variant,
            c.backbone.width,
            c.expert.width,
            c.attention.layers,
            c.prefix_len(),
            c.horizon
        );
        println!("{:<18} {:>15}", "module", "parameters");
        for (k, n) in &counts {
            println!("{k:<18} {:>15}", group_digits(*n));
        }
        println!("{:<18} {:>15}", "total", group_digits(total));
    }
    Ok(ExitCode::SUCCESS)
}

/// The parameters each force method adds on top of the shared backbone (paper table A.2).
fn added_params_table(base: &PolicyConfig, preset: &str, json: bool) -> Result<ExitCode> {
    let base_total: usize = PolicyModel::param_counts(base).iter().map(|(_, n)| n).sum();
    let base_cost = SamplingCost::of(base);
    let plain_macs = base_cost.total() as f64;
    let mut rows = Vec::new();
    for name in ForceMethod::NAMES.iter().skip(1) {
        let c = base.clone().with_force(name.parse()?, false);
        let parts: Vec<(&str, usize)> = PolicyModel::param_counts(&c)
            .into_iter()
            .filter(|(k, _)| k.starts_with("force."))
            .collect();
        let added: usize = parts.iter().map(|(_, n)| n).sum();
        let macs = SamplingCost::of(&c).total() as f64;
        rows.push((name.to_string(), added, parts, macs / plain_macs - 1.0));
    }
    if json {
        let v: Vec<serde_json::Value> = rows
            .iter()
            .map(|(n, a, parts, macs)| {
                serde_json::json!({"method": n, "added": a, "parts": counts_json(parts), "added_sampling_macs_share": macs})
            })
            .collect();
        println!(
            "{}",
            serde_json::to_string_pretty(
                &serde_json::json!({"preset": preset, "base": base_total, "base_sampling_macs": base_cost, "methods": v})
            )?
        );
    } else {
        println!(
            "added parameters at preset {preset} (backbone and expert: {})",
            group_digits(base_total)
        );
        println!(
            "sampling one action chunk with the KV cache costs the plain policy {:.3} GMAC (prefix {:.3}, context {:.3}, {} Euler steps {:.3}; image encoder not counted)",
            plain_macs / 1e9,
            base_cost.prefix as f64 / 1e9,
            base_cost.context as f64 / 1e9,
            base.sample_steps,
            base_cost.steps as f64 / 1e9,
        );
        println!(
            "{:<18} {:>12} {:>14}   parts",
            "method", "added", "sampling MACs"
        );
        for (n, a, parts, macs) in &rows {
            let p: Vec<String> = parts
                .iter()
                .map(|(k, v)| format!("{k} {}", group_digits(*v)))
                .collect();
            println!(
                "{n:<18} {:>12} {:>13.1}%   {}",
                group_digits(*a),
                macs * 100.0,
                p.join(", ")
            );
        }
        println!(
            "paper table A.2 at pi0.5 widths: FACT about 2.2 M, TA-VLA about 2.1 M, ForceVLA about 45 M"
        );
    }
    Ok(ExitCode::SUCCESS)
}

/// `1234567` -> `1,234,567`.
pub fn group_digits(n: usize) -> String {
    let s = n.to_string();
    let mut out = String::new();
    for (i, ch) in s.chars().enumerate() {
        if i > 0 && (s.len() - i).is_multiple_of(3) {
            out.push(',');
        }
        out.push(ch);
    }
    out
}

fn train(a: TrainArgs, pretrain: bool) -> Result<ExitCode> {
    let mut config = TrainConfig::from_file(&a.config)?;
    if let Some(s) = a.steps {
        config.steps = s;
    }
    if let Some(p) = &a.init_vision {
        config.init_vision = Some(p.display().to_string());
    }
    if let Some(p) = &a.init {
        config.init = Some(p.display().to_string());
    }
    if let Some(r) = a.lora {
        config.lora = Some(fact_policy::LoraConfig {
            rank: r,
            alpha: 2.0 * r as f32,
            vision: a.lora_vision || config.lora.as_ref().is_some_and(|l| l.vision),
        });
    }
    config.validate()?;
    if pretrain {
        let p = config.policy_config()?;
        if p.force.enabled() || config.lora.is_some() || config.init.is_some() {
            bail!(
                "{}: pretrain trains the plain base policy: no force method, no LoRA, no --init (got force {}, lora {:?}, init {:?})",
                a.config.display(),
                p.force.label(),
                config.lora,
                config.init
            );
        }
    }
    let out = a.out.clone().unwrap_or_else(|| {
        PathBuf::from("runs").join(
            a.config
                .file_stem()
                .map(|s| s.to_string_lossy().to_string())
                .unwrap_or_else(|| "run".into()),
        )
    });
    let kind = a.device.device;
    if let Some(init) = config.init.clone().map(PathBuf::from)
        && fact_policy::pi::is_pi_checkpoint(&init)
    {
        if pretrain {
            bail!(
                "{}: a pi0.5 / pi0 checkpoint is a pretrained base already; post-train it with `fact train --init`",
                init.display()
            );
        }
        if a.overwrite {
            for name in [
                fact_train::pi::PI_STATE_FILE,
                fact_train::trainer::METRICS_FILE,
            ] {
                let p = out.join(name);
                if p.exists() {
                    std::fs::remove_file(&p)
                        .with_context(|| format!("removing {}", p.display()))?;
                }
            }
        }
        let policy =
            fact_bench::train::run_pi_training(config, &init, &out, kind, a.resume, "train")?;
        println!(
            "policy:     {} (serve it with `fact serve --checkpoint {}`)",
            policy.display(),
            policy.display()
        );
        return report_run(&out, a.plot);
    }
    if a.overwrite {
        fact_train::remove_run(&out)?;
    }
    let trainer = fact_bench::train::run_training(config, &out, kind, a.resume, "train")?;
    println!("checkpoint: {}", trainer.checkpoint_path().display());
    report_run(&out, a.plot)
}

/// Say where a run's metrics are, and draw them to `<out>/metrics.png` with `plot`.
fn report_run(out: &Path, plot: bool) -> Result<ExitCode> {
    println!(
        "metrics:    {}",
        out.join(fact_train::trainer::METRICS_FILE).display()
    );
    if plot {
        let png = out.join("metrics.png");
        plot_metrics(out, &png)?;
        println!("plot:       {}", png.display());
    }
    Ok(ExitCode::SUCCESS)
}

fn plot_metrics(run: &Path, out: &Path) -> Result<()> {
    let m = read_metrics(&run.join(fact_train::trainer::METRICS_FILE))?;
    if m.is_empty() {
        bail!("{}: no metrics yet", run.display());
    }
    let loss = Series {
        label: "flow loss".into(),
        points: m.iter().map(|r| (r.step as f64, r.loss as f64)).collect(),
    };
    let below = |v: &[f32]| (v[0] + v[1]) as f64;
    let grad = Series {
        label: "share of gradient norm from tau < 0.2".into(),
        points: m
            .iter()
            .filter_map(|r| r.grad_share.as_ref().map(|g| (r.step as f64, below(g))))
            .collect(),
    };
    let mass = Series {
        label: "share of samples with tau < 0.2".into(),
        points: m
            .iter()
            .map(|r| (r.step as f64, below(&r.tau_share)))
            .collect(),
    };
    let low_loss = Series {
        label: "loss of samples with tau < 0.1".into(),
        points: m
            .iter()
            .filter_map(|r| r.bin_loss[0].map(|l| (r.step as f64, l as f64)))
            .collect(),
    };
    Ok(plot::draw(
        out,
        &[
            Panel {
                title: format!("Training loss ({})", run.display()),
                x_label: "step".into(),
                y_label: "loss".into(),
                series: vec![loss, low_loss],
                vlines: vec![],
                log_y: true,
            },
            Panel {
                title: "Training signal in the contact-correction regime".into(),
                x_label: "step".into(),
                y_label: "share".into(),
                series: vec![grad, mass],
                vlines: vec![],
                log_y: false,
            },
        ],
    )?)
}

fn sample(a: SampleArgs) -> Result<ExitCode> {
    let device = fact_nn::device(a.device.device, false);
    if fact_policy::pi::is_pi_checkpoint(&a.checkpoint) {
        return sample_pi(&a, &device);
    }
    anyhow::ensure!(
        a.noise.is_none(),
        "--noise is for a pi0.5 / pi0 checkpoint folder"
    );
    let policy = load_policy(&a.checkpoint, &device)?;
    let obs: Observation = match (&a.observation, a.synthetic) {
        (Some(p), _) => {
            let text =
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            serde_json::from_str(&text)
                .with_context(|| format!("{}: not an observation", p.display()))?
        }
        (None, Some(i)) => {
            let ck = Checkpoint::read(&a.checkpoint)?;
            let cfg: TrainConfig = ck
                .meta
                .get("fact.train")
                .map(|t| serde_json::from_str(t))
                .transpose()?
                .with_context(|| {
                    format!("{}: no training config stored", a.checkpoint.display())
                })?;
            match &cfg.source {
                SourceConfig::Synthetic(s) => {
                    SyntheticSource::new(s.clone(), &ck.policy).observation(i).0
                }
                SourceConfig::Lerobot { .. } => fact_train::build_source(&cfg)?.get(i)?.observation,
            }
        }
        (None, None) => bail!("give --observation FILE.json or --synthetic INDEX"),
    };
    if let Some(p) = &a.save_observation {
        fact_nn::params::atomic_write(p, serde_json::to_string_pretty(&obs)?.as_bytes())?;
    }
    let chunk = policy.predict(&obs, a.seed)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&chunk)?);
    } else {
        println!(
            "action chunk: {} steps x {} values (dx dy dz [m], rx ry rz [rad], gripper)",
            chunk.horizon, chunk.action_dim
        );
        for h in 0..chunk.horizon {
            let row: Vec<String> = chunk.step(h).iter().map(|v| format!("{v:+.5}")).collect();
            println!("{h:>3}  {}", row.join(" "));
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// `fact sample` of a pi0.5 / pi0 checkpoint folder: one chunk for a saved observation, in
/// the dataset's units.
fn sample_pi(a: &SampleArgs, device: &fact_nn::Device) -> Result<ExitCode> {
    let policy = fact_policy::pi::PiPolicy::load(&a.checkpoint, device)
        .with_context(|| format!("loading {}", a.checkpoint.display()))?;
    let Some(p) = &a.observation else {
        bail!("a pi0.5 / pi0 folder samples a saved observation: give --observation FILE.json");
    };
    let read =
        |p: &Path| std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()));
    let obs: Observation = serde_json::from_str(&read(p)?)
        .with_context(|| format!("{}: not an observation", p.display()))?;
    let chunk = match &a.noise {
        Some(n) => {
            let noise: Vec<f32> = serde_json::from_str(&read(n)?)
                .with_context(|| format!("{}: not a JSON array of numbers", n.display()))?;
            policy.predict_with_noise(&obs, &noise)?
        }
        None => policy.predict(&obs, a.seed)?,
    };
    if a.json {
        println!("{}", serde_json::to_string_pretty(&chunk)?);
    } else {
        println!(
            "action chunk: {} steps x {} values (the dataset's action feature, its units)",
            chunk.horizon, chunk.action_dim
        );
        for h in 0..chunk.horizon {
            let row: Vec<String> = chunk.step(h).iter().map(|v| format!("{v:+.5}")).collect();
            println!("{h:>3}  {}", row.join(" "));
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// Parse `--shard i/N`.
pub fn parse_shard(s: &str) -> Result<(usize, usize)> {
    let (i, n) = s
        .split_once('/')
        .with_context(|| format!("--shard {s:?}: write it as i/N, e.g. 0/4"))?;
    let (i, n): (usize, usize) = (
        i.trim()
            .parse()
            .with_context(|| format!("--shard {s:?}: i"))?,
        n.trim()
            .parse()
            .with_context(|| format!("--shard {s:?}: N"))?,
    );
    if n == 0 || i >= n {
        bail!("--shard {s:?}: need 0 <= i < N");
    }
    Ok((i, n))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_bad_shard_is_refused_naming_it() {
        assert_eq!(parse_shard("1/3").unwrap(), (1, 3));
        for s in ["3/3", "x", "1/0", "a/b"] {
            assert!(parse_shard(s).unwrap_err().to_string().contains(s));
        }
    }
}
