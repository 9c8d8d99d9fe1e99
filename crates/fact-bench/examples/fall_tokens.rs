//! Does a FACT checkpoint's force encoder tell a click from steady sliding? The encoder's
//! output for the current window (the TCN's 31st token, before the expert, and the delta-gamma)
//! on 60 click-like frames (window mean fz over 1 N, a fall of at least 1 N within the window
//! that stays over 0.5 N) and 60 steady ones (mean over 1.5 N, under 0.3 N of fall), as mean
//! pairwise distances; and the same for that token's key and value in the first expert layer,
//! where the actions' attention reads it. When the checkpoint has FACT's force action head
//! (`force_aux`), also what that head reads from the F/T alone: the mean push of the first 8
//! actions on 300 frames with a click in the 8 newest history windows, as they are and with
//! every falling window replaced by the current one, and on 300 frames with no fall in 30
//! windows, beside the demonstrator's. Used in `reports/fall-probe/`:
//!
//! ```sh
//! cargo run --release -p fact-bench --example fall_tokens -- CHECKPOINT DATASET
//! ```

use std::path::Path;
use std::sync::Arc;

use fact_bench::force_probe::{executed, fall_frames, take_out_history_falls, window_fall};
use fact_core::SampleSource;

/// The current window's token, the delta-gamma, and the token's key and value in the first
/// expert layer (as the actions' attention reads them).
type Encoded = [Vec<f32>; 4];

fn dist(x: &[f32], y: &[f32]) -> f32 {
    x.iter()
        .zip(y)
        .map(|(a, b)| (a - b) * (a - b))
        .sum::<f32>()
        .sqrt()
}

/// Mean distance over pairs of `a` and `b` (distinct pairs when `same`).
fn mean_pair(a: &[Vec<f32>], b: &[Vec<f32>], same: bool) -> f32 {
    let (mut t, mut n) = (0.0, 0usize);
    for (i, x) in a.iter().enumerate() {
        for (j, y) in b.iter().enumerate() {
            if same && j <= i {
                continue;
            }
            t += dist(x, y);
            n += 1;
        }
    }
    t / n.max(1) as f32
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let [_, checkpoint, dataset] = args.as_slice() else {
        anyhow::bail!("usage: fall_tokens CHECKPOINT DATASET");
    };
    let device = fact_nn::device(fact_nn::DeviceKind::Flex, false);
    let path = Path::new(checkpoint);
    let mut ck = fact_policy::Checkpoint::read(path)?;
    let (cfg, norm) = (ck.policy.clone(), ck.norm.clone());
    let prefix = if ck.has_ema() { "ema." } else { "model." };
    let model = ck.model(prefix, &device, path)?;
    let ds = Arc::new(fact_data::Dataset::open(Path::new(dataset))?);
    let src = fact_data::LeRobotSource::new(vec![ds.clone()], cfg.horizon);
    let (mut click, mut steady) = (Vec::new(), Vec::new());
    for f in 0..ds.len() {
        let w = ds.wrench(f);
        let mean = fact_core::window_mean(w)[2];
        let low = w
            .chunks_exact(fact_core::WRENCH_DIM)
            .map(|r| r[2])
            .fold(f32::INFINITY, f32::min);
        let fall = window_fall(w);
        if mean > 1.0 && fall >= 1.0 && low >= 0.5 && click.len() < 60 {
            click.push(f);
        }
        if mean > 1.5 && fall < 0.3 && f % 7 == 0 && steady.len() < 60 {
            steady.push(f);
        }
    }
    let encode = |f: usize| -> anyhow::Result<Encoded> {
        let o = src.get(f)?.observation;
        let input = fact_policy::prepare_input(&cfg, &norm, &[&o], &[0], &device)?;
        let c = model.conditioning(&input);
        let (Some(tokens), Some(gamma)) = (c.extra_tokens, c.delta_gamma) else {
            anyhow::bail!("{checkpoint}: not a FACT policy with a current token and delta-gamma");
        };
        let n = tokens.dims()[1];
        let token = tokens.narrow(1, n - 1, 1);
        // The first expert layer's view of it: the context tokens' norm (its bias alone, plus
        // the delta-gamma), then the key and value projections (LoRA included).
        let layer = &model.expert.layers[0];
        let (y, _) = layer
            .pre_norm
            .modulation(None, Some(&gamma))
            .apply(token.clone());
        let key = layer.attn.k.forward(y.clone());
        let value = layer.attn.v.forward(y);
        Ok([
            fact_nn::to_vec(token),
            fact_nn::to_vec(gamma),
            fact_nn::to_vec(key),
            fact_nn::to_vec(value),
        ])
    };
    let c = click
        .iter()
        .map(|&f| encode(f))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let s = steady
        .iter()
        .map(|&f| encode(f))
        .collect::<anyhow::Result<Vec<_>>>()?;
    println!(
        "{checkpoint}: {} click-like and {} steady frames",
        c.len(),
        s.len()
    );
    for (name, k) in [
        ("current token", 0usize),
        ("delta-gamma", 1),
        ("layer-0 key", 2),
        ("layer-0 value", 3),
    ] {
        let pick = |v: &[Encoded]| -> Vec<Vec<f32>> { v.iter().map(|e| e[k].clone()).collect() };
        let (pc, ps) = (pick(&c), pick(&s));
        let size = ps
            .iter()
            .map(|x| x.iter().map(|v| v * v).sum::<f32>().sqrt())
            .sum::<f32>()
            / ps.len() as f32;
        println!(
            "{name:<14} norm (steady) {size:>10.3}  steady-steady {:>10.3}  click-click {:>10.3}  click-steady {:>10.3}",
            mean_pair(&ps, &ps, true),
            mean_pair(&pc, &pc, true),
            mean_pair(&pc, &ps, false)
        );
    }
    if model.force.as_ref().is_some_and(
        |f| matches!(f, fact_policy::force::ForceModule::Fact(e) if e.predict.is_some()),
    ) {
        head_reads(&model, &cfg, &norm, &ds, &src, &device)?;
    }
    Ok(())
}

/// What FACT's force action head reads from the F/T alone: the fall probe's frames with a
/// click (a fall of 1 N) in the 8 newest history windows and with no fall, every third of them
/// up to 300, as they are and with the falls taken out.
fn head_reads(
    model: &fact_policy::PolicyModel,
    cfg: &fact_policy::PolicyConfig,
    norm: &fact_policy::NormStats,
    ds: &fact_data::Dataset,
    src: &fact_data::LeRobotSource,
    device: &burn::tensor::Device,
) -> anyhow::Result<()> {
    const FALL_N: f32 = 1.0;
    let push = |chunk: &[f32]| executed(chunk, cfg.action_dim, 8).0;
    let head = |o: &fact_core::Observation| -> anyhow::Result<f64> {
        let input = fact_policy::prepare_input(cfg, norm, &[o], &[0], device)?;
        let force = model.conditioning(&input);
        let Some(pred) = model
            .force
            .as_ref()
            .and_then(|f| f.predicted_actions(&force))
        else {
            anyhow::bail!("the checkpoint has no force action head");
        };
        let mut v = fact_nn::to_vec(pred);
        norm.denormalize_actions(&mut v);
        Ok(push(&v))
    };
    let frames = fall_frames(ds, 1.0, FALL_N, 8)?;
    println!("force action head, mean push of the first 8 actions (mm):");
    for (name, kind) in [
        ("click in the 8 newest windows", &frames.history),
        ("no fall in 30 windows", &frames.nowhere),
    ] {
        // Frames, demonstrator, head, head with the falls taken out.
        let mut acc = [0.0f64; 4];
        for &f in kind.iter().filter(|&&f| f % 3 == 0).take(300) {
            let s = src.get(f)?;
            let mut out = s.observation.clone();
            take_out_history_falls(&mut out, FALL_N);
            acc[0] += 1.0;
            acc[1] += push(&s.actions.data);
            acc[2] += head(&s.observation)?;
            acc[3] += head(&out)?;
        }
        let [n, demo, own, out] = acc;
        let n = n.max(1.0);
        println!(
            "  {name:<30} {n:>4} frames  demonstrator {:>6.3}  head {:>6.3}  head, falls taken out {:>6.3}",
            demo / n,
            own / n,
            out / n
        );
    }
    Ok(())
}
