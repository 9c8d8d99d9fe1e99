//! Post-training the real pi0.5 / pi0 ([`fact_policy::pi`]) from a LeRobot checkpoint folder
//! on LeRobot datasets, as the paper post-trains pi0.5: LoRA adapters on the Gemma attention
//! and MLP projections, the force method's modules and the action projections trained, the
//! rest frozen, the flow time drawn from the config's schedule (Beta as the reference, or
//! FACT's Logit-Normal).
//!
//! The data goes through LeRobot's own pre-processing: camera frames at their recorded size
//! resized with padding by the model ([`fact_policy::pi::prepare_image`]), the state and the
//! actions normalised with the checkpoint's modes and the *dataset's* statistics (as LeRobot
//! does when it fine-tunes), pi0.5's state written into the prompt. The loss is the flow loss
//! over the dataset's action dimensions (the padding to 32 is left out, as LeRobot truncates
//! it) and the chunk's real steps (fact leaves out the steps past an episode's end, which
//! LeRobot's pi0.5 trains on as copies of the last action).
//!
//! A run folder holds `train_state.safetensors` (the trained values, Adam's moments, the
//! step: a killed run resumes bit for bit), `metrics.jsonl` and, at the end, `policy/`: a
//! LeRobot checkpoint folder with fact's force files ([`fact_policy::pi::PiPolicy::save`]),
//! what `fact serve --checkpoint` serves and `fact eval --checkpoint` evaluates (its
//! `fact.json` records the simulator settings of simulated training data).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use burn::tensor::{Tensor, TensorData};
use fact_core::{SampleSource, WRENCH_DIM, call_seed};
use fact_nn::params::{
    TensorOut, freeze_except, param_info, read_safetensors, set_trainable_values, trainable_grads,
    trainable_values, write_safetensors,
};
use fact_nn::{Device, DeviceKind};
use fact_policy::normalize::{FeatureStats, NormConfig, NormStats};
use fact_policy::pi::{
    NormKind, PiConfig, PiMeta, PiModel, PiPolicy, PiProcessor, load_pi, policy::prefix_len,
    policy::prepare,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::optim::{AdamState, clip_scale, global_norm, learning_rate};
use crate::trainer::{METRICS_FILE, bin_losses, io_err, tau_bins};
use crate::{SourceConfig, StepReport, TrainConfig, TrainError};

/// The run's resumable state.
pub const PI_STATE_FILE: &str = "train_state.safetensors";
/// The post-trained policy's folder inside the run folder.
pub const PI_POLICY_DIR: &str = "policy";
const META_STEP: &str = "fact.step";
const META_CONFIG: &str = "fact.train";
const META_INIT: &str = "fact.init";
/// Salt of the per-step random streams.
const RNG_SALT: u64 = 0x5049_5452_4149_4e31;

/// A post-training run of a pi0.5 / pi0 checkpoint.
pub struct PiTrainer {
    config: TrainConfig,
    init: PathBuf,
    dir: PathBuf,
    c: PiConfig,
    model: PiModel,
    processor: PiProcessor,
    meta: PiMeta,
    wrench_norm: NormStats,
    /// The dataset's statistics in LeRobot's names, for the saved processor.
    stats: BTreeMap<String, Vec<f32>>,
    source: Arc<dyn SampleSource>,
    /// The first dataset's simulator settings (`meta/simulator.json`), for an evaluation to
    /// place objects as in training.
    simulator: Option<serde_json::Value>,
    names: Vec<String>,
    params: Vec<Vec<f32>>,
    adam: AdamState,
    step: u64,
    device: Device,
    last_log: Instant,
    last_log_step: u64,
}

fn bad(path: &str, message: impl Into<String>) -> TrainError {
    TrainError::Config {
        path: path.into(),
        message: message.into(),
    }
}

/// LeRobot's statistics of `values` (rows of `dim`) under `key`: mean, std, min, max and the
/// quantiles, as `meta/stats.json` holds them.
fn lerobot_stats(key: &str, values: &[f32], dim: usize, out: &mut BTreeMap<String, Vec<f32>>) {
    let mut s = fact_data::stats::FloatStats::new(dim);
    s.add(values);
    for (name, v) in s.named() {
        out.insert(
            format!("{key}.{name}"),
            v.into_iter().map(|x| x as f32).collect(),
        );
    }
}

impl PiTrainer {
    /// Start (or, with `resume`, continue) post-training checkpoint folder `init` on the
    /// config's LeRobot datasets, the run in `dir`.
    pub fn new(
        config: TrainConfig,
        init: &Path,
        dir: &Path,
        kind: DeviceKind,
        resume: bool,
    ) -> Result<Self, TrainError> {
        let SourceConfig::Lerobot { paths, features } = &config.source else {
            return Err(bad(
                "source",
                "a pi0.5 / pi0 checkpoint post-trains on LeRobot datasets: set [source] kind = \"lerobot\"",
            ));
        };
        let Some(lora) = config.lora.clone() else {
            return Err(bad(
                "lora",
                "a pi0.5 / pi0 checkpoint is post-trained with LoRA, as in the paper: pass --lora R",
            ));
        };
        for (field, set) in [
            ("localise", config.localise.is_some()),
            ("force_aux", config.force_aux.is_some()),
            ("force_pretrain", config.force_pretrain.is_some()),
            ("init_vision", config.init_vision.is_some()),
            ("image_shift", config.image_shift != 0),
        ] {
            if set {
                return Err(bad(
                    field,
                    "is a setting of fact's own policy; the pi0.5 / pi0 post-training does not use it",
                ));
            }
        }
        if config.batch_size == 0 {
            return Err(bad("batch_size", "must be at least 1"));
        }
        let force = config.policy_config()?.force;
        let device = fact_nn::device(kind, true);
        let ck = load_pi(init, &device)?;
        let c = ck.config.clone();
        let base_processor = PiProcessor::load(init)?;
        let datasets = crate::open_datasets(
            paths,
            features,
            None,
            None,
            force.enabled().then(|| force.label()).as_deref(),
        )?;
        let first = &datasets[0];
        let simulator = first
            .simulator()
            .map_err(|e| bad(&paths[0], e.to_string()))?;
        let (state_dim, action_dim) = (first.state_dim(), first.action_dim());
        for (d, p) in datasets.iter().zip(paths) {
            if (d.state_dim(), d.action_dim(), d.cameras())
                != (state_dim, action_dim, first.cameras())
            {
                return Err(bad(
                    p,
                    format!(
                        "state {}, action {} and {} cameras, where {} has {state_dim}, {action_dim} and {}",
                        d.state_dim(),
                        d.action_dim(),
                        d.cameras(),
                        paths[0],
                        first.cameras()
                    ),
                ));
            }
        }
        if action_dim > c.action_dim || c.state_dim.is_some_and(|sd| state_dim > sd) {
            return Err(bad(
                &paths[0],
                format!(
                    "state {state_dim} and action {action_dim} wide: the model pads to {:?} and {}",
                    c.state_dim, c.action_dim
                ),
            ));
        }
        // Statistics over every frame, as LeRobot's `meta/stats.json`.
        let mut stats = BTreeMap::new();
        let rows = |f: &dyn Fn(&fact_data::Dataset, usize) -> Vec<f32>| -> Vec<f32> {
            datasets
                .iter()
                .flat_map(|d| (0..d.len()).flat_map(move |i| f(d, i)))
                .collect()
        };
        lerobot_stats(
            "observation.state",
            &rows(&|d, i| d.state(i).to_vec()),
            state_dim,
            &mut stats,
        );
        lerobot_stats(
            "action",
            &rows(&|d, i| d.action(i).to_vec()),
            action_dim,
            &mut stats,
        );
        let processor = base_processor.with_stats(&stats)?;
        let norm = NormConfig::default();
        let wrench = if force.enabled() {
            FeatureStats::from_rows(&rows(&|d, i| d.wrench(i).to_vec()), WRENCH_DIM)
        } else {
            FeatureStats::identity(WRENCH_DIM)
        };
        let meta = PiMeta {
            cameras: first
                .mapping()
                .cameras
                .iter()
                .map(|c| c.key.clone())
                .collect(),
            state_dim,
            action_dim,
            force: force.clone(),
            wrench_mode: norm.wrench,
            wrench,
            notes: serde_json::Value::Null,
        };
        let wrench_norm = meta.wrench_norm();
        let n = prefix_len(&c, meta.cameras.len(), &processor);
        let model = ck
            .model
            .with_force(&c, &force, n, config.seed)?
            .with_lora(&lora, config.seed.wrapping_add(1));
        let model = freeze_except(model, &PiModel::post_training_trainable);
        let names: Vec<String> = param_info(&model)
            .into_iter()
            .filter(|p| p.trainable)
            .map(|p| p.name)
            .collect();
        let params = trainable_values(&model);
        let source: Arc<dyn SampleSource> =
            Arc::new(fact_data::LeRobotSource::new(datasets, c.chunk));
        if source.is_empty() {
            return Err(bad(&paths[0], "the datasets hold no frame"));
        }
        let mut t = Self {
            adam: AdamState::zeros(&params.iter().map(Vec::len).collect::<Vec<_>>()),
            config,
            init: init.to_path_buf(),
            dir: dir.to_path_buf(),
            c,
            model,
            processor,
            meta,
            wrench_norm,
            stats,
            source,
            simulator,
            names,
            params,
            step: 0,
            device,
            last_log: Instant::now(),
            last_log_step: 0,
        };
        let state = dir.join(PI_STATE_FILE);
        if resume {
            t.restore(&state)?;
        } else if state.exists() {
            let step = read_safetensors(&state)
                .ok()
                .and_then(|(_, m)| m.get(META_STEP).cloned())
                .unwrap_or_else(|| "?".into());
            return Err(TrainError::Exists {
                path: state.display().to_string(),
                step,
            });
        } else {
            std::fs::create_dir_all(dir).map_err(io_err(dir))?;
            let metrics = dir.join(METRICS_FILE);
            fact_core::atomic_write(&metrics, b"").map_err(io_err(&metrics))?;
        }
        Ok(t)
    }

    /// Steps completed.
    pub fn step(&self) -> u64 {
        self.step
    }

    /// The samples it trains on.
    pub fn source(&self) -> &Arc<dyn SampleSource> {
        &self.source
    }

    /// The training config.
    pub fn config(&self) -> &TrainConfig {
        &self.config
    }

    /// The config as the state file records it: what must match for a resume (the step count
    /// and the logging and checkpoint intervals may change).
    fn config_key(&self) -> String {
        let mut c = self.config.clone();
        c.steps = 0;
        c.checkpoint_every = 0;
        c.log_every = 0;
        c.diag_every = 0;
        serde_json::to_string(&c).expect("the config serialises")
    }

    fn restore(&mut self, path: &Path) -> Result<(), TrainError> {
        let (mut t, meta) = read_safetensors(path)?;
        let p = path.display().to_string();
        let field = |k: &str| {
            meta.get(k)
                .cloned()
                .ok_or_else(|| bad(&p, format!("no {k}")))
        };
        let given = self.config_key();
        let stored = field(META_CONFIG)?;
        if stored != given {
            return Err(TrainError::ResumeMismatch {
                path: p,
                field: "the training config".into(),
                checkpoint: stored,
                given,
            });
        }
        let init = field(META_INIT)?;
        if init != self.init.display().to_string() {
            return Err(TrainError::ResumeMismatch {
                path: p,
                field: "init".into(),
                checkpoint: init,
                given: self.init.display().to_string(),
            });
        }
        self.step = field(META_STEP)?
            .parse()
            .map_err(|e| bad(&p, format!("{META_STEP}: {e}")))?;
        let mut take = |name: String, n: usize| -> Result<Vec<f32>, TrainError> {
            let v = t
                .remove(&name)
                .ok_or_else(|| bad(&p, format!("no tensor {name}")))?;
            if v.values.len() != n {
                return Err(bad(
                    &p,
                    format!("{name}: {} values, expected {n}", v.values.len()),
                ));
            }
            Ok(v.values)
        };
        for (i, name) in self.names.iter().enumerate() {
            let n = self.params[i].len();
            self.params[i] = take(format!("param.{name}"), n)?;
            self.adam.m[i] = take(format!("adam.m.{name}"), n)?;
            self.adam.v[i] = take(format!("adam.v.{name}"), n)?;
        }
        self.model = set_trainable_values(self.model.clone(), &self.params);
        // The metrics of steps after the state's are dropped: they are trained again.
        let metrics = self.dir.join(METRICS_FILE);
        let kept: String = match crate::read_metrics(&metrics) {
            Ok(m) => m
                .iter()
                .filter(|r| r.step <= self.step)
                .map(|r| serde_json::to_string(r).expect("a report serialises") + "\n")
                .collect(),
            Err(_) => String::new(),
        };
        fact_core::atomic_write(&metrics, kept.as_bytes()).map_err(io_err(&metrics))?;
        self.last_log_step = self.step;
        Ok(())
    }

    /// The error of a non-finite `what` at `step`, naming the last good state file (none
    /// before the first is written: a non-finite value is never written).
    fn non_finite(&self, step: u64, what: String) -> TrainError {
        let path = self.dir.join(PI_STATE_FILE);
        TrainError::NonFinite {
            step,
            what,
            checkpoint: if path.exists() {
                path.display().to_string()
            } else {
                "none written yet".into()
            },
        }
    }

    /// Write the resumable state atomically.
    pub fn save_state(&self) -> Result<(), TrainError> {
        let mut t = Vec::with_capacity(3 * self.names.len());
        for (i, name) in self.names.iter().enumerate() {
            for (kind, v) in [
                ("param", &self.params[i]),
                ("adam.m", &self.adam.m[i]),
                ("adam.v", &self.adam.v[i]),
            ] {
                if let Some(x) = v.iter().find(|x| !x.is_finite()) {
                    return Err(self.non_finite(self.step, format!("{kind} {name} became {x}")));
                }
                t.push(TensorOut {
                    name: format!("{kind}.{name}"),
                    shape: vec![v.len()],
                    values: v,
                });
            }
        }
        let meta = BTreeMap::from([
            (META_STEP.to_string(), self.step.to_string()),
            (META_CONFIG.to_string(), self.config_key()),
            (META_INIT.to_string(), self.init.display().to_string()),
        ]);
        Ok(write_safetensors(&self.dir.join(PI_STATE_FILE), &t, &meta)?)
    }

    /// One optimiser step on a batch drawn from the step's own random stream.
    pub fn train_step(&mut self) -> Result<StepReport, TrainError> {
        let (b, c) = (self.config.batch_size, &self.c);
        let (h, a, ad) = (c.chunk, c.action_dim, self.meta.action_dim);
        let mut rng = ChaCha8Rng::seed_from_u64(call_seed(self.config.seed ^ RNG_SALT, self.step));
        let n = self.source.len();
        let samples = (0..b)
            .map(|_| self.source.get(rng.random_range(0..n)))
            .collect::<Result<Vec<_>, _>>()?;
        let refs: Vec<&fact_core::Observation> = samples.iter().map(|s| &s.observation).collect();
        let mut input = prepare(
            c,
            &self.processor,
            &self.meta,
            &self.wrench_norm,
            &refs,
            rng.random(),
            &self.device,
        )?;
        let tau: Vec<f32> = (0..b)
            .map(|_| self.config.schedule.sample(&mut rng) as f32)
            .collect();
        // The method's flow-time gate: below it, the contact gate keeps the force path out.
        if let (Some(spec), Some(w)) = (self.meta.force.method.spec(), input.force.as_mut()) {
            let gate = spec.tau_gate();
            for (flag, t) in w.contact.iter_mut().zip(&tau) {
                if *t < gate {
                    *flag = 0.0;
                }
            }
        }
        let mut actions = vec![0.0f32; b * h * a];
        let mut mask = vec![0.0f32; b * h * a];
        for (i, s) in samples.iter().enumerate() {
            for k in 0..h {
                let row = s.actions.step(k);
                let row = if self.processor.action.kind == NormKind::Identity {
                    row.to_vec()
                } else {
                    self.processor.action.normalize(row)
                };
                let at = (i * h + k) * a;
                actions[at..at + ad].copy_from_slice(&row);
                if s.action_valid[k] {
                    mask[at..at + ad].iter_mut().for_each(|m| *m = 1.0);
                }
            }
        }
        let counts: Vec<f32> = mask
            .chunks(h * a)
            .map(|m| m.iter().sum::<f32>().max(1.0))
            .collect();
        let noise: Vec<f32> = (0..b * h * a)
            .map(|_| StandardNormal.sample(&mut rng))
            .collect();
        let t3 = |v: Vec<f32>| Tensor::<3>::from_data(TensorData::new(v, [b, h, a]), &self.device);
        let (_, err) = self.model.loss(c, &input, t3(actions), t3(noise), &tau)?;
        let per_sample = (err * t3(mask)).sum_dim(2).sum_dim(1).reshape([b])
            / Tensor::<1>::from_data(TensorData::new(counts, [b]), &self.device);
        let per_host = fact_nn::to_vec(per_sample.clone());
        let loss = per_sample.mean();
        let loss_value = per_host.iter().sum::<f32>() / b as f32;
        if !loss_value.is_finite() {
            return Err(self.non_finite(self.step + 1, format!("loss became {loss_value}")));
        }
        let mut grads = loss.backward();
        let g = trainable_grads(&self.model, &mut grads);
        let grad_norm = global_norm(&g);
        if !grad_norm.is_finite() {
            return Err(self.non_finite(self.step + 1, format!("gradient norm became {grad_norm}")));
        }
        let o = &self.config.optim;
        let lr = learning_rate(o, self.step, self.config.steps);
        self.adam.step(
            o,
            self.step + 1,
            lr,
            clip_scale(o, grad_norm),
            &mut self.params,
            &g,
        );
        self.model = set_trainable_values(self.model.clone(), &self.params);
        self.step += 1;
        let (bin_loss, tau_share) = bin_losses(&tau_bins(&tau), &per_host);
        let elapsed = self.last_log.elapsed().as_secs_f64().max(1e-9);
        let report = StepReport {
            step: self.step,
            loss: loss_value,
            lr,
            grad_norm,
            steps_per_s: (self.step - self.last_log_step) as f64 / elapsed,
            bin_loss,
            tau_share,
            grad_share: None,
            force_grad_share: None,
            localise_loss: None,
            force_aux_loss: None,
        };
        let last = self.step == self.config.steps;
        if last || (self.config.log_every > 0 && self.step.is_multiple_of(self.config.log_every)) {
            crate::trainer::append_metrics(&self.dir, &report)?;
            self.last_log = Instant::now();
            self.last_log_step = self.step;
        }
        if last
            || (self.config.checkpoint_every > 0
                && self.step.is_multiple_of(self.config.checkpoint_every))
        {
            self.save_state()?;
        }
        Ok(report)
    }

    /// Train until the config's steps, calling `observe` after every step.
    pub fn run(&mut self, observe: &mut dyn FnMut(&StepReport)) -> Result<(), TrainError> {
        while self.step < self.config.steps {
            let r = self.train_step()?;
            observe(&r);
        }
        Ok(())
    }

    /// The policy as trained so far (adapters merged).
    pub fn policy(&self) -> Result<PiPolicy, TrainError> {
        let model = freeze_except(self.model.clone(), &|_| false);
        Ok(PiPolicy::new(
            self.c.clone(),
            model,
            self.processor.clone(),
            self.meta.clone(),
            &self.init,
            &self.device,
        )?)
    }

    /// Write the post-trained policy to `<run>/policy/` (a LeRobot checkpoint folder with
    /// fact's force files) and return the folder.
    pub fn export(&self) -> Result<PathBuf, TrainError> {
        let out = self.dir.join(PI_POLICY_DIR);
        let notes = serde_json::json!({
            "base": self.init.display().to_string(),
            "steps": self.step,
            "schedule": self.config.schedule.label(),
            "lora": self.config.lora,
            "train": self.config,
            "simulator": self.simulator,
        });
        self.policy()?
            .save(&out, Some(&self.stats), notes)
            .map_err(TrainError::from)?;
        Ok(out)
    }
}
