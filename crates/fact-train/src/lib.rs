//! Training for fact: AdamW with warm-up + cosine and clipping, optional weight EMA, metrics,
//! the paper's training-starvation diagnostic (loss and gradient share per tau bin), and
//! checkpoints from which a killed run resumes bit for bit.

pub mod augment;
pub mod config;
mod error;
pub mod optim;
pub mod pi;
pub mod synthetic;
pub mod trainer;

pub use config::{NonFiniteField, OptimConfig, SourceConfig, TrainConfig, reject_non_finite};
pub use error::TrainError;
pub use synthetic::{SyntheticConfig, SyntheticSource};
pub use trainer::{LOCALISE_SCALE_M, StepReport, Trainer, read_metrics, remove_run};

use std::sync::Arc;

use fact_core::SampleSource;

/// Each episode's object entry point (world frame, m) of a dataset, in episode order, or why
/// they are unknown: what localisation co-training needs from outside the dataset (the
/// simulator that recorded it).
pub type GoalsOf<'a> = &'a dyn Fn(&fact_data::Dataset) -> Result<Vec<[f64; 3]>, String>;

/// Build the sample source a config names, shaped for its policy.
pub fn build_source(config: &TrainConfig) -> Result<Arc<dyn SampleSource>, TrainError> {
    build_source_with_goals(config, None)
}

/// [`build_source`], with the objects' places from `goals` on every LeRobot sample
/// ([`fact_core::Sample::goal_offset`]) when given.
pub fn build_source_with_goals(
    config: &TrainConfig,
    goals: Option<GoalsOf<'_>>,
) -> Result<Arc<dyn SampleSource>, TrainError> {
    let policy = config.policy_config()?;
    Ok(match &config.source {
        SourceConfig::Synthetic(s) => Arc::new(SyntheticSource::new(s.clone(), &policy)),
        SourceConfig::Lerobot { paths, features } => {
            lerobot_source(paths, features, &policy, goals)?
        }
    })
}

/// The policy of `config` with its state and action widths and its camera count taken from
/// its LeRobot datasets (their `meta/info.json`, read through the source's feature map), so a
/// preset trains on a dataset of any widths; the config is returned unchanged for synthetic
/// data and where the preset already fits. Call before training: the stored config then says
/// what was trained.
pub fn fit_to_data(config: &mut TrainConfig) -> Result<(), TrainError> {
    let SourceConfig::Lerobot { paths, features } = &config.source else {
        return Ok(());
    };
    let Some(first) = paths.first() else {
        return Ok(());
    };
    let m = fact_data::read_mapping(std::path::Path::new(first), features).map_err(|e| {
        TrainError::Config {
            path: first.clone(),
            message: e.to_string(),
        }
    })?;
    let mut policy = config.policy_config()?;
    let fitted = (m.state.1, m.action.1, m.cameras.len());
    if (policy.state_dim, policy.action_dim, policy.vision.cameras) == fitted {
        return Ok(());
    }
    tracing::info!(
        "{first}: the policy takes state {}, action {} and {} cameras from the data (the preset has {}, {} and {})",
        fitted.0,
        fitted.1,
        fitted.2,
        policy.state_dim,
        policy.action_dim,
        policy.vision.cameras
    );
    (policy.state_dim, policy.action_dim, policy.vision.cameras) = fitted;
    config.policy = Some(policy);
    config.policy_config().map(|_| ())
}

/// Open LeRobot datasets `paths` through `features`, every camera kept at `image_size` when
/// given, checked against the widths a policy expects (`want`: state, action, cameras) and,
/// when it reads force (`force`: the method's label), for an F/T feature. Errors name the
/// dataset and what does not fit.
pub fn open_datasets(
    paths: &[String],
    features: &fact_data::FeatureMap,
    image_size: Option<usize>,
    want: Option<(usize, usize, usize)>,
    force: Option<&str>,
) -> Result<Vec<Arc<fact_data::Dataset>>, TrainError> {
    if paths.is_empty() {
        return Err(TrainError::Config {
            path: "source.paths".into(),
            message: "name at least one dataset folder".into(),
        });
    }
    let mut datasets = Vec::new();
    for p in paths {
        let ds = fact_data::Dataset::open_sized(std::path::Path::new(p), features, image_size)
            .map_err(|e| TrainError::Config {
                path: p.clone(),
                message: e.to_string(),
            })?;
        let got = (ds.state_dim(), ds.action_dim(), ds.cameras());
        if let Some(want) = want
            && want != got
        {
            return Err(TrainError::Config {
                path: p.clone(),
                message: format!(
                    "the dataset has state {}, action {} and {} cameras, the policy expects state {}, action {} and {} cameras",
                    got.0, got.1, got.2, want.0, want.1, want.2
                ),
            });
        }
        if let Some(method) = force
            && !ds.has_wrench()
        {
            return Err(TrainError::Config {
                path: p.clone(),
                message: format!(
                    "the dataset has no F/T feature ({}), and the {method} force method reads one: train a force-free method on it, or name its F/T feature in the source's `features.wrench`",
                    features.wrench.as_deref().map_or_else(
                        || format!("no `{}`", fact_core::keys::WRENCH),
                        |k| format!("`{k}`")
                    ),
                ),
            });
        }
        datasets.push(Arc::new(ds));
    }
    Ok(datasets)
}

/// Opens the datasets and checks them against the policy's shapes.
fn lerobot_source(
    paths: &[String],
    features: &fact_data::FeatureMap,
    policy: &fact_policy::PolicyConfig,
    goals: Option<GoalsOf<'_>>,
) -> Result<Arc<dyn SampleSource>, TrainError> {
    // Video frames are kept at the policy's size: resized once, not every epoch.
    let datasets = open_datasets(
        paths,
        features,
        Some(policy.vision.image_size),
        Some((policy.state_dim, policy.action_dim, policy.vision.cameras)),
        policy
            .force
            .enabled()
            .then(|| policy.force.label())
            .as_deref(),
    )?;
    let places = match goals {
        Some(goals) => Some(
            datasets
                .iter()
                .zip(paths)
                .map(|(d, p)| {
                    goals(d).map_err(|message| TrainError::Config {
                        path: p.clone(),
                        message,
                    })
                })
                .collect::<Result<Vec<_>, _>>()?,
        ),
        None => None,
    };
    let source = fact_data::LeRobotSource::new(datasets, policy.horizon);
    let Some(places) = places else {
        return Ok(Arc::new(source));
    };
    let source = source.with_goals(places).map_err(|e| TrainError::Config {
        path: paths.join(" + "),
        message: e.to_string(),
    })?;
    Ok(Arc::new(source))
}
