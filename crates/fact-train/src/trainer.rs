//! The training loop: batches from a [`SampleSource`], the flow loss under a noise schedule,
//! AdamW with warm-up + cosine and clipping, optional EMA, metrics to JSONL, the paper's
//! training-starvation diagnostic, and checkpoints from which a run resumes bit for bit.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use burn::tensor::{Device, Int, Tensor, TensorData};
use fact_core::{Sample, SampleSource};
use fact_nn::DeviceKind;
use fact_nn::params::{
    ParamInfo, TensorOut, copy_matching, freeze_except, param_grads, param_info, param_values,
    set_param_values, values_for,
};
use fact_policy::flow::{FlowTargets, chunk_error, flow_loss_and_heads};
use fact_policy::{
    Checkpoint, NormStats, PolicyConfig, PolicyModel, prepare_input, write_checkpoint,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::TrainError;
use crate::config::TrainConfig;
use crate::optim::{AdamState, ema_update, global_norm, learning_rate};

/// Number of tau bins of the starvation diagnostic (width 0.1).
pub const TAU_BINS: usize = 10;
/// The checkpoint's file name inside a run folder.
pub const CHECKPOINT_FILE: &str = "checkpoint.safetensors";
/// The metrics file's name inside a run folder.
pub const METRICS_FILE: &str = "metrics.jsonl";

const META_TRAIN: &str = "fact.train";
/// Mixed into the seed of the trainer's stream so it differs from the weights' stream.
const RNG_SALT: u64 = 0x5EED_0FAC_7000_0001;
const META_STATE: &str = "fact.train_state";
/// The simulator settings the training data was recorded with (its `meta/simulator.json`), so
/// that an evaluation places objects as in training even where the data is not at hand.
pub const META_SIMULATOR: &str = "fact.simulator";

/// One line of `metrics.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepReport {
    /// Steps completed.
    pub step: u64,
    /// Batch flow loss.
    pub loss: f32,
    /// Learning rate used.
    pub lr: f64,
    /// Global gradient norm before clipping.
    pub grad_norm: f64,
    /// Optimizer steps per second over the last logging interval.
    pub steps_per_s: f64,
    /// Mean loss of the samples in each tau bin [k/10, (k+1)/10) (None where empty).
    pub bin_loss: Vec<Option<f32>>,
    /// Share of the batch in each tau bin.
    pub tau_share: Vec<f32>,
    /// On diagnostic steps: each bin's share of the gradient norm, `|g_k| / sum_j |g_j|`,
    /// where `g_k` is the gradient of the batch loss restricted to the samples of bin k.
    pub grad_share: Option<Vec<f32>>,
    /// On diagnostic steps of a policy with a force path: the same shares with `g_k`
    /// restricted to the force path's parameters (`force.*`: what learns to read the F/T),
    /// so how much of what teaches the force conditioning each tau bin carries (all zero on a
    /// step where no sample reached the force path).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub force_grad_share: Option<Vec<f32>>,
    /// Localisation co-training: the batch's mean squared error of the localisation head
    /// (in units of [`LOCALISE_SCALE_M`]), before its weight.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub localise_loss: Option<f32>,
    /// Force-token action prediction (`force_aux`): the batch's mean squared error of FACT's
    /// action head against the normalised chunk, over valid chunk steps and action
    /// dimensions (the flow loss's measure; only `force_aux_steps` and `force_aux_dims` where
    /// set), before its weight.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub force_aux_loss: Option<f32>,
}

/// Each flow time's tau bin, `[k/10, (k+1)/10)`.
pub(crate) fn tau_bins(tau: &[f32]) -> Vec<usize> {
    tau.iter()
        .map(|t| ((t * TAU_BINS as f32) as usize).min(TAU_BINS - 1))
        .collect()
}

/// The mean loss of each tau bin's samples (None where empty) and each bin's share of the
/// batch ([`StepReport::bin_loss`], [`StepReport::tau_share`]).
pub(crate) fn bin_losses(bins: &[usize], per_sample: &[f32]) -> (Vec<Option<f32>>, Vec<f32>) {
    let mut sum = [0.0f32; TAU_BINS];
    let mut n = [0usize; TAU_BINS];
    for (k, l) in bins.iter().zip(per_sample) {
        sum[*k] += l;
        n[*k] += 1;
    }
    let b = bins.len().max(1) as f32;
    (
        sum.iter()
            .zip(&n)
            .map(|(s, n)| (*n > 0).then(|| s / *n as f32))
            .collect(),
        n.iter().map(|n| *n as f32 / b).collect(),
    )
}

/// The summed (over the samples) mean squared error of `pred` `(batch, horizon *
/// action_dim)` against the targets' normalised chunks over their valid steps among the
/// first `steps` (None: all) and the action dimensions `dims` (None: all of them).
fn force_action_error(
    pred: Tensor<2>,
    t: &FlowTargets,
    horizon: usize,
    steps: Option<usize>,
    dims: Option<&[usize]>,
    device: &Device,
) -> Tensor<1> {
    let [b, ha] = pred.dims();
    let a = ha / horizon;
    let shape = [b, horizon, a];
    let actions = Tensor::<3>::from_data(TensorData::new(t.actions.clone(), shape), device);
    let first = steps.unwrap_or(horizon);
    let diff = (pred.reshape(shape) - actions).narrow(1, 0, first);
    let diff = match dims {
        Some(dims) => {
            let idx: Vec<i64> = dims.iter().map(|&d| d as i64).collect();
            let idx = Tensor::<1, Int>::from_data(TensorData::new(idx, [dims.len()]), device);
            diff.select(2, idx)
        }
        None => diff,
    };
    let valid: Vec<f32> = t
        .valid
        .chunks_exact(horizon)
        .flat_map(|r| r[..first].iter().copied())
        .collect();
    chunk_error(diff, &valid).sum()
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct TrainState {
    step: u64,
    rng_seed: u64,
    rng_word_pos: String,
    last_loss: f32,
}

/// Batch flow loss, per-sample flow losses, per-parameter gradients (of the flow loss and,
/// when configured, the weighted auxiliary losses) and the auxiliary losses before their
/// weights, each summed over the samples and divided by the batch size (0 when off).
type LossAndGrads = (f32, Vec<f32>, Vec<Option<Vec<f32>>>, AuxLosses);

/// The auxiliary losses of a batch (or a shard's share of it), before their weights.
#[derive(Debug, Clone, Copy, Default)]
struct AuxLosses {
    localise: f32,
    force_actions: f32,
}

/// Unit of the localisation head's outputs (m): offsets of up to a few tenths of a metre
/// become numbers of order one.
pub const LOCALISE_SCALE_M: f32 = 0.1;

/// A training run in a folder.
pub struct Trainer {
    config: TrainConfig,
    policy: PolicyConfig,
    source: Arc<dyn SampleSource>,
    device: Device,
    /// One replica per data-parallel worker, all holding `params`.
    models: Vec<PolicyModel>,
    info: Vec<ParamInfo>,
    params: Vec<Vec<f32>>,
    adam: AdamState,
    ema: Option<Vec<Vec<f32>>>,
    norm: NormStats,
    step: u64,
    rng: ChaCha8Rng,
    dir: PathBuf,
    last_checkpoint: Option<u64>,
    last_loss: f32,
    /// [`META_SIMULATOR`]'s value, when the data recorded one.
    simulator: Option<String>,
    interval_start: Instant,
    interval_steps: u64,
}

/// Remove what killed checkpoint writes left in the run folder.
fn clean_temps(dir: &Path) -> Result<(), TrainError> {
    let n = fact_core::remove_stale_temps(dir).map_err(io_err(dir))?;
    if n > 0 {
        tracing::info!(
            "{}: removed {n} temporary files of killed writes",
            dir.display()
        );
    }
    Ok(())
}

/// Where a run starts: what a new run sets up and a resumed one reads from its checkpoint.
struct Start {
    config: TrainConfig,
    policy: PolicyConfig,
    source: Arc<dyn SampleSource>,
    device: Device,
    dir: PathBuf,
    norm: NormStats,
    adam: AdamState,
    ema: Option<Vec<Vec<f32>>>,
    step: u64,
    rng: ChaCha8Rng,
    last_checkpoint: Option<u64>,
    last_loss: f32,
}

impl Start {
    /// The trainer over `model`, whose values are `params` (copied into one replica per
    /// worker).
    fn trainer(self, model: PolicyModel, params: Vec<Vec<f32>>) -> Trainer {
        let info = param_info(&model);
        let simulator = recorded_simulator(&self.config);
        Trainer {
            models: replicas(model, &params, self.config.workers),
            info,
            params,
            config: self.config,
            policy: self.policy,
            source: self.source,
            device: self.device,
            adam: self.adam,
            ema: self.ema,
            norm: self.norm,
            step: self.step,
            rng: self.rng,
            dir: self.dir,
            last_checkpoint: self.last_checkpoint,
            last_loss: self.last_loss,
            simulator,
            interval_start: Instant::now(),
            interval_steps: 0,
        }
    }
}

pub(crate) fn io_err(path: &Path) -> impl Fn(std::io::Error) -> TrainError + '_ {
    move |e| TrainError::Io {
        path: path.display().to_string(),
        source: e,
    }
}

impl Trainer {
    /// Start a new run in `dir`. A folder that holds a checkpoint is refused
    /// ([`TrainError::Exists`]): continue it with [`Trainer::resume`], or remove it first
    /// ([`remove_run`]) to start over.
    pub fn new(
        config: TrainConfig,
        source: Arc<dyn SampleSource>,
        dir: &Path,
        device_kind: DeviceKind,
    ) -> Result<Self, TrainError> {
        config.validate()?;
        clean_temps(dir)?;
        let existing = dir.join(CHECKPOINT_FILE);
        if existing.exists() {
            let step = checkpoint_step(&existing)
                .ok()
                .flatten()
                .map_or_else(|| "?".to_string(), |s| s.to_string());
            return Err(TrainError::Exists {
                path: existing.display().to_string(),
                step,
            });
        }
        let policy = config.policy_config()?;
        let device = fact_nn::device(device_kind, true);
        if source.is_empty() {
            return Err(TrainError::Config {
                path: source.describe(),
                message: "the sample source is empty".into(),
            });
        }
        let mut norm = compute_stats(&*source, &config, &policy)?;
        let mut model = PolicyModel::new(&policy, config.seed, &device);
        if let Some(vision) = &config.init_vision {
            let (m, n) = fact_policy::load_image_encoder(model, Path::new(vision))?;
            tracing::info!("image encoder from {vision} ({n} values)");
            model = m;
        }
        if let Some(base) = &config.init {
            let (m, stats) = from_base(model, Path::new(base), &device)?;
            model = m;
            norm = stats;
        }
        let model = adapt(model, &config);
        let params = param_values(&model);
        let sizes: Vec<usize> = params.iter().map(Vec::len).collect();
        let ema = config.optim.ema.map(|_| params.clone());
        std::fs::create_dir_all(dir).map_err(io_err(dir))?;
        let metrics = dir.join(METRICS_FILE);
        fact_nn::params::atomic_write(&metrics, b"").map_err(|e| TrainError::Config {
            path: metrics.display().to_string(),
            message: e.to_string(),
        })?;
        let start = Start {
            rng: ChaCha8Rng::seed_from_u64(config.seed ^ RNG_SALT),
            config,
            policy,
            source,
            device,
            dir: dir.to_path_buf(),
            norm,
            adam: AdamState::zeros(&sizes),
            ema,
            step: 0,
            last_checkpoint: None,
            last_loss: f32::NAN,
        };
        Ok(start.trainer(model, params))
    }

    /// Resume the run in `dir` from its checkpoint. `config` must match the checkpoint's
    /// except for `steps`, `checkpoint_every`, `log_every` and `diag_every`.
    pub fn resume(
        config: TrainConfig,
        source: Arc<dyn SampleSource>,
        dir: &Path,
        device_kind: DeviceKind,
    ) -> Result<Self, TrainError> {
        config.validate()?;
        clean_temps(dir)?;
        let path = dir.join(CHECKPOINT_FILE);
        let mut ck = Checkpoint::read(&path)?;
        let p = path.display().to_string();
        let stored: TrainConfig = meta(&ck.meta, META_TRAIN, &p)?;
        check_resumable(&stored, &config, &p)?;
        let state: TrainState = meta(&ck.meta, META_STATE, &p)?;
        let device = fact_nn::device(device_kind, true);
        let policy = ck.policy.clone();
        let model = ck.model("model.", &device, &path)?;
        let model = match &config.lora {
            Some(_) => freeze_base(model),
            None => model,
        };
        let params = param_values(&model);
        let m = values_for(&model, &mut ck.tensors, "adam.m.", &path)?;
        let v = values_for(&model, &mut ck.tensors, "adam.v.", &path)?;
        let ema = if config.optim.ema.is_some() {
            Some(values_for(&model, &mut ck.tensors, "ema.", &path)?)
        } else {
            None
        };
        let mut rng = ChaCha8Rng::seed_from_u64(state.rng_seed);
        let pos: u128 = state.rng_word_pos.parse().map_err(|_| TrainError::Config {
            path: p.clone(),
            message: format!(
                "{META_STATE}.rng_word_pos is not a number: {:?}",
                state.rng_word_pos
            ),
        })?;
        rng.set_word_pos(pos);
        truncate_metrics(&dir.join(METRICS_FILE), state.step)?;
        let start = Start {
            config,
            policy,
            source,
            device,
            dir: dir.to_path_buf(),
            norm: ck.norm,
            adam: AdamState { m, v },
            ema,
            step: state.step,
            rng,
            last_checkpoint: Some(state.step),
            last_loss: state.last_loss,
        };
        Ok(start.trainer(model, params))
    }

    /// Steps completed.
    pub fn step(&self) -> u64 {
        self.step
    }

    /// The run's config.
    pub fn config(&self) -> &TrainConfig {
        &self.config
    }

    /// The policy config.
    pub fn policy_config(&self) -> &PolicyConfig {
        &self.policy
    }

    /// The run folder.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The checkpoint path.
    pub fn checkpoint_path(&self) -> PathBuf {
        self.dir.join(CHECKPOINT_FILE)
    }

    /// Current weights, host-side, in parameter order.
    pub fn params(&self) -> &[Vec<f32>] {
        &self.params
    }

    /// Normalised actions and validity of a sample.
    fn targets_of(&self, s: &Sample) -> (Vec<f32>, Vec<f32>) {
        let mut a = s.actions.data.clone();
        self.norm.normalize_actions(&mut a);
        let valid = s
            .action_valid
            .iter()
            .map(|&v| f32::from(u8::from(v)))
            .collect();
        (a, valid)
    }

    fn check_sample(&self, s: &Sample, index: usize) -> Result<(), TrainError> {
        let c = &self.policy;
        if s.actions.horizon != c.horizon
            || s.actions.action_dim != c.action_dim
            || s.action_valid.len() != c.horizon
        {
            return Err(TrainError::Config {
                path: self.source.describe(),
                message: format!(
                    "sample {index}: action chunk is {} x {} (valid {}), the policy expects horizon {} x action_dim {}",
                    s.actions.horizon,
                    s.actions.action_dim,
                    s.action_valid.len(),
                    c.horizon,
                    c.action_dim
                ),
            });
        }
        if self.config.localise.is_some() && s.goal_offset.is_none() {
            return Err(TrainError::Config {
                path: self.source.describe(),
                message: format!(
                    "sample {index} has no object place, which localisation co-training (localise) needs: train on datasets recorded by `fact collect` (meta/simulator.json and episode seeds)"
                ),
            });
        }
        Ok(())
    }

    /// Loss (and per-sample losses) and gradients for a subset of the batch; the loss is
    /// the subset's sum divided by `full` so that subset gradients add up to the batch's.
    /// `co_train`: add the localisation loss (when the config asks for it) to what the
    /// gradients are of; the gradient-share diagnostic leaves it out.
    fn loss_and_grads(
        &self,
        model: &PolicyModel,
        samples: &[&Sample],
        seeds: &[u64],
        targets: &FlowTargets,
        full: usize,
        co_train: bool,
    ) -> Result<LossAndGrads, TrainError> {
        let obs: Vec<_> = samples.iter().map(|s| &s.observation).collect();
        let input = prepare_input(&self.policy, &self.norm, &obs, seeds, &self.device)?;
        if self.pretraining() {
            return self.force_pretrain_loss_and_grads(model, &input, targets, full);
        }
        let (_, per_sample, heads) = flow_loss_and_heads(model, &input, targets);
        let loss = per_sample.clone().sum().div_scalar(full as f64);
        let per = fact_nn::to_vec(per_sample.clone().detach());
        let value = fact_nn::to_vec(loss.clone().detach())[0];
        let mut total = loss;
        let mut aux = AuxLosses::default();
        let scalar = |t: &Tensor<1>| fact_nn::to_vec(t.clone().detach())[0];
        if let (Some(weight), Some(pred), true) = (self.config.localise, heads.localised, co_train)
        {
            let goal: Vec<f32> = samples
                .iter()
                .flat_map(|s| {
                    s.goal_offset
                        .unwrap_or([f32::NAN; 3])
                        .map(|v| v / LOCALISE_SCALE_M)
                })
                .collect();
            let goal =
                Tensor::<2>::from_data(TensorData::new(goal, [samples.len(), 3]), &self.device);
            let l = (pred - goal)
                .square()
                .mean_dim(1)
                .sum()
                .div_scalar(full as f64);
            aux.localise = scalar(&l);
            total = total + l.mul_scalar(f64::from(weight));
        }
        if let (Some(weight), Some(pred), true) =
            (self.config.force_aux, heads.force_actions, co_train)
        {
            let l = self.force_action_loss(pred, targets, full);
            aux.force_actions = scalar(&l);
            total = total + l.mul_scalar(f64::from(weight));
        }
        let mut grads = total.backward();
        let g = param_grads(model, &mut grads);
        Ok((value, per, g, aux))
    }

    /// The force action loss of a shard (the config's steps and dimensions), its sum over the
    /// shard's samples divided by `full`, before its weight.
    fn force_action_loss(&self, pred: Tensor<2>, targets: &FlowTargets, full: usize) -> Tensor<1> {
        force_action_error(
            pred,
            targets,
            self.policy.horizon,
            self.config.force_aux_steps,
            self.config.force_aux_dims.as_deref(),
            &self.device,
        )
        .div_scalar(full as f64)
    }

    /// Whether this step is one of the `force_pretrain` steps.
    fn pretraining(&self) -> bool {
        self.config.force_pretrain.is_some_and(|n| self.step < n)
    }

    /// A `force_pretrain` step: the force action loss alone, through the force encoder and
    /// its head (the backbone and the expert do not run), as the loss; no per-sample flow
    /// losses.
    fn force_pretrain_loss_and_grads(
        &self,
        model: &PolicyModel,
        input: &fact_policy::PolicyInput,
        targets: &FlowTargets,
        full: usize,
    ) -> Result<LossAndGrads, TrainError> {
        let force = model.conditioning(input);
        // `validate` makes force_pretrain need force_aux, which builds the head.
        let pred = model
            .force
            .as_ref()
            .and_then(|f| f.predicted_actions(&force))
            .ok_or_else(|| TrainError::Config {
                path: "<trainer>".into(),
                message: "force_pretrain: the policy has no force action head (force_aux with FACT's history builds one)".into(),
            })?;
        let l = self.force_action_loss(pred, targets, full);
        let value = fact_nn::to_vec(l.clone().detach())[0];
        let mut grads = l.backward();
        let g = param_grads(model, &mut grads);
        let aux = AuxLosses {
            localise: 0.0,
            force_actions: value,
        };
        Ok((value, Vec::new(), g, aux))
    }

    /// Loss and gradients of the whole batch, split into `workers` fixed contiguous shards
    /// computed in parallel (one model replica each) and summed in shard order. The split
    /// depends on the config only, so results do not depend on the machine's core count.
    fn batch_loss_and_grads(
        &self,
        samples: &[&Sample],
        seeds: &[u64],
        targets: &FlowTargets,
    ) -> Result<LossAndGrads, TrainError> {
        let b = samples.len();
        let c = &self.policy;
        let w = self.models.len().min(b).max(1);
        let bounds: Vec<(usize, usize)> = (0..w).map(|k| (k * b / w, (k + 1) * b / w)).collect();
        let run = |k: usize| {
            let (lo, hi) = bounds[k];
            let idx: Vec<usize> = (lo..hi).collect();
            let t = targets.subset(&idx, c.horizon, c.action_dim);
            self.loss_and_grads(
                &self.models[k],
                &samples[lo..hi],
                &seeds[lo..hi],
                &t,
                b,
                true,
            )
        };
        let results: Vec<Result<LossAndGrads, TrainError>> = std::thread::scope(|scope| {
            let handles: Vec<_> = (1..w).map(|k| scope.spawn(move || run(k))).collect();
            let mut out = vec![run(0)];
            for h in handles {
                out.push(h.join().unwrap_or_else(|_| {
                    Err(TrainError::Config {
                        path: "<trainer>".into(),
                        message: "a training worker panicked".into(),
                    })
                }));
            }
            out
        });
        let mut loss = 0.0f32;
        let mut aux = AuxLosses::default();
        let mut per_sample = Vec::with_capacity(b);
        let mut grads: Vec<Option<Vec<f32>>> = Vec::new();
        for r in results {
            let (l, p, g, a) = r?;
            loss += l;
            aux.localise += a.localise;
            aux.force_actions += a.force_actions;
            per_sample.extend(p);
            if grads.is_empty() {
                grads = g;
            } else {
                for (acc, gk) in grads.iter_mut().zip(g) {
                    match (acc.as_mut(), gk) {
                        (Some(a), Some(gk)) => a.iter_mut().zip(&gk).for_each(|(x, y)| *x += y),
                        (None, Some(gk)) => *acc = Some(gk),
                        _ => {}
                    }
                }
            }
        }
        Ok((loss, per_sample, grads, aux))
    }

    /// One optimizer step.
    pub fn train_step(&mut self) -> Result<StepReport, TrainError> {
        let c = &self.policy;
        let b = self.config.batch_size;
        let indices: Vec<usize> = (0..b)
            .map(|_| self.rng.random_range(0..self.source.len()))
            .collect();
        let mut samples = Vec::with_capacity(b);
        for &i in &indices {
            let s = self.source.get(i)?;
            self.check_sample(&s, i)?;
            samples.push(s);
        }
        let shift = self.config.image_shift as i64;
        if shift > 0 {
            for s in &mut samples {
                for img in &mut s.observation.images {
                    let dx = self.rng.random_range(-shift..=shift);
                    let dy = self.rng.random_range(-shift..=shift);
                    *img = crate::augment::shift_image(img, dx, dy);
                }
            }
        }
        let mut actions = Vec::with_capacity(b * c.horizon * c.action_dim);
        let mut valid = Vec::with_capacity(b * c.horizon);
        for s in &samples {
            let (a, v) = self.targets_of(s);
            actions.extend(a);
            valid.extend(v);
        }
        let targets = FlowTargets::draw(actions, valid, b, &self.config.schedule, &mut self.rng);
        let refs: Vec<&Sample> = samples.iter().collect();
        // Per-sample seeds of force-to-noise.
        let seeds: Vec<u64> = (0..b).map(|_| self.rng.random::<u64>()).collect();
        let (loss, per_sample, grads, aux) = self.batch_loss_and_grads(&refs, &seeds, &targets)?;
        if !loss.is_finite() {
            return Err(self.non_finite(format!("loss became {loss}")));
        }
        let bins = tau_bins(&targets.tau);
        let diag = self.config.diag_every > 0
            && self.step.is_multiple_of(self.config.diag_every)
            && !self.pretraining();
        let (grad_share, force_grad_share) = if diag {
            let (all, force) = self.grad_shares(&refs, &seeds, &targets, &bins)?;
            (Some(all), force)
        } else {
            (None, None)
        };
        let (bin_loss, tau_share) = bin_losses(&bins, &per_sample);

        let grad_norm = global_norm(&grads);
        if !grad_norm.is_finite() {
            // Nothing is updated: the weights stay those of the last step.
            return Err(self.non_finite(format!("gradient norm became {grad_norm}")));
        }
        let o = &self.config.optim;
        let clip_scale = crate::optim::clip_scale(o, grad_norm);
        // The schedule runs over the pretraining steps, then again over the rest.
        let lr = match self.config.force_pretrain {
            Some(n) if self.step < n => learning_rate(o, self.step, n),
            Some(n) => learning_rate(o, self.step - n, self.config.steps - n),
            None => learning_rate(o, self.step, self.config.steps),
        };
        self.adam
            .step(o, self.step + 1, lr, clip_scale, &mut self.params, &grads);
        if let (Some(ema), Some(decay)) = (self.ema.as_mut(), o.ema) {
            ema_update(ema, &self.params, decay);
        }
        if let Some(what) = self.first_non_finite() {
            return Err(self.non_finite(what));
        }
        // Cloning a module clones tensor handles, not weights.
        for m in &mut self.models {
            *m = set_param_values(m.clone(), &self.params);
        }
        self.step += 1;
        self.last_loss = loss;
        self.interval_steps += 1;
        let elapsed = self.interval_start.elapsed().as_secs_f64();
        let report = StepReport {
            step: self.step,
            loss,
            lr,
            grad_norm,
            steps_per_s: self.interval_steps as f64 / elapsed.max(1e-9),
            bin_loss,
            tau_share,
            grad_share,
            force_grad_share,
            localise_loss: self.config.localise.map(|_| aux.localise),
            force_aux_loss: self.config.force_aux.map(|_| aux.force_actions),
        };
        if self.step.is_multiple_of(self.config.log_every) || diag || self.step == self.config.steps
        {
            self.append_metrics(&report)?;
            self.interval_start = Instant::now();
            self.interval_steps = 0;
        }
        if self.step.is_multiple_of(self.config.checkpoint_every) || self.step == self.config.steps
        {
            self.save()?;
        }
        Ok(report)
    }

    /// The paper's starvation diagnostic, measured: the gradient of the batch loss restricted
    /// to each tau bin, and each bin's share of the summed norms; and the same for the force
    /// path's parameters alone, where the policy has one.
    fn grad_shares(
        &self,
        samples: &[&Sample],
        seeds: &[u64],
        targets: &FlowTargets,
        bins: &[usize],
    ) -> Result<(Vec<f32>, Option<Vec<f32>>), TrainError> {
        let c = &self.policy;
        let b = samples.len();
        let force: Vec<bool> = self.info.iter().map(|p| is_force_param(&p.name)).collect();
        let mut norms = [0.0f64; TAU_BINS];
        let mut force_norms = [0.0f64; TAU_BINS];
        for k in 0..TAU_BINS {
            let idx: Vec<usize> = (0..b).filter(|&i| bins[i] == k).collect();
            if idx.is_empty() {
                continue;
            }
            let sub: Vec<&Sample> = idx.iter().map(|&i| samples[i]).collect();
            let t = targets.subset(&idx, c.horizon, c.action_dim);
            let sub_seeds: Vec<u64> = idx.iter().map(|&i| seeds[i]).collect();
            let (_, _, mut g, _) =
                self.loss_and_grads(&self.models[0], &sub, &sub_seeds, &t, b, false)?;
            norms[k] = global_norm(&g);
            for (grad, is_force) in g.iter_mut().zip(&force) {
                if !is_force {
                    *grad = None;
                }
            }
            force_norms[k] = global_norm(&g);
        }
        let shares = |norms: &[f64; TAU_BINS]| -> Vec<f32> {
            let total: f64 = norms.iter().sum();
            norms
                .iter()
                .map(|n| (n / total.max(1e-30)) as f32)
                .collect()
        };
        // All zero where no sample of the batch reached the force path (the contact gate
        // blocks non-contact samples; zero-initialised gates block the rest at first).
        let has_force = force.iter().any(|&f| f);
        Ok((shares(&norms), has_force.then(|| shares(&force_norms))))
    }

    fn append_metrics(&self, r: &StepReport) -> Result<(), TrainError> {
        append_metrics(&self.dir, r)
    }

    /// Run until `config.steps`, calling `observe` after every step.
    pub fn run(&mut self, observe: &mut dyn FnMut(&StepReport)) -> Result<(), TrainError> {
        while self.step < self.config.steps {
            let r = self.train_step()?;
            observe(&r);
        }
        Ok(())
    }

    /// The error of a non-finite `what` at the coming step, naming the last good checkpoint.
    fn non_finite(&self, what: String) -> TrainError {
        TrainError::NonFinite {
            step: self.step + 1,
            what,
            checkpoint: match self.last_checkpoint {
                Some(s) => format!("{} at step {s}", self.checkpoint_path().display()),
                None => "none written yet".into(),
            },
        }
    }

    /// The first non-finite trained value (weights, Adam moments, EMA), named, or None.
    fn first_non_finite(&self) -> Option<String> {
        let named = [
            ("parameter", &self.params),
            ("Adam first moment of", &self.adam.m),
            ("Adam second moment of", &self.adam.v),
        ];
        let ema = self.ema.as_ref().map(|e| ("EMA of", e));
        for (kind, values) in named.into_iter().chain(ema) {
            for (info, v) in self.info.iter().zip(values.iter()) {
                if let Some(x) = v.iter().find(|x| !x.is_finite()) {
                    return Some(format!("{kind} {} became {x}", info.name));
                }
            }
        }
        None
    }

    /// Write the checkpoint (weights, EMA, optimizer, step, RNG, stats, configs) atomically.
    /// A non-finite value is never written: the checkpoint on disk stays the last good one.
    pub fn save(&mut self) -> Result<(), TrainError> {
        if let Some(what) = self.first_non_finite() {
            return Err(self.non_finite(what));
        }
        let mut extra = Vec::new();
        for (i, info) in self.info.iter().enumerate() {
            extra.push(TensorOut {
                name: format!("adam.m.{}", info.name),
                shape: info.shape.clone(),
                values: &self.adam.m[i],
            });
            extra.push(TensorOut {
                name: format!("adam.v.{}", info.name),
                shape: info.shape.clone(),
                values: &self.adam.v[i],
            });
            if let Some(ema) = &self.ema {
                extra.push(TensorOut {
                    name: format!("ema.{}", info.name),
                    shape: info.shape.clone(),
                    values: &ema[i],
                });
            }
        }
        let state = TrainState {
            step: self.step,
            rng_seed: self.config.seed ^ RNG_SALT,
            rng_word_pos: self.rng.get_word_pos().to_string(),
            last_loss: self.last_loss,
        };
        let mut meta = BTreeMap::new();
        meta.insert(
            META_TRAIN.to_string(),
            serde_json::to_string(&self.config).expect("config serialises"),
        );
        meta.insert(
            META_STATE.to_string(),
            serde_json::to_string(&state).expect("state serialises"),
        );
        if let Some(sim) = &self.simulator {
            meta.insert(META_SIMULATOR.to_string(), sim.clone());
        }
        if let Some(l) = &self.config.lora {
            meta.insert(
                fact_policy::checkpoint::META_LORA.to_string(),
                serde_json::to_string(l).expect("lora config serialises"),
            );
        }
        write_checkpoint(
            &self.checkpoint_path(),
            &self.models[0],
            &self.norm,
            extra,
            meta,
        )?;
        self.last_checkpoint = Some(self.step);
        Ok(())
    }
}

/// The first dataset's recorded simulator settings as JSON text (none for synthetic data, for
/// datasets recorded elsewhere, or where the file cannot be read, which is logged).
fn recorded_simulator(config: &TrainConfig) -> Option<String> {
    let crate::SourceConfig::Lerobot { paths, .. } = &config.source else {
        return None;
    };
    match fact_data::read_simulator(Path::new(paths.first()?)) {
        Ok(v) => v.map(|v| v.to_string()),
        Err(e) => {
            tracing::warn!("the checkpoint will not record the simulator settings: {e}");
            None
        }
    }
}

/// Copy a base checkpoint's weights into `model` (every parameter but the force encoder's
/// must be found with its shape) and return its normalisation statistics.
fn from_base(
    model: PolicyModel,
    path: &Path,
    device: &Device,
) -> Result<(PolicyModel, NormStats), TrainError> {
    let mut ck = Checkpoint::read(path)?;
    let prefix = if ck.has_ema() { "ema." } else { "model." };
    let base = ck.model(prefix, device, path)?.merge_lora();
    let (model, unmatched) = copy_matching(model, &base);
    // New modules: force encoders, and a localisation head for co-training from a base
    // without one.
    if let Some(name) = unmatched
        .iter()
        .find(|n| !is_force_param(n) && !n.starts_with("localise."))
    {
        return Err(TrainError::Config {
            path: path.display().to_string(),
            message: format!(
                "the base checkpoint has no parameter {name} of the right shape: its policy config does not match this run's"
            ),
        });
    }
    tracing::info!(
        "initialised from base {} ({} new parameters: {})",
        path.display(),
        unmatched.len(),
        if unmatched.is_empty() {
            "none".to_string()
        } else {
            unmatched.join(", ")
        }
    );
    Ok((model, ck.norm))
}

/// Add LoRA adapters and freeze the base when the config asks for LoRA.
fn adapt(model: PolicyModel, config: &TrainConfig) -> PolicyModel {
    match &config.lora {
        Some(l) => freeze_base(model.with_lora(l, config.seed ^ 0x10AA_0000_0000_0001)),
        None => model,
    }
}

/// Whether a parameter belongs to the force path (the force method's modules).
fn is_force_param(name: &str) -> bool {
    name.starts_with("force.")
}

/// Freeze everything but LoRA adapters and force modules.
fn freeze_base(model: PolicyModel) -> PolicyModel {
    freeze_except(model, &|name: &str| {
        name.contains(".lora.") || is_force_param(name)
    })
}

/// `workers` replicas of `model` with their own parameter tensors (so that each worker
/// records its own autodiff graph).
fn replicas(model: PolicyModel, params: &[Vec<f32>], workers: usize) -> Vec<PolicyModel> {
    let mut v = Vec::with_capacity(workers.max(1));
    for _ in 1..workers.max(1) {
        v.push(set_param_values(model.clone(), params));
    }
    v.insert(0, model);
    v
}

fn meta<T: serde::de::DeserializeOwned>(
    m: &BTreeMap<String, String>,
    key: &str,
    path: &str,
) -> Result<T, TrainError> {
    let text = m.get(key).ok_or_else(|| TrainError::Config {
        path: path.to_string(),
        message: format!("metadata {key} is missing: not a training checkpoint"),
    })?;
    serde_json::from_str(text).map_err(|e| TrainError::Config {
        path: path.to_string(),
        message: format!("metadata {key}: {e}"),
    })
}

fn check_resumable(
    stored: &TrainConfig,
    given: &TrainConfig,
    path: &str,
) -> Result<(), TrainError> {
    let mut a = serde_json::to_value(stored).expect("serialises");
    let mut b = serde_json::to_value(given).expect("serialises");
    for field in ["steps", "checkpoint_every", "log_every", "diag_every"] {
        a.as_object_mut().map(|o| o.remove(field));
        b.as_object_mut().map(|o| o.remove(field));
    }
    let (ao, bo) = (
        a.as_object().cloned().unwrap_or_default(),
        b.as_object().cloned().unwrap_or_default(),
    );
    for (k, av) in &ao {
        let bv = bo.get(k).cloned().unwrap_or(serde_json::Value::Null);
        if *av != bv {
            return Err(TrainError::ResumeMismatch {
                path: path.to_string(),
                field: k.clone(),
                checkpoint: av.to_string(),
                given: bv.to_string(),
            });
        }
    }
    Ok(())
}

fn truncate_metrics(path: &Path, step: u64) -> Result<(), TrainError> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Ok(());
    };
    let kept: String = text
        .lines()
        .filter(|l| {
            serde_json::from_str::<StepReport>(l)
                .map(|r| r.step <= step)
                .unwrap_or(false)
        })
        .map(|l| format!("{l}\n"))
        .collect();
    fact_nn::params::atomic_write(path, kept.as_bytes()).map_err(|e| TrainError::Config {
        path: path.display().to_string(),
        message: e.to_string(),
    })
}

/// Normalisation statistics from up to `stats_samples` evenly spaced samples.
pub fn compute_stats(
    source: &dyn SampleSource,
    config: &TrainConfig,
    policy: &PolicyConfig,
) -> Result<NormStats, TrainError> {
    let n = source.len().min(config.stats_samples.max(1));
    let mut samples = Vec::with_capacity(n);
    for k in 0..n {
        samples.push(source.get(k * source.len() / n)?);
    }
    Ok(NormStats::from_samples(
        &samples,
        policy.normalization.clone(),
    ))
}

/// Append one line to the metrics file of run folder `dir`.
pub(crate) fn append_metrics(dir: &Path, r: &StepReport) -> Result<(), TrainError> {
    let path = dir.join(METRICS_FILE);
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&path)
        .map_err(io_err(&path))?;
    let line = serde_json::to_string(r).expect("report serialises");
    writeln!(f, "{line}").map_err(io_err(&path))
}

/// Read every line of a metrics file.
pub fn read_metrics(path: &Path) -> Result<Vec<StepReport>, TrainError> {
    let text = std::fs::read_to_string(path).map_err(io_err(path))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            serde_json::from_str(l).map_err(|e| TrainError::Config {
                path: path.display().to_string(),
                message: format!("line {}: {e}", i + 1),
            })
        })
        .collect()
}

/// Remove the run in `dir` (its checkpoint and metrics), so that [`Trainer::new`] may start
/// over there: what `fact train --overwrite` does. Other files are left.
pub fn remove_run(dir: &Path) -> Result<(), TrainError> {
    for name in [CHECKPOINT_FILE, METRICS_FILE] {
        let p = dir.join(name);
        match std::fs::remove_file(&p) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(io_err(&p)(e)),
        }
    }
    Ok(())
}

/// The training step a run's checkpoint was written at (none for a checkpoint without
/// training state, e.g. one written by another tool).
pub fn checkpoint_step(path: &Path) -> Result<Option<u64>, TrainError> {
    let ck = fact_policy::Checkpoint::read(path)?;
    Ok(ck
        .meta
        .get(META_STATE)
        .and_then(|s| serde_json::from_str::<TrainState>(s).ok())
        .map(|s| s.step))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_force_action_error_over_chosen_dimensions_is_their_mean_square() {
        let device = fact_nn::device(fact_nn::DeviceKind::Flex, false);
        // Two samples, horizon 2, 3 action dimensions; the second sample's last step is padding.
        let actions: Vec<f32> = (0..12).map(|k| k as f32 * 0.1).collect();
        let pred: Vec<f32> = (0..12).map(|k| (k * k % 7) as f32 * 0.3).collect();
        let t = FlowTargets {
            actions: actions.clone(),
            valid: vec![1.0, 1.0, 1.0, 0.0],
            noise: vec![0.0; 12],
            tau: vec![0.5; 2],
        };
        let error_in = |steps: Option<usize>, dims: Option<&[usize]>| {
            let p = Tensor::<2>::from_data(TensorData::new(pred.clone(), [2, 6]), &device);
            fact_nn::to_vec(force_action_error(p, &t, 2, steps, dims, &device))[0]
        };
        let error = |dims: Option<&[usize]>| error_in(None, dims);
        // By hand: per sample, the mean square over its valid steps and the chosen dimensions.
        let by_hand_in = |first: usize, dims: &[usize]| {
            let mut total = 0.0f32;
            for (s, steps) in [(0usize, 2usize.min(first)), (1, 1)] {
                let mut sq = 0.0;
                for h in 0..steps {
                    for &d in dims {
                        let k = s * 6 + h * 3 + d;
                        sq += (pred[k] - actions[k]).powi(2);
                    }
                }
                total += sq / (steps * dims.len()) as f32;
            }
            total
        };
        let by_hand = |dims: &[usize]| by_hand_in(2, dims);
        for dims in [&[2usize][..], &[0, 2], &[0, 1, 2]] {
            let (got, want) = (error(Some(dims)), by_hand(dims));
            assert!((got - want).abs() < 1e-5, "{dims:?}: {got} against {want}");
        }
        assert!((error(None) - by_hand(&[0, 1, 2])).abs() < 1e-5);
        // Restricting to one dimension changes the value: the others are left out.
        assert!((error(Some(&[2])) - error(None)).abs() > 1e-3);
        // The first step alone: the first sample's second step is left out too.
        let (got, want) = (error_in(Some(1), Some(&[0, 2])), by_hand_in(1, &[0, 2]));
        assert!((got - want).abs() < 1e-5, "{got} against {want}");
        assert!((got - error(Some(&[0, 2]))).abs() > 1e-3);
    }
}
