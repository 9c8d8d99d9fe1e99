//! `fact bench policy`: sampling latency and training throughput per force method, printed.

use std::process::ExitCode;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Subcommand;
use fact_core::{ForceWindow, SampleSource, WINDOW_LEN, WRENCH_DIM};
use fact_nn::DeviceKind;
use fact_policy::flow::{draw_noise, sample, sample_uncached};
use fact_policy::{
    InferenceWeights, NormStats, PolicyConfig, PolicyInput, PolicyModel, SamplingCost,
    prepare_input,
};
use fact_train::{SourceConfig, SyntheticConfig, SyntheticSource, TrainConfig, Trainer};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// `fact bench policy`.
#[derive(Debug, clap::Args)]
pub struct BenchPolicyArgs {
    /// Policy preset.
    #[arg(long, default_value = "small")]
    preset: String,
    /// Override the preset's depth (backbone and expert layers). Every layer costs the plain
    /// and the force-conditioned policy alike, so `--preset pi05_base --layers 4` times
    /// openpi's widths and token counts on a CPU at a fraction of the memory and time (at one
    /// layer the backbone only gives keys and values, which overstates the force methods' share).
    #[arg(long)]
    layers: Option<usize>,
    /// Override the preset's image side (pixels).
    #[arg(long)]
    image_size: Option<usize>,
    /// Image encoder after the CNN: grid or keypoints.
    #[arg(long)]
    encoder: Option<fact_policy::ImageEncoder>,
    /// Add x, y coordinate channels to the images (CoordConv).
    #[arg(long)]
    coords: bool,
    /// Force methods to time (comma-separated; see `fact model info --help`).
    #[arg(long, default_value = "none,fact,tavla,forcevla")]
    methods: String,
    /// Raw extra suffix tokens for the plain-policy row (FACT's 30 history tokens); 0 skips it.
    #[arg(long, default_value_t = 30)]
    extra_tokens: usize,
    /// Timed sampling calls per method.
    #[arg(long, default_value_t = 200)]
    iters: usize,
    /// Timed calls of the sampler without the KV cache (default: iters / 20, at least 5;
    /// 0 skips them).
    #[arg(long)]
    uncached_iters: Option<usize>,
    /// Timed training steps per method (0 skips training).
    #[arg(long, default_value_t = 5)]
    train_steps: u64,
    /// Training batch size.
    #[arg(long, default_value_t = 32)]
    batch: usize,
    /// Data-parallel training workers (the batch split into this many shards, each on its
    /// own thread; the trainer's default is 2).
    #[arg(long)]
    workers: Option<usize>,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

/// Benchmarks.
#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Action-chunk sampling latency (one thread) and training throughput (all threads) of
    /// each force method, and of the plain policy with raw extra suffix tokens.
    Policy(BenchPolicyArgs),
    /// Simulator speed: real-time factor without and with cameras, and the time to collect
    /// demonstrations, per task.
    Sim(crate::sim::BenchSimArgs),
    /// Whether each task needs force: the force demonstrator against the best of each family
    /// of agents that never read the F/T sensor, tuned over parameter sweeps; table and plot.
    Necessity(crate::necessity::NecessityArgs),
    /// Policy server latency over loopback, request to reply, p50 and p99 with 1 and with 8
    /// concurrent clients, against the model's own sampling time.
    Serve(crate::serve::BenchServeArgs),
    /// A video dataset against the same dataset stored as PNG: frames decoded per second when
    /// it opens, and training samples per second from each once open.
    Data(BenchDataArgs),
    /// The real pi0 / pi0.5 (PaliGemma + Gemma expert) at `lerobot/pi05_base`'s shapes with
    /// random weights: build time, sampling time per action chunk and peak memory.
    Pi(BenchPiArgs),
}

/// `fact bench pi` settings.
#[derive(Debug, clap::Args)]
pub struct BenchPiArgs {
    /// pi05 or pi0.
    #[arg(long, default_value = "pi05")]
    variant: String,
    /// Gemma layers of both towers (the real models: 18).
    #[arg(long, default_value_t = 18)]
    layers: usize,
    /// SigLIP layers (So400m: 27).
    #[arg(long, default_value_t = 27)]
    vision_layers: usize,
    /// Vocabulary (PaliGemma's: 257,152; the embedding is 1 GB of it in f32).
    #[arg(long, default_value_t = 257_152)]
    vocab: usize,
    /// Cameras (pi0.5's base has three image slots).
    #[arg(long, default_value_t = 3)]
    cameras: usize,
    /// Prompt positions (LeRobot pads pi0.5's prompt to 200), of which `--prompt-real` real.
    #[arg(long, default_value_t = 200)]
    prompt: usize,
    /// Real prompt tokens.
    #[arg(long, default_value_t = 48)]
    prompt_real: usize,
    /// Action chunks sampled (after one warm-up).
    #[arg(long, default_value_t = 3)]
    chunks: usize,
    /// Write the random model to this folder as a LeRobot checkpoint (`model.safetensors` in
    /// LeRobot's names, f32, and a `config.json`) and stop: what `--load` reads back (13.4 GB
    /// at the real shapes).
    #[arg(long, conflicts_with = "load")]
    save: Option<std::path::PathBuf>,
    /// Load the model from this checkpoint folder (as `fact train --init` and `fact serve`
    /// do) instead of building it: the load time, then sampling and the peak memory with
    /// the loader's included. The other size options are then the folder's.
    #[arg(long)]
    load: Option<std::path::PathBuf>,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

/// The process's peak resident memory (Linux `VmHWM`), in bytes; None elsewhere.
fn peak_rss() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// The backend's f32 matrix-product rate on this machine, GFLOP/s: the best of three
/// `(968 x 2048) (2048 x 32768)` products on all threads (Gemma 2B's gate and up projections,
/// fused as fact runs them, over pi0.5's 968-token prefix), what a model's rate is a fraction
/// of.
fn matmul_peak(dev: &fact_nn::Device) -> f64 {
    let (m, k, n) = (968, 2048, 32_768);
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let mut draw = |r: usize, c: usize| {
        let v: Vec<f32> = (0..r * c).map(|_| rng.random_range(-1.0..1.0)).collect();
        burn::tensor::Tensor::<2>::from_data(burn::tensor::TensorData::new(v, [r, c]), dev)
    };
    let x: burn::tensor::Tensor<3> = draw(m, k).reshape([1, m, k]);
    let w = draw(k, n);
    let mut best = f64::INFINITY;
    for _ in 0..3 {
        let t = Instant::now();
        // The product the model's projections run (`linear`), summed so that reading the
        // result back costs one value, not 8 M.
        let z = fact_nn::to_vec(burn::tensor::module::linear(x.clone(), w.clone(), None).sum());
        std::hint::black_box(z);
        best = best.min(t.elapsed().as_secs_f64());
    }
    2.0 * (m * k * n) as f64 / best / 1e9
}

fn bench_pi(a: &BenchPiArgs) -> Result<ExitCode> {
    use burn::module::Module;
    use fact_policy::pi::{PiConfig, PiInput, PiModel, PiVariant};
    let variant = match a.variant.as_str() {
        "pi05" => PiVariant::Pi05,
        "pi0" => PiVariant::Pi0,
        other => anyhow::bail!("--variant {other:?}: use pi05 or pi0"),
    };
    anyhow::ensure!(
        a.layers > 0 && a.vision_layers > 0 && a.vocab > 1 && a.cameras > 0 && a.chunks > 0,
        "--layers, --vision-layers, --cameras and --chunks must be at least 1, --vocab at least 2"
    );
    anyhow::ensure!(
        a.prompt_real <= a.prompt,
        "--prompt-real {} is more than --prompt {}",
        a.prompt_real,
        a.prompt
    );
    let mut c = PiConfig::base(variant);
    c.attention.layers = a.layers;
    c.vision.layers = a.vision_layers;
    c.vocab = a.vocab;
    let dev = fact_nn::device(DeviceKind::Flex, false);
    let t0 = Instant::now();
    let model = match &a.load {
        Some(dir) => {
            let ck = fact_policy::pi::load_pi(dir, &dev)
                .with_context(|| format!("loading {}", dir.display()))?;
            c = ck.config;
            ck.model
        }
        None => PiModel::random(&c, 0, &dev),
    };
    let params = model.num_params();
    let build_s = t0.elapsed().as_secs_f64();
    if let Some(dir) = &a.save {
        let t = Instant::now();
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let weights = dir.join("model.safetensors");
        fact_policy::pi::save_pi_weights(&weights, None, &c, &model)?;
        let config = serde_json::json!({"type": variant.name(), "chunk_size": c.chunk,
            "num_inference_steps": c.steps, "min_period": c.periods.0, "max_period": c.periods.1});
        fact_core::atomic_write(
            &dir.join("config.json"),
            serde_json::to_string_pretty(&config)?.as_bytes(),
        )
        .with_context(|| format!("writing {}", dir.display()))?;
        let bytes = std::fs::metadata(&weights).map(|m| m.len()).unwrap_or(0);
        println!(
            "built {} parameters in {build_s:.1} s; wrote {} ({:.2} GB) in {:.1} s; peak resident memory {}",
            crate::commands::group_digits(params),
            weights.display(),
            bytes as f64 / 1e9,
            t.elapsed().as_secs_f64(),
            peak_rss().map_or("not known".into(), |b| format!("{:.2} GB", b as f64 / 1e9))
        );
        return Ok(ExitCode::SUCCESS);
    }
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let s = c.vision.image;
    let images = (0..a.cameras)
        .map(|_| {
            let v: Vec<f32> = (0..3 * s * s)
                .map(|_| rng.random_range(-1.0..1.0))
                .collect();
            burn::tensor::Tensor::from_data(burn::tensor::TensorData::new(v, [1, 3, s, s]), &dev)
        })
        .collect();
    let input = PiInput {
        images,
        image_masks: vec![vec![true]; a.cameras],
        tokens: (0..a.prompt)
            .map(|i| {
                if i < a.prompt_real {
                    rng.random_range(0..c.vocab as i64)
                } else {
                    0
                }
            })
            .collect(),
        token_mask: (0..a.prompt).map(|i| i < a.prompt_real).collect(),
        state: c.state_dim.map(|d| {
            burn::tensor::Tensor::from_data(
                burn::tensor::TensorData::new(vec![0.1f32; d], [1, d]),
                &dev,
            )
        }),
        force: None,
    };
    let noise = || {
        let v: Vec<f32> = (0..c.chunk * c.action_dim)
            .map(|i| ((i % 7) as f32 - 3.0) / 3.0)
            .collect();
        burn::tensor::Tensor::from_data(
            burn::tensor::TensorData::new(v, [1, c.chunk, c.action_dim]),
            &dev,
        )
    };
    let bar = indicatif::ProgressBar::new(a.chunks as u64 + 1);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{msg} {bar:30} {pos}/{len} chunks, {elapsed}")
            .expect("template"),
    );
    bar.set_message("sampling (first: warm-up)");
    let mut times = Vec::with_capacity(a.chunks);
    let mut finite = true;
    for i in 0..=a.chunks {
        let t = Instant::now();
        let out = fact_nn::to_vec(model.sample(&c, &input, noise())?);
        finite &= out.iter().all(|x| x.is_finite());
        if i > 0 {
            times.push(t.elapsed().as_secs_f64());
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    anyhow::ensure!(finite, "the sampled actions are not finite");
    times.sort_by(f64::total_cmp);
    let p50 = times[times.len() / 2];
    let prefix = a.cameras * c.vision.tokens() + a.prompt;
    let macs = c.sampling_macs(a.cameras, a.prompt);
    let gflops = 2.0 * macs as f64 / p50 / 1e9;
    let peak_gflops = matmul_peak(&dev);
    let peak = peak_rss();
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    if a.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::json!({
                "variant": variant.name(),
                "params": params,
                "layers": a.layers,
                "vision_layers": a.vision_layers,
                "vocab": a.vocab,
                "cameras": a.cameras,
                "prefix_tokens": prefix,
                "build_s": build_s,
                "loaded": a.load.as_ref().map(|d| d.display().to_string()),
                "chunk_s_p50": p50,
                "sampling_gmac": macs as f64 / 1e9,
                "gflops": gflops,
                "matmul_peak_gflops": peak_gflops,
                "chunk_s": times,
                "peak_rss_bytes": peak,
                "threads": threads,
            }))?
        );
    } else {
        println!(
            "{} at {} layers (SigLIP {}), {} parameters in f32, {} cameras + {} prompt positions = {} prefix tokens, {} Euler steps of {} actions",
            variant.name(),
            a.layers,
            a.vision_layers,
            crate::commands::group_digits(params),
            a.cameras,
            a.prompt,
            prefix,
            c.steps,
            c.chunk
        );
        match &a.load {
            Some(dir) => println!("loaded from {} in {build_s:.1} s", dir.display()),
            None => println!("built with random weights in {build_s:.1} s"),
        }
        println!(
            "sampling one chunk: p50 {p50:.2} s over {} chunks ({threads} threads): {:.0} GMAC (matrix products and attention), {gflops:.0} GFLOP/s",
            times.len(),
            macs as f64 / 1e9
        );
        println!(
            "this backend's f32 matrix product (968 x 2048 by 2048 x 32768) here: {peak_gflops:.0} GFLOP/s; sampling runs at {:.0} % of it",
            100.0 * gflops / peak_gflops
        );
        match peak {
            Some(b) => println!("peak resident memory {:.2} GB", b as f64 / 1e9),
            None => println!("peak resident memory: not known on this system"),
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// `fact bench data` settings.
#[derive(Debug, clap::Args)]
pub struct BenchDataArgs {
    /// A LeRobot v3.0 dataset with cameras stored as video.
    #[arg(long)]
    dataset: std::path::PathBuf,
    /// A training config whose source's `features` say which keys to read (default fact's
    /// own names).
    #[arg(long)]
    config: Option<std::path::PathBuf>,
    /// Training samples read from each (one thread).
    #[arg(long, default_value_t = 2000)]
    samples: usize,
    /// Actions per sample (the policy's horizon).
    #[arg(long, default_value_t = 16)]
    horizon: usize,
    /// The policy's image side that video frames are kept at (default: the config's policy,
    /// else the small preset's 64).
    #[arg(long)]
    image_size: Option<usize>,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

fn bench_data(a: &BenchDataArgs) -> Result<ExitCode> {
    use anyhow::bail;
    if a.samples == 0 || a.horizon == 0 {
        bail!("--samples and --horizon must be at least 1");
    }
    let (features, size) = match &a.config {
        Some(c) => {
            let cfg = fact_train::TrainConfig::from_file(c)?;
            let size = cfg.policy_config()?.vision.image_size;
            match cfg.source {
                fact_train::SourceConfig::Lerobot { features, .. } => (features, size),
                fact_train::SourceConfig::Synthetic(_) => {
                    bail!(
                        "{}: its source is synthetic, not a LeRobot dataset",
                        c.display()
                    )
                }
            }
        }
        None => (Default::default(), 64),
    };
    let size = a.image_size.unwrap_or(size);
    let scratch = std::env::temp_dir().join(format!("fact-bench-data-{}", std::process::id()));
    let r =
        fact_bench::data::bench_data(&a.dataset, &features, &scratch, size, a.samples, a.horizon);
    if r.is_err() && scratch.exists() {
        let _ = std::fs::remove_dir_all(&scratch);
    }
    let r = r?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&r)?);
        return Ok(ExitCode::SUCCESS);
    }
    println!(
        "{}: {} frames, {} video cameras",
        a.dataset.display(),
        r.frames,
        r.video_cameras
    );
    println!(
        "  open, video: {:.2} s ({:.0} frames decoded per second, {} threads; kept at {} x {})",
        r.video_open_s,
        r.decoded_per_s,
        std::thread::available_parallelism().map_or(1, |n| n.get()),
        r.image_size,
        r.image_size
    );
    println!(
        "  open, PNG:   {:.2} s (kept at {} x {} as well)",
        r.png_open_s, r.image_size, r.image_size
    );
    println!(
        "  training samples per second, one thread, {} samples, median of {} interleaved rounds: video {:.0}, PNG {:.0} ({:+.1} %)",
        r.samples,
        fact_bench::data::ROUNDS,
        r.video_samples_per_s,
        r.png_samples_per_s,
        100.0 * (r.video_samples_per_s / r.png_samples_per_s - 1.0)
    );
    Ok(ExitCode::SUCCESS)
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    let i = ((sorted.len() as f64 - 1.0) * q).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

/// p50, p99 and mean in milliseconds of `iters` calls after 5 warm-up calls.
fn time_calls(iters: usize, mut f: impl FnMut()) -> (f64, f64, f64) {
    for _ in 0..5.min(iters) {
        f();
    }
    let mut ms: Vec<f64> = (0..iters.max(1))
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    ms.sort_by(f64::total_cmp);
    let mean = ms.iter().sum::<f64>() / ms.len() as f64;
    (percentile(&ms, 0.5), percentile(&ms, 0.99), mean)
}

/// Dispatch.
pub fn run(cmd: BenchCommand) -> Result<ExitCode> {
    match cmd {
        BenchCommand::Policy(a) => bench_policy(&a),
        BenchCommand::Sim(a) => crate::sim::bench_sim(a),
        BenchCommand::Serve(a) => crate::serve::bench_serve(a),
        BenchCommand::Data(a) => bench_data(&a),
        BenchCommand::Pi(a) => bench_pi(&a),
        BenchCommand::Necessity(a) => crate::necessity::run(a),
    }
}

struct Case {
    label: String,
    config: PolicyConfig,
    /// Raw extra tokens for the plain policy (0 for force methods, which make their own).
    raw_extra: usize,
}

/// Sampling latency in a rollout: the F/T history shifts by one window per call, so the
/// policy's window cache encodes one new window instead of 30. Observation preparation is
/// outside the timed region, as in the other rows.
fn rollout_latency(
    c: &PolicyConfig,
    device: &fact_nn::Device,
    iters: usize,
    noise: &[f32],
) -> Result<(f64, f64)> {
    let policy = fact_policy::Policy::new(
        PolicyModel::new(c, 0, device),
        NormStats::identity(c.state_dim, c.action_dim),
        device.clone(),
    );
    let src = SyntheticSource::new(
        SyntheticConfig {
            samples: 4,
            seed: 0,
        },
        c,
    );
    let mut obs = src.get(0)?.observation;
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut ms = Vec::with_capacity(iters);
    for i in 0..iters + 5 {
        obs.push_window(ForceWindow(
            (0..WINDOW_LEN * WRENCH_DIM)
                .map(|_| rng.random_range(-3.0f32..0.0))
                .collect(),
        ));
        let input = policy.prepare(&[&obs], 0)?;
        let t = Instant::now();
        std::hint::black_box(sample(
            policy.model(),
            policy.inference(),
            &input,
            noise.to_vec(),
            c.sample_steps,
        ));
        if i >= 5 {
            ms.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    ms.sort_by(f64::total_cmp);
    Ok((percentile(&ms, 0.5), percentile(&ms, 0.99)))
}

fn bench_policy(a: &BenchPolicyArgs) -> Result<ExitCode> {
    let (preset, methods) = (a.preset.as_str(), a.methods.as_str());
    let (iters, train_steps, batch, json, extra) =
        (a.iters, a.train_steps, a.batch, a.json, a.extra_tokens);
    let mut base = PolicyConfig::preset(preset)?;
    if let Some(l) = a.layers {
        anyhow::ensure!(l > 0, "--layers: 0 layers, expected at least 1");
        base.attention.layers = l;
    }
    if let Some(s) = a.image_size {
        base.vision.image_size = s;
    }
    if let Some(e) = a.encoder {
        base.vision.encoder = e;
    }
    base.vision.coords |= a.coords;
    base.validate()
        .map_err(|e| anyhow::anyhow!("--image-size / --encoder: {e}"))?;
    let uncached_iters = a.uncached_iters.unwrap_or(iters.div_ceil(20).max(5));
    let plain_macs = SamplingCost::of(&base).total() as f64;
    let mut cases = Vec::new();
    for name in methods.split(',').map(str::trim).filter(|s| !s.is_empty()) {
        cases.push(Case {
            label: name.to_string(),
            config: base.clone().with_force(name.parse()?, false),
            raw_extra: 0,
        });
    }
    if extra > 0 {
        cases.push(Case {
            label: format!("none+{extra}tok"),
            config: base.clone(),
            raw_extra: extra,
        });
    }
    let one = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    let mut rows = Vec::new();
    for kind in DeviceKind::compiled() {
        let device = fact_nn::device(kind, false);
        let mut plain_p50 = None;
        for case in &cases {
            let c = &case.config;
            let model = PolicyModel::new(c, 0, &device);
            let input: PolicyInput = if case.raw_extra > 0 {
                model.fake_input(1, case.raw_extra, &device)
            } else {
                // A synthetic observation in contact, so force encoders run their real path.
                let src = SyntheticSource::new(
                    SyntheticConfig {
                        samples: 4,
                        seed: 0,
                    },
                    c,
                );
                let s = src.get(0)?;
                let norm = NormStats::identity(c.state_dim, c.action_dim);
                prepare_input(c, &norm, &[&s.observation], &[0], &device)?
            };
            let weights = InferenceWeights::new(&model);
            let mut rng = ChaCha8Rng::seed_from_u64(0);
            let noise = draw_noise(&mut rng, 1, c.horizon, c.action_dim);
            let (p50, p99, mean) = one.install(|| {
                time_calls(iters, || {
                    std::hint::black_box(sample(
                        &model,
                        &weights,
                        &input,
                        noise.clone(),
                        c.sample_steps,
                    ));
                })
            });
            let (c50, _, _) = one.install(|| {
                time_calls(iters, || {
                    std::hint::black_box(model.prefix_cache(&weights, &input));
                })
            });
            let (u50, u99) = if uncached_iters > 0 {
                let (u50, u99, _) = one.install(|| {
                    time_calls(uncached_iters, || {
                        std::hint::black_box(sample_uncached(
                            &model,
                            &input,
                            noise.clone(),
                            c.sample_steps,
                        ));
                    })
                });
                (Some(u50), Some(u99))
            } else {
                (None, None)
            };
            if case.label == "none" {
                plain_p50 = Some(p50);
            }
            // What the method adds to a rollout call's arithmetic, counted from the config.
            let counted = SamplingCost::of(c).total() as f64 / plain_macs - 1.0;
            let rollout = case
                .config
                .force
                .method_uses_history()
                .then(|| one.install(|| rollout_latency(c, &device, iters, &noise)));
            let (train_s, samples_s) = if train_steps > 0 && case.raw_extra == 0 {
                let dir = std::env::temp_dir().join(format!("fact-bench-{}", std::process::id()));
                let cfg = TrainConfig {
                    policy: Some(c.clone()),
                    steps: train_steps + 2,
                    batch_size: batch,
                    checkpoint_every: 1_000_000,
                    log_every: 1_000_000,
                    diag_every: 0,
                    stats_samples: 256,
                    source: SourceConfig::Synthetic(SyntheticConfig {
                        samples: 1024,
                        seed: 0,
                    }),
                    workers: a.workers.unwrap_or(TrainConfig::default().workers),
                    ..TrainConfig::default()
                };
                let source = fact_train::build_source(&cfg)?;
                let mut t = Trainer::new(cfg, source, &dir, kind)?;
                t.train_step()?; // warm-up
                t.train_step()?;
                let start = Instant::now();
                for _ in 0..train_steps {
                    t.train_step()?;
                }
                let secs = start.elapsed().as_secs_f64();
                let _ = std::fs::remove_dir_all(&dir);
                (
                    Some(secs / train_steps as f64),
                    Some(batch as f64 * train_steps as f64 / secs),
                )
            } else {
                (None, None)
            };
            rows.push(serde_json::json!({
                "device": kind.name(),
                "preset": preset,
                "layers": c.attention.layers,
                "image_size": c.vision.image_size,
                "vision": c.vision,
                "method": case.label,
                "sample_steps": c.sample_steps,
                "cameras": c.vision.cameras,
                "sample_p50_ms": p50,
                "sample_p99_ms": p99,
                "sample_mean_ms": mean,
                "overhead_vs_plain": plain_p50.map(|b| p50 / b - 1.0),
                "counted_macs_vs_plain": (rollout.is_none() && case.raw_extra == 0).then_some(counted),
                "cache_p50_ms": c50,
                "step_p50_ms": (p50 - c50) / c.sample_steps as f64,
                "uncached_p50_ms": u50,
                "uncached_p99_ms": u99,
                "train_batch": batch,
                "train_step_s": train_s,
                "train_samples_per_s": samples_s,
                "train_workers": a.workers.unwrap_or(TrainConfig::default().workers),
                "threads_train": rayon::current_num_threads(),
            }));
            if let Some(Ok((r50, r99))) = rollout {
                rows.push(serde_json::json!({
                    "device": kind.name(),
                    "preset": preset,
                    "method": format!("{} rollout", case.label),
                    "sample_p50_ms": r50,
                    "sample_p99_ms": r99,
                    "overhead_vs_plain": plain_p50.map(|b| r50 / b - 1.0),
                    "counted_macs_vs_plain": counted,
                }));
            }
        }
    }
    if json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
        return Ok(ExitCode::SUCCESS);
    }
    println!(
        "preset {preset}: {} layers, {} cameras of {} px, image encoder {}{} ({} prefix tokens), {} Euler steps, horizon {}; sampling on 1 thread with the KV cache, training on {} threads at batch {batch}",
        base.attention.layers,
        base.vision.cameras,
        base.vision.image_size,
        base.vision.encoder,
        if base.vision.coords { " + coords" } else { "" },
        base.prefix_len(),
        base.sample_steps,
        base.horizon,
        rayon::current_num_threads()
    );
    println!(
        "MACs +: the multiply-accumulates a method adds to one rollout call, counted from the config (`fact model info --force all`); `fact` times the cold call that encodes all 30 history windows, `fact rollout` the warm one"
    );
    println!(
        "{:<6} {:<16} {:>9} {:>9} {:>9} {:>7} {:>9} {:>11} {:>10} {:>10}",
        "device",
        "method",
        "p50 ms",
        "p99 ms",
        "vs plain",
        "MACs +",
        "cache ms",
        "step ms",
        "no-cache",
        "samples/s"
    );
    for r in &rows {
        let f = |k: &str| r[k].as_f64();
        println!(
            "{:<6} {:<16} {:>9.2} {:>9.2} {:>9} {:>7} {:>9.2} {:>11.3} {:>10} {:>10}",
            r["device"].as_str().unwrap_or(""),
            r["method"].as_str().unwrap_or(""),
            f("sample_p50_ms").unwrap_or(0.0),
            f("sample_p99_ms").unwrap_or(0.0),
            f("overhead_vs_plain").map_or("-".into(), |o| format!("{:+.1}%", o * 100.0)),
            f("counted_macs_vs_plain").map_or("-".into(), |o| format!("{:+.1}%", o * 100.0)),
            f("cache_p50_ms").unwrap_or(0.0),
            f("step_p50_ms").unwrap_or(0.0),
            f("uncached_p50_ms").map_or("-".into(), |v| format!("{v:.2}")),
            f("train_samples_per_s").map_or("-".into(), |v| format!("{v:.1}")),
        );
    }
    Ok(ExitCode::SUCCESS)
}
