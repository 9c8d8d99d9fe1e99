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
use fact_bench::force_probe::{FallPlace, FallProbe, ForceProbe, probe_fall, probe_force};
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
    /// Probe falls instead (a click, a slip): pushing frames whose F/T holds a fall of at least
    /// this push force (N) within one window, in a recent history window or in the current
    /// one; the chunk sampled with the fall and with it taken out.
    #[arg(long)]
    pub fall: Option<f32>,
    /// With `--fall`: how many of the newest history windows are searched.
    #[arg(long, default_value_t = 8)]
    pub within: usize,
    /// With `--fall`: actions executed per chunk, the span measured.
    #[arg(long, default_value_t = 8)]
    pub execute: usize,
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
    if let Some(fall) = a.fall
        && !(fall.is_finite() && fall > 0.0)
    {
        bail!("--fall must be a positive force (N), got {fall}");
    }
    let device = fact_nn::device(a.device.device, false);
    let policy = load_policy(&a.checkpoint, &device)
        .with_context(|| format!("loading {}", a.checkpoint.display()))?;
    let dataset = Arc::new(Dataset::open(&a.dataset)?);
    let label = policy.config().force.label();
    match a.fall {
        Some(fall) => {
            let p = probe_fall(
                &policy, dataset, a.frames, a.contact, fall, a.within, a.execute, a.seed,
            )?;
            if a.json {
                println!("{}", serde_json::to_string_pretty(&p)?);
            } else {
                print_fall(&a, &label, &p);
            }
        }
        None => {
            let p = probe_force(&policy, dataset, a.frames, a.contact, a.seed)?;
            if a.json {
                println!("{}", serde_json::to_string_pretty(&p)?);
            } else {
                print_force(&a, &label, &p);
            }
        }
    }
    Ok(ExitCode::SUCCESS)
}

fn print_force(a: &ProbeForceArgs, label: &str, p: &ForceProbe) {
    println!(
        "{}: force {label} on {} of {} contact frames of {}",
        a.checkpoint.display(),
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
}

fn print_fall(a: &ProbeForceArgs, label: &str, p: &FallProbe) {
    println!(
        "{}: force {label} on pushing frames of {} with a fall of at least {} N in one window",
        a.checkpoint.display(),
        a.dataset.display(),
        p.fall_n
    );
    println!(
        "over the first {} actions: mean push (mm) and the share that let go (an action under 0.5 mm)",
        p.execute
    );
    println!(
        "{:<34} {:<16} {:>9} {:>8}",
        "fall in, frames probed of the kind", "input", "push mm", "let go"
    );
    for r in &p.rows {
        let place = match r.fall_in {
            FallPlace::History => format!("history (newest {})", p.within),
            FallPlace::Current => "current window".to_string(),
            FallPlace::Nowhere => "nowhere".to_string(),
        };
        let place = format!("{place}, {} of {}", r.frames, r.candidates);
        for (k, v) in std::iter::once(&r.demonstrator)
            .chain(&r.variants)
            .enumerate()
        {
            let first = if k == 0 { place.as_str() } else { "" };
            println!(
                "{first:<34} {:<16} {:>9.3} {:>8.2}",
                v.input, v.push_mm, v.let_go
            );
        }
    }
}
