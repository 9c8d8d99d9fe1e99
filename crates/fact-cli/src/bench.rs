//! `fact bench policy`: sampling latency and training throughput, printed.

use std::process::ExitCode;
use std::time::Instant;

use anyhow::Result;
use clap::Subcommand;
use fact_nn::DeviceKind;
use fact_policy::flow::{draw_noise, sample, sample_uncached};
use fact_policy::{InferenceWeights, PolicyConfig, PolicyModel};
use fact_train::{SourceConfig, SyntheticConfig, TrainConfig, Trainer};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Benchmarks.
#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Action-chunk sampling latency (one thread) and training throughput (all threads).
    Policy {
        /// Policy preset.
        #[arg(long, default_value = "small")]
        preset: String,
        /// Extra suffix tokens (FACT's 30 force-history tokens).
        #[arg(long, default_value_t = 30)]
        extra_tokens: usize,
        /// Timed sampling calls.
        #[arg(long, default_value_t = 200)]
        iters: usize,
        /// Timed training steps.
        #[arg(long, default_value_t = 10)]
        train_steps: u64,
        /// Training batch size.
        #[arg(long, default_value_t = 32)]
        batch: usize,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    let i = ((sorted.len() as f64 - 1.0) * q).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

/// Dispatch.
pub fn run(cmd: BenchCommand) -> Result<ExitCode> {
    match cmd {
        BenchCommand::Policy {
            preset,
            extra_tokens,
            iters,
            train_steps,
            batch,
            json,
        } => bench_policy(&preset, extra_tokens, iters, train_steps, batch, json),
    }
}

fn time_calls(iters: usize, mut f: impl FnMut()) -> (f64, f64, f64) {
    for _ in 0..5.min(iters) {
        f();
    }
    let mut ms: Vec<f64> = (0..iters)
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

fn bench_policy(
    preset: &str,
    extra: usize,
    iters: usize,
    train_steps: u64,
    batch: usize,
    json: bool,
) -> Result<ExitCode> {
    let c = PolicyConfig::preset(preset)?;
    let one = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    let mut rows = Vec::new();
    for kind in DeviceKind::compiled() {
        let device = fact_nn::device(kind, false);
        let model = PolicyModel::new(&c, 0, &device);
        let input = model.fake_input(1, extra, &device);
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
        let (u50, u99, _) = one.install(|| {
            time_calls(iters.div_ceil(20).max(5), || {
                std::hint::black_box(sample_uncached(
                    &model,
                    &input,
                    noise.clone(),
                    c.sample_steps,
                ));
            })
        });
        // Training throughput on the synthetic source, all threads.
        let dir = std::env::temp_dir().join(format!("fact-bench-{}", std::process::id()));
        let cfg = TrainConfig {
            preset: preset.to_string(),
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
        rows.push(serde_json::json!({
            "device": kind.name(),
            "preset": preset,
            "extra_tokens": extra,
            "sample_steps": c.sample_steps,
            "cameras": c.cameras,
            "sample_p50_ms": p50,
            "sample_p99_ms": p99,
            "sample_mean_ms": mean,
            "cache_p50_ms": c50,
            "step_p50_ms": (p50 - c50) / c.sample_steps as f64,
            "uncached_p50_ms": u50,
            "uncached_p99_ms": u99,
            "train_batch": batch,
            "train_step_s": secs / train_steps as f64,
            "train_samples_per_s": (batch as f64 * train_steps as f64) / secs,
            "threads_train": rayon::current_num_threads(),
        }));
    }
    if json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
    } else {
        println!(
            "preset {preset}: {} cameras, {} extra suffix tokens, {} Euler steps, horizon {}",
            c.cameras, extra, c.sample_steps, c.horizon
        );
        for r in &rows {
            println!(
                "[{}] sampling (1 thread, KV cache): p50 {:.2} ms  p99 {:.2} ms   without cache: p50 {:.2} ms  p99 {:.2} ms",
                r["device"].as_str().unwrap_or(""),
                r["sample_p50_ms"].as_f64().unwrap_or(0.0),
                r["sample_p99_ms"].as_f64().unwrap_or(0.0),
                r["uncached_p50_ms"].as_f64().unwrap_or(0.0),
                r["uncached_p99_ms"].as_f64().unwrap_or(0.0),
            );
            println!(
                "[{}]   of which prefix + context cache p50 {:.2} ms, each Euler step about {:.2} ms",
                r["device"].as_str().unwrap_or(""),
                r["cache_p50_ms"].as_f64().unwrap_or(0.0),
                r["step_p50_ms"].as_f64().unwrap_or(0.0),
            );
            println!(
                "[{}] training (batch {}, {} threads): {:.3} s/step, {:.1} samples/s",
                r["device"].as_str().unwrap_or(""),
                batch,
                r["threads_train"],
                r["train_step_s"].as_f64().unwrap_or(0.0),
                r["train_samples_per_s"].as_f64().unwrap_or(0.0),
            );
        }
    }
    Ok(ExitCode::SUCCESS)
}
