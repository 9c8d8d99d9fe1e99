//! `fact probe force`: how much a checkpoint's actions depend on the F/T stream, measured on a
//! dataset's contact frames. For each sampled frame the first action of the chunk is sampled
//! (the same noise seed every time) with the frame's own F/T, and with the F/T of a contact
//! frame of another episode put in its place: the whole stream, only the current window, only
//! the history. A policy that ignores force gives the same action every time; one that uses it
//! moves, and (if it uses it well) is closer to the demonstrator with its own reading.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;

use anyhow::{Context, Result, bail};
use clap::Args;
use fact_bench::force_probe::probe_force;
use fact_data::Dataset;
use fact_policy::load_policy;

/// `fact probe force` settings.
#[derive(Debug, Args)]
pub struct ProbeForceArgs {
    /// Policy checkpoint.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// LeRobot dataset whose contact frames are probed (e.g. the checkpoint's training data).
    #[arg(long)]
    pub dataset: PathBuf,
    /// Frames sampled.
    #[arg(long, default_value_t = 200)]
    pub frames: usize,
    /// A frame is a contact frame when its window's mean push force `fz` exceeds this (N).
    #[arg(long, default_value_t = 1.0)]
    pub contact: f32,
    /// Seed of the frame choice (the sampler's noise is the same for every variant).
    #[arg(long, default_value_t = 5)]
    pub seed: u64,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub device: crate::args::DeviceArgs,
}

/// `fact probe force`.
pub fn probe(a: ProbeForceArgs) -> Result<ExitCode> {
    if a.frames == 0 {
        bail!("--frames must be at least 1");
    }
    let device = fact_nn::device(a.device.device, false);
    let policy = load_policy(&a.checkpoint, &device)
        .with_context(|| format!("loading {}", a.checkpoint.display()))?;
    let dataset = Arc::new(Dataset::open(&a.dataset)?);
    let p = probe_force(&policy, dataset, a.frames, a.contact, a.seed)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&p)?);
        return Ok(ExitCode::SUCCESS);
    }
    println!(
        "{}: force {} on {} of {} contact frames of {}",
        a.checkpoint.display(),
        policy.config().force.label(),
        p.frames,
        p.contact_frames,
        a.dataset.display()
    );
    println!(
        "first action's translation (mm); the demonstrator's spread about its mean: {:.3}",
        p.spread_mm
    );
    println!(
        "{:<24} {:>16} {:>20}",
        "F/T input", "error vs demo", "moved vs own F/T"
    );
    for v in &p.variants {
        println!("{:<24} {:>16.3} {:>20.3}", v.input, v.error_mm, v.moved_mm);
    }
    Ok(ExitCode::SUCCESS)
}
