//! Training from a config with a progress bar: `fact train` and a protocol's stages.

use std::path::Path;

use crate::Result;
use fact_nn::DeviceKind;
use fact_train::{TrainConfig, Trainer};
use indicatif::{ProgressBar, ProgressStyle};

/// Train `config` into the run folder `out` (continuing it with `resume`) with a progress
/// bar labelled `label`; returns the finished trainer.
pub fn run_training(
    mut config: TrainConfig,
    out: &Path,
    kind: DeviceKind,
    resume: bool,
    label: &str,
) -> Result<Trainer> {
    fact_train::fit_to_data(&mut config)?;
    let goals =
        |d: &fact_data::Dataset| crate::localise::recorded_goals(d).map_err(|e| format!("{e:#}"));
    let goals: Option<fact_train::GoalsOf<'_>> = config.localise.map(|_| &goals as _);
    let source = fact_train::build_source_with_goals(&config, goals)?;
    tracing::info!("training data: {}", source.describe());
    let steps = config.steps;
    let mut trainer = if resume {
        let t = Trainer::resume(config, source, out, kind)?;
        tracing::info!("resumed {} at step {}", out.display(), t.step());
        t
    } else {
        Trainer::new(config, source, out, kind)?
    };
    let bar = step_bar(steps, label, trainer.step());
    trainer.run(&mut |r| show_step(&bar, r))?;
    bar.finish_and_clear();
    Ok(trainer)
}

/// The progress bar of a training run of `steps` steps, at `done`.
fn step_bar(steps: u64, label: &str, done: u64) -> ProgressBar {
    let bar = ProgressBar::new(steps);
    bar.set_style(
        ProgressStyle::with_template(
            "{prefix} {bar:40.cyan/blue} {pos}/{len} steps  {msg}  [{elapsed_precise} < {eta_precise}]",
        )
        .expect("valid template"),
    );
    bar.set_prefix(label.to_string());
    bar.set_position(done);
    bar
}

fn show_step(bar: &ProgressBar, r: &fact_train::StepReport) {
    bar.set_position(r.step);
    bar.set_message(format!("loss {:.4}  {:.2} steps/s", r.loss, r.steps_per_s));
}

/// Post-train the pi0.5 / pi0 checkpoint folder `init` on the config's LeRobot datasets
/// ([`fact_train::pi::PiTrainer`]), the run in `out` (resumed from its state with `resume`),
/// the policy exported to `<out>/policy/` at the end; returns that folder.
pub fn run_pi_training(
    config: TrainConfig,
    init: &Path,
    out: &Path,
    kind: DeviceKind,
    resume: bool,
    label: &str,
) -> Result<std::path::PathBuf> {
    let steps = config.steps;
    let mut trainer = fact_train::pi::PiTrainer::new(config, init, out, kind, resume)?;
    tracing::info!("training data: {}", trainer.source().describe());
    if resume {
        tracing::info!("resumed {} at step {}", out.display(), trainer.step());
    }
    let bar = step_bar(steps, label, trainer.step());
    trainer.run(&mut |r| show_step(&bar, r))?;
    bar.finish_and_clear();
    Ok(trainer.export()?)
}
