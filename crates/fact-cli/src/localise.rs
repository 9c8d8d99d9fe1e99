//! `fact probe localise`: the localisation probe of `fact_bench::localise` on the command line.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Result;
use clap::Args;
use fact_bench::localise::{ProbeConfig, probe_localise, table};
use fact_policy::{ImageEncoder, PolicyConfig};

/// `fact probe localise` settings.
#[derive(Debug, Args)]
pub struct ProbeLocaliseArgs {
    /// LeRobot dataset recorded by `fact collect` over a workspace: its episodes' seeds and
    /// `meta/simulator.json` give each episode's object place. Repeat it for several tasks
    /// (one encoder for all of them, as a multi-task base has): each dataset's last episodes
    /// are held out.
    #[arg(long, required = true)]
    pub dataset: Vec<PathBuf>,
    /// Image encoder after the CNN: grid or keypoints.
    #[arg(long, default_value = "grid")]
    pub encoder: ImageEncoder,
    /// Keypoints per camera (keypoints encoder).
    #[arg(long, default_value_t = 16)]
    pub keypoints: usize,
    /// Add x, y coordinate channels to the images (CoordConv).
    #[arg(long)]
    pub coords: bool,
    /// Random-shift augmentation of the training images (pixels).
    #[arg(long, default_value_t = 0)]
    pub image_shift: usize,
    /// Optimizer steps.
    #[arg(long, default_value_t = 1500)]
    pub steps: u64,
    /// Frames per step.
    #[arg(long, default_value_t = 32)]
    pub batch_size: usize,
    /// Use every n-th frame of each episode.
    #[arg(long, default_value_t = 3)]
    pub every: usize,
    /// Share of the episodes (the last ones) held out for measuring.
    #[arg(long, default_value_t = 0.2)]
    pub held_out: f64,
    /// Seed of the weights and the batches.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Start the encoder from this policy checkpoint's (its EMA weights when it has them):
    /// with `--frozen`, what a trained policy's encoder still tells of the object's place.
    #[arg(long)]
    pub from: Option<PathBuf>,
    /// Train only the MLP on the encoder's tokens, the encoder kept as it starts (random, or
    /// `--from`'s): a linear-probe-style measure of what the encoder already carries.
    #[arg(long)]
    pub frozen: bool,
    /// Save the trained image encoder here (safetensors), for a policy's training to start
    /// from (`init_vision` in a training config, `fact train --init-vision`).
    #[arg(long)]
    pub save_encoder: Option<PathBuf>,
    /// Write the result as JSON to this file too.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub device: crate::args::DeviceArgs,
}

impl ProbeLocaliseArgs {
    fn config(&self) -> ProbeConfig {
        ProbeConfig {
            dataset: self.dataset.clone(),
            encoder: self.encoder,
            keypoints: self.keypoints,
            coords: self.coords,
            image_shift: self.image_shift,
            steps: self.steps,
            batch_size: self.batch_size,
            every: self.every,
            held_out: self.held_out,
            seed: self.seed,
            from: self.from.clone(),
            frozen: self.frozen,
            save_encoder: self.save_encoder.clone(),
            device: self.device.device,
        }
    }
}

/// `fact probe localise`.
pub fn run(a: ProbeLocaliseArgs) -> Result<ExitCode> {
    let r = probe_localise(&a.config(), &PolicyConfig::small())?;
    let json = serde_json::to_string_pretty(&r)?;
    if let Some(out) = &a.out {
        fact_core::atomic_write(out, json.as_bytes())?;
    }
    if a.json {
        println!("{json}");
        return Ok(ExitCode::SUCCESS);
    }
    print!("{}", table(&r));
    Ok(ExitCode::SUCCESS)
}
