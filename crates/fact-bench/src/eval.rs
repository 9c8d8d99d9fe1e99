//! Closed-loop evaluation of a checkpoint in simulation (`fact eval`, a protocol's evaluation
//! stage): the environment it was trained for, resumable rollouts with a progress bar, the
//! summary and the localisation plot.

use std::path::Path;

use fact_eval::rollout::read_log;
use fact_eval::{Actor, DiagnoseConfig, EvalSpec, Summary};
use fact_nn::DeviceKind;
use fact_policy::load_policy;
use fact_sim::{EnvConfig, Workspace};

use crate::collect::bar;
use crate::{Context, Result};

/// What a rollout log records it evaluated: the checkpoint's content hash
/// (`checkpoint sha256:<hex>`), so a log is never resumed against a retrained checkpoint.
/// A pi0.5 / pi0 checkpoint folder is hashed over its weights, its force module and
/// `fact.json`, in that order.
pub fn checkpoint_identity(checkpoint: &Path) -> Result<String> {
    use sha2::Digest;
    use std::io::Read;
    let files: Vec<std::path::PathBuf> = if fact_policy::pi::is_pi_checkpoint(checkpoint) {
        [
            "model.safetensors",
            fact_policy::pi::FORCE_FILE,
            fact_policy::pi::FACT_JSON,
        ]
        .iter()
        .map(|f| checkpoint.join(f))
        .filter(|p| p.exists())
        .collect()
    } else {
        vec![checkpoint.to_path_buf()]
    };
    let mut h = sha2::Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    for file in &files {
        let mut f =
            std::fs::File::open(file).with_context(|| format!("reading {}", file.display()))?;
        loop {
            let n = f
                .read(&mut buf)
                .with_context(|| format!("reading {}", file.display()))?;
            if n == 0 {
                break;
            }
            h.update(&buf[..n]);
        }
    }
    let hex: String = h.finalize().iter().map(|b| format!("{b:02x}")).collect();
    Ok(format!("checkpoint sha256:{hex}"))
}

/// An in-process policy per worker, from a checkpoint: fact's file or a pi0.5 / pi0 folder.
pub fn policy_actor(
    checkpoint: &Path,
    device: DeviceKind,
) -> Result<Box<dyn Actor + Send>, fact_eval::EvalError> {
    let device = fact_nn::device(device, false);
    let err = |e: fact_policy::PolicyError| {
        fact_eval::EvalError::Actor(format!("{}: {e}", checkpoint.display()))
    };
    if fact_policy::pi::is_pi_checkpoint(checkpoint) {
        return Ok(Box::new(
            fact_policy::pi::PiPolicy::load(checkpoint, &device).map_err(err)?,
        ));
    }
    Ok(Box::new(load_policy(checkpoint, &device).map_err(err)?))
}

/// The simulator settings a pi0.5 / pi0 folder fact post-trained records (its `fact.json`'s
/// `notes.simulator`, from the training data's `meta/simulator.json`); none for other folders.
fn pi_recorded_env(folder: &Path) -> Result<Option<EnvConfig>> {
    let path = folder.join(fact_policy::pi::FACT_JSON);
    if !path.exists() {
        return Ok(None);
    }
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let meta: fact_policy::pi::PiMeta = serde_json::from_str(&text)
        .with_context(|| format!("{}: not fact's description", path.display()))?;
    match meta.notes.get("simulator") {
        Some(v) if !v.is_null() => Ok(Some(crate::collect::env_of(
            v,
            &format!("{}: notes.simulator", path.display()),
        )?)),
        _ => Ok(None),
    }
}

/// The environment for a checkpoint: images at the policy's size; objects placed over
/// `workspace` when given, else as in the data it was trained on.
/// The checkpoint records the data's simulator settings (`fact.simulator`); older checkpoints
/// are looked up through their first dataset's folder. Where neither is found the paper's area
/// is used, and a warning says so.
pub fn env_for(checkpoint: &Path, timeout: f64, workspace: Option<Workspace>) -> Result<EnvConfig> {
    if fact_policy::pi::is_pi_checkpoint(checkpoint) {
        // Cameras rendered as in the training data (the model resizes them to its own size).
        let recorded = pi_recorded_env(checkpoint)?;
        if recorded.is_none() {
            tracing::warn!(
                "{}: no record of simulated training data: the paper's workspace, 64 px cameras",
                checkpoint.display()
            );
        }
        let recorded = recorded.unwrap_or_default();
        return Ok(EnvConfig {
            timeout,
            workspace: workspace.unwrap_or(recorded.workspace),
            ..recorded
        });
    }
    let ck = fact_policy::Checkpoint::read(checkpoint)?;
    let recorded = recorded_env_of(&ck, checkpoint, workspace.is_none())?;
    let workspace = workspace
        .or(recorded.as_ref().map(|e| e.workspace))
        .unwrap_or_default();
    // The policy's actions mean what they meant in its training data.
    let action_frame = recorded.map(|e| e.control.action_frame).unwrap_or_default();
    Ok(EnvConfig {
        image_size: ck.policy.vision.image_size,
        timeout,
        workspace,
        control: fact_sim::ControlConfig {
            action_frame,
            ..Default::default()
        },
        ..Default::default()
    })
}

/// What the checkpoint's actions are relative to: the frame of its training data (the
/// measured pose where that is not recorded: every dataset before the reference frame was).
pub fn action_frame_of(checkpoint: &Path) -> Result<fact_sim::ActionFrame> {
    if fact_policy::pi::is_pi_checkpoint(checkpoint) {
        return Ok(pi_recorded_env(checkpoint)?
            .map(|e| e.control.action_frame)
            .unwrap_or_default());
    }
    let ck = fact_policy::Checkpoint::read(checkpoint)?;
    Ok(recorded_env_of(&ck, checkpoint, false)?
        .map(|e| e.control.action_frame)
        .unwrap_or_default())
}

/// The simulator settings of the checkpoint's training data, if they can be known; `warn`:
/// say so where they cannot (and the paper's area is used).
fn recorded_env_of(
    ck: &fact_policy::Checkpoint,
    path: &Path,
    warn: bool,
) -> Result<Option<EnvConfig>> {
    if let Some(text) = ck.meta.get(fact_train::trainer::META_SIMULATOR) {
        let what = format!(
            "{}: {}",
            path.display(),
            fact_train::trainer::META_SIMULATOR
        );
        let v: serde_json::Value =
            serde_json::from_str(text).with_context(|| format!("{what} is not JSON"))?;
        return Ok(Some(crate::collect::env_of(&v, &what)?));
    }
    let trained: Option<fact_train::TrainConfig> = ck
        .meta
        .get("fact.train")
        .and_then(|t| serde_json::from_str(t).ok());
    let Some(fact_train::SourceConfig::Lerobot { paths, .. }) = trained.map(|t| t.source) else {
        return Ok(None);
    };
    let Some(first) = paths.first() else {
        return Ok(None);
    };
    if !Path::new(first).is_dir() {
        let ws = Workspace::default();
        if !warn {
            return Ok(None);
        }
        tracing::warn!(
            "{}: its training data {first} is not found from here, and the checkpoint does not \
             record where objects were placed: using the paper's {:.0} x {:.0} cm (give \
             --workspace X,Y to choose)",
            path.display(),
            100.0 * ws.size[0],
            100.0 * ws.size[1]
        );
        return Ok(None);
    }
    crate::collect::recorded_env(Path::new(first))
}

/// Run (or resume) an evaluation into `out`, with a progress bar; returns its summary.
pub fn run_eval(
    checkpoint: &Path,
    spec: &EvalSpec,
    workers: usize,
    device: DeviceKind,
    out: &Path,
    label: &str,
) -> Result<Summary> {
    let log = out.join("rollouts.jsonl");
    let spec = &EvalSpec {
        evaluated: Some(checkpoint_identity(checkpoint)?),
        ..spec.clone()
    };
    let pb = bar(spec.rollouts as u64, label);
    let done = read_log(&log, Some(spec))?
        .iter()
        .filter(|r| r.index < spec.rollouts)
        .count();
    pb.set_position(done as u64);
    let successes = std::sync::atomic::AtomicUsize::new(0);
    let records = fact_eval::evaluate(
        spec,
        workers,
        &|| policy_actor(checkpoint, device).map(|a| a as Box<dyn Actor>),
        Some(&log),
        &|r| {
            use std::sync::atomic::Ordering::Relaxed;
            let ok = if r.success {
                successes.fetch_add(1, Relaxed) + 1
            } else {
                successes.load(Relaxed)
            };
            // Successes among the rollouts run now (resumed ones are not counted).
            pb.set_message(format!("{label} ({ok} new successes)"));
            pb.inc(1);
        },
    )?;
    pb.finish_and_clear();
    let cfg = DiagnoseConfig {
        time_limit: Some(spec.env.timeout),
        ..Default::default()
    };
    let summary = Summary::new(spec.task, &records, &cfg);
    fact_core::atomic_write(
        &out.join("summary.json"),
        serde_json::to_string_pretty(&summary)?.as_bytes(),
    )
    .with_context(|| format!("writing {}", out.join("summary.json").display()))?;
    let ws = spec.env.workspace;
    if ws.size.iter().any(|&s| s > 0.0) {
        crate::plot::draw_localisation(
            &out.join(LOCALISATION_PLOT),
            &[localisation_panel(label, &records, &ws)],
        )?;
    }
    Ok(summary)
}

/// The localisation plot an evaluation over a workspace with an area writes beside its
/// summary.
pub const LOCALISATION_PLOT: &str = "localisation.png";

/// The rollouts of an evaluation on a localisation map (those whose object's place is known).
pub fn localisation_panel(
    title: &str,
    records: &[fact_eval::RolloutRecord],
    ws: &fact_sim::Workspace,
) -> crate::plot::LocalisationPanel {
    crate::plot::LocalisationPanel {
        title: title.to_string(),
        center: ws.center,
        size: ws.size,
        rollouts: records
            .iter()
            .filter_map(|r| {
                r.object_xy.map(|xy| crate::plot::PlacedRollout {
                    xy,
                    success: r.success,
                    closest_mm: r.closest_mm,
                })
            })
            .collect(),
    }
}

/// Read a summary.json (or the one in a folder).
pub fn read_summary(path: &Path) -> Result<Summary> {
    let file = if path.is_dir() {
        path.join("summary.json")
    } else {
        path.to_path_buf()
    };
    let text =
        std::fs::read_to_string(&file).with_context(|| format!("reading {}", file.display()))?;
    serde_json::from_str(&text)
        .with_context(|| format!("{}: not an evaluation summary", file.display()))
}
