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
    let bar = ProgressBar::new(steps);
    bar.set_style(
        ProgressStyle::with_template(
            "{prefix} {bar:40.cyan/blue} {pos}/{len} steps  {msg}  [{elapsed_precise} < {eta_precise}]",
        )
        .expect("valid template"),
    );
    bar.set_prefix(label.to_string());
    bar.set_position(trainer.step());
    trainer.run(&mut |r| {
        bar.set_position(r.step);
        bar.set_message(format!("loss {:.4}  {:.2} steps/s", r.loss, r.steps_per_s));
    })?;
    bar.finish_and_clear();
    Ok(trainer)
}
