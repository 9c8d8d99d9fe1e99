//! Can FACT's history encoder learn the key's click when nothing else competes for it? FACT's
//! TCN (4 blocks, kernel 3, hidden 64, its last step) and a token projection per window,
//! trained alone with a linear head to predict the demonstrator's next 8 pushes (mm) from the
//! F/T windows of a pushing frame: its newest history windows and its current window, each
//! normalised per channel by the dataset's mean and standard deviation, as the policy's input.
//! Episodes are split 4 to 1; on the held-out fifth it reports the head's mean push on frames
//! with a click in the 8 newest history windows (the fall probe's frames), as they are and
//! with the falls taken out, and on frames with no fall, beside the demonstrator's. Used in
//! `reports/fall-probe/`:
//!
//! ```sh
//! cargo run --release -p fact-bench --example click_encoder -- DATASET [STEPS] [WINDOWS] [CHANNELS] [TARGET]
//! ```
//!
//! `WINDOWS` (default 9) counts the newest windows read, the current one included (the policy
//! reads 31). `CHANNELS` is `raw` (the six F/T channels, as the policy) or `fall` (a seventh
//! channel: each sample's fall below the highest `fz` before it in its window). `TARGET` is
//! `pushes` (the default: the next 8 pushes in mm) or `chunk` (the next 16 actions, each
//! dimension normalised, as the policy's force action head of `force_aux`) or `z` (the
//! chunk's `z` alone, normalised) or `z8` (its first 8 steps' `z`, normalised).

use std::path::Path;

use burn::module::Module;
use fact_bench::force_probe::{FallFrames, executed, fall_frames, window_fall};
use fact_core::{WINDOW_LEN, WRENCH_DIM};
use fact_nn::{CausalTcn, Init, Linear, Tensor, TensorData, params};
use fact_policy::normalize::FeatureStats;
use fact_train::config::OptimConfig;
use fact_train::optim::{AdamState, learning_rate};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The demonstrator's pushes predicted: the first 8 actions of the chunk.
const EXECUTE: usize = 8;
/// The chunk the policy's force action head predicts (`chunk` target): 16 actions.
const HORIZON: usize = fact_core::DEFAULT_HORIZON;
/// Token width per window.
const TOKEN: usize = 32;
/// Pushes are predicted in units of this (mm), so targets are about 1.
const PUSH_SCALE: f32 = 3.0;

#[derive(Module, Debug)]
struct Encoder {
    tcn: CausalTcn,
    token: Linear,
    head: Linear,
}

impl Encoder {
    /// `x`: `(n * windows, 27, channels)` -> `(n, outputs)`.
    fn forward(&self, x: Tensor<3>, n: usize, windows: usize) -> Tensor<2> {
        let h = self.tcn.forward_last(x);
        let t = burn::tensor::activation::silu(self.token.forward(h));
        self.head.forward(t.reshape([n, windows * TOKEN]))
    }
}

/// One frame's input: `windows` windows of 27 samples of `channels` values, normalised.
struct Inputs {
    windows: usize,
    channels: usize,
    mean: [f32; WRENCH_DIM + 1],
    std: [f32; WRENCH_DIM + 1],
}

impl Inputs {
    /// A window's samples with the fall channel (when asked), not yet normalised.
    fn window(&self, w: &[f32], out: &mut Vec<f32>) {
        let mut high = f32::NEG_INFINITY;
        for row in w.chunks_exact(WRENCH_DIM) {
            out.extend_from_slice(row);
            if self.channels > WRENCH_DIM {
                high = high.max(row[2]);
                out.push(high - row[2]);
            }
        }
    }

    /// The frame's newest history windows and its current window, oldest first; with
    /// `take_out`, every history window with a fall of half of it replaced by the current one.
    fn frame(&self, ds: &fact_data::Dataset, f: usize, take_out: Option<f32>, out: &mut Vec<f32>) {
        let start = ds.episode_of(f).frames.start;
        let hist: Vec<usize> = fact_data::history_frames(f, start).collect();
        let current = ds.wrench(f);
        let from = out.len();
        for &h in &hist[hist.len() - (self.windows - 1)..] {
            let w = ds.wrench(h);
            let w = match take_out {
                Some(n) if window_fall(w) >= n / 2.0 => current,
                _ => w,
            };
            self.window(w, out);
        }
        self.window(current, out);
        for (k, v) in out[from..].iter_mut().enumerate() {
            let c = k % self.channels;
            *v = (*v - self.mean[c]) / self.std[c];
        }
    }
}

/// The action `k` steps after frame `f`, the episode's last one past its end (as the
/// policy's chunks are padded).
fn ahead(ds: &fact_data::Dataset, f: usize, k: usize) -> &[f32] {
    ds.action((f + k).min(ds.episode_of(f).frames.end - 1))
}

/// What the head is trained to predict.
enum Target {
    /// The demonstrator's next 8 pushes (mm / [`PUSH_SCALE`]).
    Pushes,
    /// The next 16 actions, every dimension normalised by its mean and standard deviation
    /// over the dataset, as the policy's force action head (`force_aux`).
    Chunk { mean: Vec<f32>, std: Vec<f32> },
    /// Only the chunk's `z` (the push axis) over its first `steps` actions, normalised as in
    /// `Chunk`.
    ChunkZ { mean: f32, std: f32, steps: usize },
}

impl Target {
    fn outputs(&self, action_dim: usize) -> usize {
        match self {
            Self::Pushes => EXECUTE,
            Self::Chunk { .. } => HORIZON * action_dim,
            Self::ChunkZ { steps, .. } => *steps,
        }
    }

    fn values(&self, ds: &fact_data::Dataset, f: usize, out: &mut Vec<f32>) {
        match self {
            Self::Pushes => {
                out.extend((0..EXECUTE).map(|k| -1e3 * ahead(ds, f, k)[2] / PUSH_SCALE))
            }
            Self::Chunk { mean, std } => {
                for k in 0..HORIZON {
                    let a = ahead(ds, f, k);
                    out.extend(a.iter().enumerate().map(|(d, v)| (v - mean[d]) / std[d]));
                }
            }
            Self::ChunkZ { mean, std, steps } => {
                out.extend((0..*steps).map(|k| (ahead(ds, f, k)[2] - mean) / std))
            }
        }
    }

    /// The mean of the first 8 pushes (mm) in a prediction.
    fn push(&self, p: &[f32], action_dim: usize) -> f64 {
        let mm: Vec<f32> = match self {
            Self::Pushes => p.iter().map(|v| v * PUSH_SCALE).collect(),
            Self::Chunk { mean, std } => (0..EXECUTE)
                .map(|k| -1e3 * (p[k * action_dim + 2] * std[2] + mean[2]))
                .collect(),
            Self::ChunkZ { mean, std, .. } => {
                (0..EXECUTE).map(|k| -1e3 * (p[k] * std + mean)).collect()
            }
        };
        mm.iter().map(|&v| f64::from(v)).sum::<f64>() / EXECUTE as f64
    }
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let Some(dataset) = args.get(1) else {
        anyhow::bail!(
            "usage: click_encoder DATASET [STEPS] [WINDOWS] [raw|fall] [pushes|chunk|z|z8]"
        );
    };
    let steps: u64 = args.get(2).map_or(Ok(3000), |s| s.parse())?;
    let windows: usize = args.get(3).map_or(Ok(9), |s| s.parse())?;
    let channels = match args.get(4).map(String::as_str) {
        None | Some("raw") => WRENCH_DIM,
        Some("fall") => WRENCH_DIM + 1,
        Some(other) => anyhow::bail!("CHANNELS must be raw or fall, got {other}"),
    };
    if !(1..=fact_core::HISTORY_LEN + 1).contains(&windows) {
        anyhow::bail!("WINDOWS must be 1..=31, got {windows}");
    }
    let ds = fact_data::Dataset::open(Path::new(dataset))?;
    let action_dim = ds.action_dim();
    let target = match args.get(5).map(String::as_str) {
        None | Some("pushes") => Target::Pushes,
        Some(t @ ("chunk" | "z" | "z8")) => {
            let rows: Vec<f32> = (0..ds.len()).flat_map(|f| ds.action(f).to_vec()).collect();
            let FeatureStats { mean, std, .. } = FeatureStats::from_rows(&rows, action_dim);
            let std: Vec<f32> = std.iter().map(|s| s.max(1e-6)).collect();
            if t != "chunk" {
                Target::ChunkZ {
                    mean: mean[2],
                    std: std[2],
                    steps: if t == "z" { HORIZON } else { EXECUTE },
                }
            } else {
                Target::Chunk { mean, std }
            }
        }
        Some(other) => anyhow::bail!("TARGET must be pushes, chunk, z or z8, got {other}"),
    };
    let outputs = target.outputs(action_dim);
    let held_out = |f: usize| ds.episode_position(f) % 5 == 4;
    let pushing: Vec<usize> = (0..ds.len())
        .filter(|&f| fact_core::window_mean(ds.wrench(f))[2] > 1.0)
        .collect();
    let train: Vec<usize> = pushing.iter().copied().filter(|&f| !held_out(f)).collect();
    // Per-channel statistics over every frame's window, as the policy's normaliser.
    let mut inputs = Inputs {
        windows,
        channels,
        mean: [0.0; WRENCH_DIM + 1],
        std: [1.0; WRENCH_DIM + 1],
    };
    let mut rows = Vec::new();
    for f in 0..ds.len() {
        inputs.window(ds.wrench(f), &mut rows);
    }
    let stats = FeatureStats::from_rows(&rows, channels);
    for c in 0..channels {
        inputs.mean[c] = stats.mean[c];
        inputs.std[c] = stats.std[c].max(1e-3);
    }
    println!(
        "{dataset}: {} pushing frames, {} for training; {windows} windows of {channels} channels; {steps} steps",
        pushing.len(),
        train.len()
    );

    let device = fact_nn::device(fact_nn::DeviceKind::Flex, true);
    let mut init = Init::new(0, &device);
    let mut model = Encoder {
        tcn: CausalTcn::new(&mut init, channels, 64, 4, 3),
        token: Linear::new(&mut init, 64, TOKEN, true),
        head: Linear::new(&mut init, windows * TOKEN, outputs, true),
    };
    let mut values = params::param_values(&model);
    let sizes: Vec<usize> = values.iter().map(Vec::len).collect();
    let mut adam = AdamState::zeros(&sizes);
    let o = OptimConfig {
        lr: 1e-3,
        warmup_steps: 100,
        ..OptimConfig::default()
    };
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let batch = 64usize;
    let per = windows * WINDOW_LEN * channels;
    let mut running = 0.0f64;
    for step in 0..steps {
        let (mut x, mut y) = (Vec::with_capacity(batch * per), Vec::new());
        for _ in 0..batch {
            let f = train[rng.random_range(0..train.len())];
            inputs.frame(&ds, f, None, &mut x);
            target.values(&ds, f, &mut y);
        }
        let x = Tensor::<3>::from_data(
            TensorData::new(x, [batch * windows, WINDOW_LEN, channels]),
            &device,
        );
        let y = Tensor::<2>::from_data(TensorData::new(y, [batch, outputs]), &device);
        let loss = (model.forward(x, batch, windows) - y).square().mean();
        running += f64::from(fact_nn::to_vec(loss.clone())[0]);
        let mut grads = loss.backward();
        let g = params::param_grads(&model, &mut grads);
        let lr = learning_rate(&o, step, steps);
        adam.step(&o, step + 1, lr, 1.0, &mut values, &g);
        model = params::set_param_values(model, &values);
        if (step + 1) % 500 == 0 {
            println!("step {:>6}  loss {:.4}", step + 1, running / 500.0);
            running = 0.0;
        }
    }

    let predict = |f: usize, take_out: Option<f32>| -> f64 {
        let mut x = Vec::with_capacity(per);
        inputs.frame(&ds, f, take_out, &mut x);
        let x =
            Tensor::<3>::from_data(TensorData::new(x, [windows, WINDOW_LEN, channels]), &device);
        target.push(&fact_nn::to_vec(model.forward(x, 1, windows)), action_dim)
    };
    let FallFrames {
        history, nowhere, ..
    } = fall_frames(&ds, 1.0, 1.0, 8)?;
    println!("held-out episodes, mean push of the first 8 actions (mm):");
    for (name, kind) in [
        ("click in the 8 newest windows", &history),
        ("no fall in 30 windows", &nowhere),
    ] {
        let picked: Vec<usize> = kind.iter().copied().filter(|&f| held_out(f)).collect();
        let mut acc = [0.0f64; 3];
        for &f in &picked {
            let chunk: Vec<f32> = (0..EXECUTE)
                .flat_map(|k| ahead(&ds, f, k).to_vec())
                .collect();
            acc[0] += executed(&chunk, action_dim, EXECUTE).0;
            acc[1] += predict(f, None);
            acc[2] += predict(f, Some(1.0));
        }
        let n = picked.len().max(1) as f64;
        println!(
            "  {name:<30} {:>5} frames  demonstrator {:>6.3}  head {:>6.3}  falls taken out {:>6.3}",
            picked.len(),
            acc[0] / n,
            acc[1] / n,
            acc[2] / n
        );
    }
    Ok(())
}
