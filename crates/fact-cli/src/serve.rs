//! `fact serve` (an openpi-compatible websocket policy server), `fact run` (one simulated
//! episode driven by a remote or in-process policy, synchronously or through the real-time
//! runner) and `fact bench serve` (request-to-reply latency over loopback).

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::Args;
use fact_core::{Actor, ForceWindow, HISTORY_LEN, Image, Observation, TaskId};
use fact_eval::run_episode_traced;
use fact_nn::DeviceKind;
use fact_policy::pi::PiPolicy;
use fact_policy::{NormStats, Policy, PolicyConfig, PolicyModel, load_policy};
use fact_serve::runner::{self, Cameras, ForceSensor, Outcome, Robot, RunnerConfig, Spread};
use fact_serve::{Client, ObservationKeys, ServeConfig, ServeError, ServedPolicy, Server};
use fact_sim::{Env, EnvConfig, SimError, Status};

/// `fact serve` settings.
#[derive(Debug, Args)]
pub struct ServeArgs {
    /// Policy checkpoint: fact's `checkpoint.safetensors`, or a pi0.5 / pi0 checkpoint folder
    /// (LeRobot's layout, e.g. `lerobot/pi05_base` downloaded, or the `policy/` folder of
    /// `fact train --init <folder>`).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Interface to listen on.
    #[arg(long, default_value = "0.0.0.0")]
    pub host: String,
    /// Port (openpi's default 8000; 0 picks a free one).
    #[arg(long, default_value_t = 8000)]
    pub port: u16,
    /// Require `Authorization: Api-Key <KEY>` on connect.
    #[arg(long)]
    pub api_key: Option<String>,
    /// Image keys in the model's camera order (repeat or comma-separate); default
    /// `observation/image,observation/wrist_image`, for a pi0.5 / pi0 folder its camera
    /// features' names.
    #[arg(long, value_delimiter = ',')]
    pub image_key: Vec<String>,
    /// State key.
    #[arg(long, default_value = "observation/state")]
    pub state_key: String,
    /// Current F/T window key.
    #[arg(long, default_value = "observation/wrench")]
    pub wrench_key: String,
    /// Full F/T history key.
    #[arg(long, default_value = "observation/wrench_history")]
    pub history_key: String,
    /// Prompt key.
    #[arg(long, default_value = "prompt")]
    pub prompt_key: String,
    /// Prompt of requests that bring none.
    #[arg(long)]
    pub prompt: Option<String>,
    /// Largest request (MiB).
    #[arg(long, default_value_t = 16)]
    pub max_message_mib: usize,
    /// Most clients at once.
    #[arg(long, default_value_t = 32)]
    pub max_clients: usize,
    /// Seconds a client may send nothing (not even a pong to the server's pings) before it is
    /// closed and its slot freed.
    #[arg(long, default_value_t = 60.0)]
    pub idle_timeout: f64,
    /// Most connections in their HTTP handshake at once.
    #[arg(long, default_value_t = 64)]
    pub max_handshakes: usize,
    /// Seed of the sampler noise of requests without `noise_seed`.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[command(flatten)]
    pub device: crate::args::DeviceArgs,
}

fn load(checkpoint: &std::path::Path, device: DeviceKind) -> Result<Policy> {
    let device = fact_nn::device(device, false);
    load_policy(checkpoint, &device).with_context(|| format!("loading {}", checkpoint.display()))
}

/// `fact serve`.
pub fn serve(a: ServeArgs) -> Result<ExitCode> {
    // A pi0.5 / pi0 checkpoint folder (LeRobot's, or one fact post-trained), or fact's own file.
    let pi = fact_policy::pi::is_pi_checkpoint(&a.checkpoint);
    let (policy, cameras): (Box<dyn ServedPolicy>, Option<Vec<String>>) = if pi {
        let device = fact_nn::device(a.device.device, false);
        let p = PiPolicy::load(&a.checkpoint, &device)
            .with_context(|| format!("loading {}", a.checkpoint.display()))?;
        let cameras = p.meta().cameras.clone();
        (Box::new(p), Some(cameras))
    } else {
        (Box::new(load(&a.checkpoint, a.device.device)?), None)
    };
    let spec = policy.spec();
    let mut keys = ObservationKeys {
        state: a.state_key,
        wrench: a.wrench_key,
        history: a.history_key,
        prompt: a.prompt_key,
        ..Default::default()
    };
    if !a.image_key.is_empty() {
        keys.images = a.image_key;
    } else if let Some(cameras) = cameras {
        // A LeRobot checkpoint's cameras by their feature names (`observation.images.base_0_rgb`).
        keys.images = cameras;
    }
    let config = ServeConfig {
        keys,
        api_key: a.api_key,
        max_message_bytes: a.max_message_mib << 20,
        max_clients: a.max_clients,
        seed: a.seed,
        prompt: a.prompt,
        idle_timeout: {
            if !(a.idle_timeout.is_finite() && a.idle_timeout > 0.0) {
                anyhow::bail!(
                    "--idle-timeout must be a positive number of seconds, got {}",
                    a.idle_timeout
                );
            }
            std::time::Duration::from_secs_f64(a.idle_timeout)
        },
        max_handshakes: a.max_handshakes.max(1),
        action_frame: fact_bench::eval::action_frame_of(&a.checkpoint)?,
        ..ServeConfig::default()
    };
    let addr = format!("{}:{}", a.host, a.port);
    let server = Server::bind(&addr, policy, config.clone())?;
    eprintln!(
        "serving {} ({} force, horizon {}, {} actions) on ws://{} (health: http://{}/healthz){}",
        a.checkpoint.display(),
        spec.force,
        spec.horizon,
        spec.action_dim,
        server.local_addr(),
        server.local_addr(),
        if config.api_key.is_some() {
            ", API key required"
        } else {
            ""
        }
    );
    eprintln!(
        "observation keys: images {:?}, state {:?}, wrench {:?} (or the windows since the last \
         request), history {:?}, prompt {:?}, reset {:?}, noise_seed {:?}",
        config.keys.images,
        config.keys.state,
        config.keys.wrench,
        config.keys.history,
        config.keys.prompt,
        config.keys.reset,
        config.keys.noise_seed
    );
    server.serve();
    Ok(ExitCode::SUCCESS)
}

/// `fact run` settings.
#[derive(Debug, Args)]
pub struct RunArgs {
    /// Policy server (`ws://HOST:PORT`), as a robot would use it.
    #[arg(long, conflicts_with = "checkpoint")]
    pub server: Option<String>,
    /// Or an in-process policy checkpoint.
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// API key for the server.
    #[arg(long)]
    pub api_key: Option<String>,
    /// The episode.
    #[command(flatten)]
    pub episode: crate::eval::EpisodeArgs,
    /// Image size; default: the policy's (from the checkpoint or the server's metadata).
    #[arg(long)]
    pub image_size: Option<usize>,
    /// Drive the episode with the real-time two-rate runner (the policy on its own thread,
    /// the 1 kHz loop paced by the wall clock, watchdog and limits) instead of step by step.
    #[arg(long)]
    pub realtime: bool,
    #[command(flatten)]
    pub device: crate::args::DeviceArgs,
    /// Runner: seconds without a fresh chunk before holding the pose.
    #[arg(long, default_value_t = 0.5)]
    pub watchdog: f64,
    /// Runner: chunks older than this on arrival (s) are dropped.
    #[arg(long, default_value_t = 0.3)]
    pub max_chunk_age: f64,
    /// Runner: largest displacement per action (m).
    #[arg(long, default_value_t = 0.02)]
    pub max_step: f64,
    /// Runner: largest rotation per action (rad).
    #[arg(long, default_value_t = 0.1)]
    pub max_rotation: f64,
    /// Runner: force (N) that stops motion.
    #[arg(long, default_value_t = 60.0)]
    pub force_limit: f64,
    /// Write a step-by-step CSV of the episode here: each action, the TCP's and the
    /// reference's height, the push force and its fall within the window, and the ground truth
    /// (contact force, progress). Step-by-step mode only.
    #[arg(long, conflicts_with = "realtime")]
    pub trace: Option<PathBuf>,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

/// `fact run`.
pub fn run(a: RunArgs) -> Result<ExitCode> {
    let task: TaskId = a.episode.task.parse()?;
    let workspace = a.episode.workspace()?;
    let (actor, image_size, env_base): (Box<dyn Actor + Send>, usize, EnvConfig) =
        match (&a.server, &a.checkpoint) {
            (Some(url), None) => {
                let client = Client::connect(url, a.api_key.as_deref())?;
                let (size, frame) = match client.metadata() {
                    rmpv::Value::Map(m) => (
                        fact_serve::wire::get(m, "image_size")
                            .and_then(rmpv::Value::as_u64)
                            .unwrap_or(64) as usize,
                        fact_serve::wire::get(m, "action_frame").and_then(rmpv::Value::as_str),
                    ),
                    _ => (64, None),
                };
                // A server that does not say (openpi's) is taken to mean the measured frame.
                let action_frame = match frame {
                    Some(f) => f
                        .parse()
                        .with_context(|| format!("{url}: the metadata's action_frame"))?,
                    None => fact_sim::ActionFrame::Measured,
                };
                let env = EnvConfig {
                    control: fact_sim::ControlConfig {
                        action_frame,
                        ..Default::default()
                    },
                    ..Default::default()
                };
                (Box::new(client), size, env)
            }
            (None, Some(ck)) => {
                let env = fact_bench::eval::env_for(ck, a.episode.timeout, workspace)?;
                let actor = fact_bench::eval::policy_actor(ck, a.device.device)?;
                (actor, env.image_size, env)
            }
            _ => bail!("give --server ws://HOST:PORT or --checkpoint FILE"),
        };
    let mut env_cfg = EnvConfig {
        image_size: a.image_size.unwrap_or(image_size),
        timeout: a.episode.timeout,
        ..env_base
    };
    if let Some(w) = workspace {
        env_cfg.workspace = w;
    }
    let mut env = Env::new(task, env_cfg)?;
    if a.realtime {
        let cfg = RunnerConfig {
            execute: a.episode.execute,
            watchdog: a.watchdog,
            max_chunk_age: a.max_chunk_age,
            max_step: a.max_step,
            max_rotation: a.max_rotation,
            force_limit: a.force_limit,
            duration: a.episode.timeout,
            seed: a.episode.seed,
            instruction: task.instruction().to_string(),
            ..Default::default()
        };
        env.reset(a.episode.seed)?;
        let mut rig = SimRig { env: &mut env };
        let report = runner::run(&mut rig, actor, &cfg)?;
        if a.json {
            println!("{}", serde_json::to_string_pretty(&report)?);
        } else {
            print_report(task, a.episode.seed, &report);
        }
        return Ok(ExitCode::SUCCESS);
    }
    let mut actor = actor;
    let mut rows = Vec::new();
    let record = run_episode_traced(
        &mut env,
        &mut actor,
        0,
        a.episode.seed,
        a.episode.execute,
        a.trace.as_ref().map(|_| &mut rows),
    )?;
    if let Some(path) = &a.trace {
        let mut text = String::from(fact_eval::STEP_CSV_HEADER);
        text.push('\n');
        for r in &rows {
            text.push_str(&r.csv());
            text.push('\n');
        }
        fact_core::atomic_write(path, text.as_bytes())
            .with_context(|| format!("writing the trace {}", path.display()))?;
    }
    if a.json {
        println!("{}", serde_json::to_string(&record)?);
    } else {
        println!(
            "{task} seed {}: {} after {:.1} s, {} policy calls, peak sustained force {:.1} N",
            a.episode.seed,
            if record.success {
                "success".to_string()
            } else {
                format!("failed ({})", record.failure.as_deref().unwrap_or("?"))
            },
            record.duration,
            record.calls,
            record.peak_force
        );
    }
    Ok(ExitCode::SUCCESS)
}

fn print_report(task: TaskId, seed: u64, r: &runner::RunReport) {
    let outcome = match &r.outcome {
        Some(o) if o.success => "success".to_string(),
        Some(o) => format!("failed ({})", o.failure.as_deref().unwrap_or("?")),
        None => "undecided".to_string(),
    };
    println!(
        "{task} seed {seed} (real time): {outcome}; stopped by {}{} after {:.1} s",
        r.stopped,
        r.detail
            .as_deref()
            .map(|d| format!(" ({d})"))
            .unwrap_or_default(),
        r.seconds
    );
    println!(
        "  control loop: {} ticks, jitter p50 {:.0} us, p99 {:.0} us, max {:.0} us; work per tick p50 {:.0} us, p99 {:.0} us",
        r.ticks, r.jitter_us.p50, r.jitter_us.p99, r.jitter_us.max, r.tick_us.p50, r.tick_us.p99
    );
    println!(
        "  policy: {} requests, latency p50 {:.1} ms, p99 {:.1} ms; chunks used {}, stale {}, refused {}; chunk age at use p50 {:.0} ms, max {:.0} ms",
        r.requests,
        r.infer_ms.p50,
        r.infer_ms.p99,
        r.chunks_used,
        r.chunks_stale,
        r.chunks_refused,
        r.chunk_age_ms.p50,
        r.chunk_age_ms.max
    );
    println!(
        "  safety: {} actions, {} displacement and {} rotation clamps, {} watchdog holds, peak force {:.1} N",
        r.actions, r.clamped_steps, r.clamped_rotations, r.watchdog_holds, r.peak_force
    );
}

/// The simulator as robot, F/T sensor and cameras of the real-time runner.
pub struct SimRig<'a> {
    /// A reset environment.
    pub env: &'a mut Env,
}

fn hw(e: SimError) -> ServeError {
    ServeError::Hardware(e.to_string())
}

impl Robot for SimRig<'_> {
    fn tick(&mut self) -> Result<Option<Outcome>, ServeError> {
        match self.env.tick() {
            Ok(Status::Running) => Ok(None),
            Ok(Status::Success) => Ok(Some(Outcome {
                success: true,
                failure: None,
            })),
            Ok(Status::Failed(m)) => Ok(Some(Outcome {
                success: false,
                failure: Some(m.name().to_string()),
            })),
            Err(SimError::Unstable { .. }) => Ok(Some(Outcome {
                success: false,
                failure: Some("unstable".into()),
            })),
            Err(e) => Err(hw(e)),
        }
    }

    fn command(&mut self, action: &[f32], duration: f64) -> Result<(), ServeError> {
        self.env.command(action, duration).map_err(hw)
    }

    fn hold(&mut self) -> Result<(), ServeError> {
        self.env.hold().map_err(hw)
    }

    fn state(&mut self) -> Result<Vec<f32>, ServeError> {
        self.env
            .observation()
            .map(|o| o.state.clone())
            .ok_or_else(|| ServeError::Hardware("no episode".into()))
    }
}

impl ForceSensor for SimRig<'_> {
    fn latest(&mut self) -> Result<[f32; 6], ServeError> {
        self.env
            .latest_wrench()
            .ok_or_else(|| ServeError::Hardware("no episode".into()))
    }

    fn window(&mut self) -> Result<ForceWindow, ServeError> {
        self.env
            .window()
            .ok_or_else(|| ServeError::Hardware("no episode".into()))
    }
}

impl Cameras for SimRig<'_> {
    /// Renders a frame (the state read next is the frame's).
    fn capture(&mut self) -> Result<Vec<Image>, ServeError> {
        self.env.capture().map(|o| o.images).map_err(hw)
    }
}

/// `fact bench serve` settings.
#[derive(Debug, Args)]
pub struct BenchServeArgs {
    /// A checkpoint to serve (default: a randomly initialised policy of --preset and --force).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Policy preset without a checkpoint.
    #[arg(long, default_value = "small")]
    pub preset: String,
    /// Force method without a checkpoint.
    #[arg(long, default_value = "fact")]
    pub force: String,
    /// Timed requests per client.
    #[arg(long, default_value_t = 100)]
    pub requests: usize,
    /// Concurrent clients to measure (comma-separated).
    #[arg(long, value_delimiter = ',', default_value = "1,8")]
    pub clients: Vec<usize>,
    /// Camera image size sent (pixels).
    #[arg(long, default_value_t = 224)]
    pub image: usize,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub device: crate::args::DeviceArgs,
}

/// `fact bench serve`: request-to-reply latency over loopback against the model's own
/// sampling time (one thread each, as a robot's single client sees it).
pub fn bench_serve(a: BenchServeArgs) -> Result<ExitCode> {
    if a.requests == 0 || a.clients.contains(&0) {
        bail!("--requests and --clients must be at least 1");
    }
    let policy = match &a.checkpoint {
        Some(c) => load(c, a.device.device)?,
        None => {
            let device = fact_nn::device(a.device.device, false);
            let c = PolicyConfig::preset(&a.preset)?.with_force(a.force.parse()?, false);
            Policy::new(
                PolicyModel::new(&c, 0, &device),
                NormStats::identity(c.state_dim, c.action_dim),
                device,
            )
        }
    };
    let c = policy.config().clone();
    // A rollout-like stream: one new window per request, as a 15 Hz client sends.
    let stream: Vec<Observation> = {
        let mut o = Observation {
            images: vec![Image::black(a.image, a.image); c.vision.cameras],
            state: vec![0.1; c.state_dim],
            wrench: ForceWindow::zeros(),
            history: vec![ForceWindow::zeros(); HISTORY_LEN],
            instruction: "insert the plug".into(),
        };
        let total = a.requests + 5;
        (0..total)
            .map(|i| {
                if i > 0 {
                    o.push_window(ForceWindow(vec![-0.01 * i as f32; ForceWindow::LEN]));
                }
                o.clone()
            })
            .collect()
    };
    // The model alone.
    let mut model_ms = Vec::new();
    policy.reset();
    for (i, o) in stream.iter().enumerate() {
        let t = Instant::now();
        policy.predict(o, i as u64)?;
        if i >= 5 {
            model_ms.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    let model = Spread::of(&mut model_ms);
    let (model_p50, model_p99) = (model.p50, model.p99);
    let server = Server::bind("127.0.0.1:0", policy, ServeConfig::default())?.spawn();
    let mut rows = Vec::new();
    for &n in &a.clients {
        let handles: Vec<_> = (0..n)
            .map(|_| {
                let url = server.url();
                let stream = stream.clone();
                std::thread::spawn(move || -> Result<Vec<(f64, f64)>, ServeError> {
                    let mut client = Client::connect(&url, None)?;
                    let mut ms = Vec::new();
                    for (i, o) in stream.iter().enumerate() {
                        let t = Instant::now();
                        client.infer(o, Some(i as u64))?;
                        let rtt = t.elapsed().as_secs_f64() * 1e3;
                        let model = client.last_timing().map_or(0.0, |t| t.policy_infer_ms);
                        if i >= 5 {
                            ms.push((rtt, rtt - model));
                        }
                    }
                    client.close();
                    Ok(ms)
                })
            })
            .collect();
        let mut all = Vec::new();
        for h in handles {
            let ms = h
                .join()
                .map_err(|_| anyhow::anyhow!("a client thread panicked"))??;
            all.extend(ms);
        }
        let (mut rtt, mut over): (Vec<f64>, Vec<f64>) = all.into_iter().unzip();
        let (rtt, over) = (Spread::of(&mut rtt), Spread::of(&mut over));
        rows.push(serde_json::json!({
            "clients": n,
            "requests": rtt.n,
            "p50_ms": rtt.p50,
            "p99_ms": rtt.p99,
            "overhead_p50_ms": over.p50,
            "overhead_p99_ms": over.p99,
        }));
    }
    let out = serde_json::json!({
        "force": c.force.label(),
        "horizon": c.horizon,
        "image": a.image,
        "cores": std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
        "model_p50_ms": model_p50,
        "model_p99_ms": model_p99,
        "rows": rows,
    });
    if a.json {
        println!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(ExitCode::SUCCESS);
    }
    println!(
        "policy {} force, horizon {}, {}x{} images, {} cores",
        c.force.label(),
        c.horizon,
        a.image,
        a.image,
        out["cores"]
    );
    println!("model alone (in-process): p50 {model_p50:.2} ms, p99 {model_p99:.2} ms");
    println!(
        "{:>8} {:>9} {:>10} {:>10} {:>20} {:>20}",
        "clients", "requests", "p50 ms", "p99 ms", "over model p50 ms", "over model p99 ms"
    );
    for r in &rows {
        println!(
            "{:>8} {:>9} {:>10.2} {:>10.2} {:>20.2} {:>20.2}",
            r["clients"].as_u64().unwrap_or(0),
            r["requests"].as_u64().unwrap_or(0),
            r["p50_ms"].as_f64().unwrap_or(f64::NAN),
            r["p99_ms"].as_f64().unwrap_or(f64::NAN),
            r["overhead_p50_ms"].as_f64().unwrap_or(f64::NAN),
            r["overhead_p99_ms"].as_f64().unwrap_or(f64::NAN)
        );
    }
    println!(
        "(\"over model\": each request's round trip minus the sampling time the server measured \
         for it; target under 2 ms at p50 with one client)"
    );
    Ok(ExitCode::SUCCESS)
}
