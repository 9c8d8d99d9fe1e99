//! `fact probe localise`: can an image encoder tell where the object is, from the data a
//! policy would be trained on? The encoder (the policy's CNN and its token head, as configured)
//! and a small MLP on its tokens are trained to regress the offset from the tool centre point to
//! the object's entry point (what the policy's relative actions must cover) from both cameras,
//! on the first episodes of a dataset recorded over a workspace; the error is measured on the
//! held-out last episodes. Minutes on 2 cores, where a policy trained to tell the same takes an
//! hour: the cheap check before a long run that the images can carry the object's place.

use std::path::PathBuf;

use burn::module::Module;
use burn::tensor::activation::relu;
use fact_core::{Image, TaskId};
use fact_data::Dataset;
use fact_nn::params::{param_grads, param_values, set_param_values};
use fact_nn::{Init, Linear, Tensor, TensorData};
use fact_policy::backbone::Backbone;
use fact_policy::{AttentionConfig, ImageEncoder, ImageHead, PolicyConfig};
use fact_sim::{Env, EnvConfig};
use fact_train::OptimConfig;
use fact_train::optim::{AdamState, global_norm, learning_rate};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::{Context, Result};

/// Targets are divided by this (mm) for the regression.
const TARGET_SCALE_MM: f32 = 100.0;
/// Frames whose true horizontal distance is below this (mm) are "near": the last centimetres,
/// where the wrist camera must take over.
const NEAR_MM: f64 = 20.0;

/// The probe's settings (`fact probe localise`'s flags; a protocol's encoder pretraining).
#[derive(Debug, Clone)]
pub struct ProbeConfig {
    /// LeRobot datasets recorded by `fact collect` over a workspace (their episodes' seeds and
    /// `meta/simulator.json` give each episode's object place), one encoder for all of them;
    /// each dataset's last episodes are held out.
    pub dataset: Vec<PathBuf>,
    /// Image encoder after the CNN.
    pub encoder: ImageEncoder,
    /// Keypoints per camera (keypoints encoder).
    pub keypoints: usize,
    /// Add x, y coordinate channels to the images (CoordConv).
    pub coords: bool,
    /// Random-shift augmentation of the training images (pixels).
    pub image_shift: usize,
    /// Optimizer steps.
    pub steps: u64,
    /// Frames per step.
    pub batch_size: usize,
    /// Use every n-th frame of each episode.
    pub every: usize,
    /// Share of the episodes (the last ones) held out for measuring.
    pub held_out: f64,
    /// Seed of the weights and the batches.
    pub seed: u64,
    /// Start the encoder from this policy checkpoint's (its EMA weights when it has them).
    pub from: Option<PathBuf>,
    /// Train only the MLP on the encoder's tokens, the encoder kept as it starts.
    pub frozen: bool,
    /// Save the trained image encoder here (safetensors).
    pub save_encoder: Option<PathBuf>,
    /// Compute device.
    pub device: fact_nn::DeviceKind,
}

/// Errors over a set of frames (mm).
#[derive(Debug, Clone, Serialize)]
pub struct Errors {
    /// Frames.
    pub frames: usize,
    /// Median horizontal (x, y) error.
    pub median_xy_mm: f64,
    /// 90th percentile of the horizontal error.
    pub p90_xy_mm: f64,
    /// Median vertical error.
    pub median_z_mm: f64,
}

/// What `fact probe localise` measures.
#[derive(Debug, Clone, Serialize)]
pub struct LocaliseProbe {
    /// The datasets.
    pub dataset: String,
    /// Their tasks.
    pub task: String,
    /// Object placement area (m, x and y).
    pub workspace: [f64; 2],
    /// Image side (pixels).
    pub image_size: usize,
    /// The encoder probed.
    pub vision: ImageHead,
    /// The checkpoint the encoder started from (none: random).
    pub from: Option<String>,
    /// Whether the encoder was kept as it started (only the MLP trained).
    pub frozen: bool,
    /// Random shift of the training images (pixels).
    pub image_shift: usize,
    /// Training steps, frames per step.
    pub steps: u64,
    /// Frames per step.
    pub batch_size: usize,
    /// Episodes trained on and held out.
    pub episodes: [usize; 2],
    /// Parameters trained (encoder and head).
    pub parameters: usize,
    /// Wall time of the training (s).
    pub train_s: f64,
    /// Held-out frames: all of them, the first frame of each episode (where the object is,
    /// seen from the start), those farther than 20 mm horizontally from the object (the
    /// approach) and those within 20 mm (the last centimetres), then the training frames (how
    /// well it fits).
    pub rows: Vec<Row>,
}

/// The probe's errors on a set of frames beside a blind guess's.
#[derive(Debug, Clone, Serialize)]
pub struct Row {
    /// Which frames.
    pub frames: &'static str,
    /// The probe's errors.
    pub probe: Errors,
    /// The errors of answering the training frames' mean offset: what an encoder that sees
    /// nothing gets.
    pub blind: Errors,
}

/// The probed model: the policy's image encoder, then an MLP on all its tokens.
#[derive(Module, Debug)]
struct Probe {
    backbone: Backbone,
    hidden: Linear,
    out: Linear,
}

impl Probe {
    fn forward(&self, c: &PolicyConfig, images: Tensor<4>) -> Tensor<2> {
        let tokens = self.backbone.image_tokens(c, images);
        let [b, t, d] = tokens.dims();
        let h = relu(self.hidden.forward(tokens.reshape([b, t * d])));
        self.out.forward(h)
    }
}

/// One frame: both cameras' pixels and the offset to the object (mm).
struct Item {
    images: Vec<Image>,
    target: [f32; 3],
    /// The episode's first frame.
    first: bool,
}

impl Item {
    fn near(&self) -> bool {
        let t = self.target;
        (((t[0] * t[0] + t[1] * t[1]) as f64).sqrt()) < NEAR_MM
    }
}

/// The `q` quantile of `v` (the project's one definition, [`fact_core::quantile_sorted`]);
/// NaN (JSON null) for no values.
fn quantile(mut v: Vec<f32>, q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f32::total_cmp);
    fact_core::quantile_sorted(&v, q)
}

fn errors(pairs: &[([f32; 3], [f32; 3])]) -> Errors {
    let xy: Vec<f32> = pairs
        .iter()
        .map(|(p, t)| ((p[0] - t[0]).powi(2) + (p[1] - t[1]).powi(2)).sqrt())
        .collect();
    let z: Vec<f32> = pairs.iter().map(|(p, t)| (p[2] - t[2]).abs()).collect();
    Errors {
        frames: pairs.len(),
        median_xy_mm: quantile(xy.clone(), 0.5),
        p90_xy_mm: quantile(xy, 0.9),
        median_z_mm: quantile(z, 0.5),
    }
}

/// The task of `dataset` and the entry point (world frame, m) of the object each episode's
/// seed placed, in episode order: the simulator `env` reset for every seed.
pub fn episode_goals(dataset: &Dataset, env: &EnvConfig) -> Result<(TaskId, Vec<[f64; 3]>)> {
    let root = dataset.root().display().to_string();
    let first = dataset
        .episodes()
        .first()
        .with_context(|| format!("{root}: no episodes"))?;
    let task = TaskId::from_instruction(&first.task).with_context(|| {
        format!(
            "{root}: episode 0's task {:?} is none of fact's",
            first.task
        )
    })?;
    let mut sim = Env::new(
        task,
        EnvConfig {
            cameras: false,
            ..env.clone()
        },
    )?;
    let mut goals = Vec::with_capacity(dataset.episodes().len());
    for ep in dataset.episodes() {
        let seed = ep.seed.with_context(|| {
            format!(
                "{root}: episode {} records no simulator seed (meta/episodes has no `seed`)",
                ep.index
            )
        })?;
        if ep.task != first.task {
            bail!(
                "{root}: episode {} is another task ({:?})",
                ep.index,
                ep.task
            );
        }
        sim.reset(seed)?;
        goals.push(sim.goal().context("a reset episode has a goal")?.entry);
    }
    Ok((task, goals))
}

/// [`episode_goals`] of a dataset recorded by `fact collect`, with the simulator settings it
/// recorded (`meta/simulator.json`): the objects' places for localisation co-training.
pub fn recorded_goals(dataset: &Dataset) -> Result<Vec<[f64; 3]>> {
    let root = dataset.root();
    let env = crate::collect::recorded_env(root)?.with_context(|| {
        format!(
            "{}: no meta/simulator.json, so the objects' places are unknown (record it with `fact collect`)",
            root.display()
        )
    })?;
    Ok(episode_goals(dataset, &env)?.1)
}

/// The frames of `dataset`, every `every`-th of each episode, with each episode's offsets from
/// the tool centre point to the entry point of the object its seed placed; grouped by episode.
fn load(dataset: &Dataset, env: &EnvConfig, every: usize) -> Result<(TaskId, Vec<Vec<Item>>)> {
    let root = dataset.root().display().to_string();
    let (task, goals) = episode_goals(dataset, env)?;
    let mut out = Vec::new();
    for (ep, entry) in dataset.episodes().iter().zip(goals) {
        let mut items = Vec::new();
        for f in ep.frames.clone().step_by(every) {
            let s = dataset.state(f);
            let mut images = Vec::new();
            for cam in 0..dataset.cameras() {
                let what = format!("{root}: frame {f}, camera {cam}");
                images.push(fact_data::decode_png(dataset.png(cam, f), &what)?);
            }
            let target = [0, 1, 2].map(|k| 1e3 * (entry[k] as f32 - s[k]));
            items.push(Item {
                images,
                target,
                first: f == ep.frames.start,
            });
        }
        out.push(items);
    }
    Ok((task, out))
}

/// One dataset's frames, grouped by episode, and what they were recorded with.
struct Loaded {
    root: String,
    task: TaskId,
    episodes: Vec<Vec<Item>>,
    env: EnvConfig,
    size: usize,
}

/// The images of `batch`, each camera shifted by the given pixels, as `(n * cameras, 3, s, s)`.
fn image_tensor(
    batch: &[&Item],
    shifts: &[(i64, i64)],
    size: usize,
    device: &fact_nn::Device,
) -> Tensor<4> {
    let cams = batch.first().map_or(0, |i| i.images.len());
    let mut v = Vec::with_capacity(batch.len() * cams * 3 * size * size);
    for (i, item) in batch.iter().enumerate() {
        for (k, img) in item.images.iter().enumerate() {
            match shifts.get(i * cams + k) {
                Some(&(dx, dy)) if dx != 0 || dy != 0 => fact_policy::push_image(
                    &fact_train::augment::shift_image(img, dx, dy),
                    size,
                    &mut v,
                ),
                _ => fact_policy::push_image(img, size, &mut v),
            }
        }
    }
    Tensor::<1>::from_data(
        TensorData::new(v, [batch.len() * cams * 3 * size * size]),
        device,
    )
    .reshape([batch.len() * cams, 3, size, size])
}

fn predict(
    model: &Probe,
    c: &PolicyConfig,
    items: &[&Item],
    device: &fact_nn::Device,
) -> Vec<([f32; 3], [f32; 3])> {
    let mut out = Vec::with_capacity(items.len());
    for chunk in items.chunks(64) {
        let p = fact_nn::to_vec(
            model
                .forward(c, image_tensor(chunk, &[], c.vision.image_size, device))
                .detach(),
        );
        for (k, item) in chunk.iter().enumerate() {
            let pred = [0, 1, 2].map(|j| p[3 * k + j] * TARGET_SCALE_MM);
            out.push((pred, item.target));
        }
    }
    out
}

/// Train the probe on the image encoder of `policy` (its CNN and widths; the image size comes
/// from the data, the token head from `a`) and measure it.
pub fn probe_localise(a: &ProbeConfig, policy: &PolicyConfig) -> Result<LocaliseProbe> {
    if a.steps == 0 || a.batch_size == 0 || a.every == 0 {
        bail!("--steps, --batch-size and --every must be at least 1");
    }
    if !(a.held_out > 0.0 && a.held_out < 1.0) {
        bail!("--held-out must be between 0 and 1, got {}", a.held_out);
    }
    let mut train: Vec<&Item> = Vec::new();
    let mut test: Vec<&Item> = Vec::new();
    let mut loaded: Vec<Loaded> = Vec::new();
    for path in &a.dataset {
        let dataset = Dataset::open(path)?;
        let root = path.display().to_string();
        let env = crate::collect::recorded_env(path)?.with_context(|| {
            format!("{root}: no meta/simulator.json, so the objects' places are unknown (record it with `fact collect`)")
        })?;
        let (task, episodes) = load(&dataset, &env, a.every)?;
        let n = episodes.len();
        if n < 2 {
            bail!("{root}: needs at least 2 episodes, has {n}");
        }
        let [size, _] = dataset.mapping().cameras[0].shape;
        if let Some(first) = loaded.first()
            && (size != first.size || env.workspace.size != first.env.workspace.size)
        {
            bail!(
                "{root}: {size} px over {:?} m, where {} has {} px over {:?} m: one encoder is probed on one image size and area",
                env.workspace.size,
                first.root,
                first.size,
                first.env.workspace.size
            );
        }
        loaded.push(Loaded {
            root,
            task,
            episodes,
            env,
            size,
        });
    }
    let mut train_eps = 0;
    let mut test_eps = 0;
    for l in &loaded {
        let n = l.episodes.len();
        let test_n = ((n as f64 * a.held_out).round() as usize).clamp(1, n - 1);
        let (tr, te) = l.episodes.split_at(n - test_n);
        train.extend(tr.iter().flatten());
        test.extend(te.iter().flatten());
        train_eps += tr.len();
        test_eps += te.len();
    }
    let (env, size) = (loaded[0].env.clone(), loaded[0].size);
    let root = loaded
        .iter()
        .map(|l| l.root.as_str())
        .collect::<Vec<_>>()
        .join(", ");
    let tasks = loaded
        .iter()
        .map(|l| l.task.name())
        .collect::<Vec<_>>()
        .join(", ");

    let mut c = policy.clone();
    c.vision.image_size = size;
    c.vision.set_head(&ImageHead {
        encoder: a.encoder,
        keypoints: a.keypoints,
        coords: a.coords,
    });
    c.validate()?;
    if a.image_shift >= size {
        bail!(
            "--image-shift must be below the image size {size}, got {}",
            a.image_shift
        );
    }
    let device = fact_nn::device(a.device, true);
    let mut init = Init::new(a.seed, &device);
    let width = c.vision.cameras * c.vision.tokens() * c.backbone.width;
    let mut backbone = Backbone::new(
        &mut init,
        &PolicyConfig {
            attention: AttentionConfig {
                layers: 0,
                ..c.attention.clone()
            },
            ..c.clone()
        },
    );
    if let Some(path) = &a.from {
        let mut ck = fact_policy::Checkpoint::read(path)?;
        let (theirs, ours) = (
            fact_policy::EncoderSpec::of(&ck.policy),
            fact_policy::EncoderSpec::of(&c),
        );
        if theirs != ours {
            bail!(
                "{}: its image encoder is {}, the probe's (from the data and the flags) {}",
                path.display(),
                serde_json::to_string(&theirs)?,
                serde_json::to_string(&ours)?
            );
        }
        let prefix = if ck.has_ema() { "ema." } else { "model." };
        let policy = ck.model(prefix, &device, path)?.merge_lora();
        backbone = fact_nn::params::copy_matching(backbone, &policy.backbone).0;
    }
    if a.frozen {
        backbone = fact_nn::params::freeze_except(backbone, &|_| false);
    }
    let model = Probe {
        backbone,
        hidden: Linear::new(&mut init, width, 128, true),
        out: Linear::new(&mut init, 128, 3, true),
    };
    let mut params = param_values(&model);
    let mut model = model;
    let sizes: Vec<usize> = params.iter().map(Vec::len).collect();
    let mut adam = AdamState::zeros(&sizes);
    let optim = OptimConfig {
        lr: 1e-3,
        ..OptimConfig::default()
    };
    let mut rng = ChaCha8Rng::seed_from_u64(a.seed);
    let shift = a.image_shift as i64;
    let pb = crate::collect::bar(a.steps, &format!("probe localise {}", a.encoder));
    let started = std::time::Instant::now();
    let mut trained = 0;
    for step in 0..a.steps {
        let batch: Vec<&Item> = (0..a.batch_size)
            .map(|_| train[rng.random_range(0..train.len())])
            .collect();
        let shifts: Vec<(i64, i64)> = (0..batch.len() * c.vision.cameras)
            .map(|_| {
                if shift > 0 {
                    (
                        rng.random_range(-shift..=shift),
                        rng.random_range(-shift..=shift),
                    )
                } else {
                    (0, 0)
                }
            })
            .collect();
        let target: Vec<f32> = batch
            .iter()
            .flat_map(|i| i.target.map(|v| v / TARGET_SCALE_MM))
            .collect();
        let target = Tensor::<1>::from_data(TensorData::new(target, [batch.len() * 3]), &device)
            .reshape([batch.len(), 3]);
        let pred = model.forward(&c, image_tensor(&batch, &shifts, size, &device));
        let loss = (pred - target).powi_scalar(2).mean();
        let mut grads = loss.backward();
        let g = param_grads(&model, &mut grads);
        let norm = global_norm(&g);
        let clip = if norm > optim.grad_clip {
            optim.grad_clip / (norm + 1e-6)
        } else {
            1.0
        };
        adam.step(
            &optim,
            step + 1,
            learning_rate(&optim, step, a.steps),
            clip,
            &mut params,
            &g,
        );
        model = set_param_values(model, &params);
        if step == 0 {
            // The parameters the probe's loss reaches (the text and state embeddings do not).
            trained = g.iter().flatten().map(Vec::len).sum();
        }
        pb.inc(1);
    }
    pb.finish_and_clear();
    let train_s = started.elapsed().as_secs_f64();

    let mean =
        [0, 1, 2].map(|k| train.iter().map(|i| i.target[k]).sum::<f32>() / train.len() as f32);
    let held = predict(&model, &c, &test, &device);
    let fit = predict(&model, &c, &train, &device);
    let row = |frames: &'static str,
               pred: &[([f32; 3], [f32; 3])],
               items: &[&Item],
               keep: &dyn Fn(&Item) -> bool| {
        let chosen: Vec<usize> = (0..items.len()).filter(|&k| keep(items[k])).collect();
        Row {
            frames,
            probe: errors(&chosen.iter().map(|&k| pred[k]).collect::<Vec<_>>()),
            blind: errors(
                &chosen
                    .iter()
                    .map(|&k| (mean, items[k].target))
                    .collect::<Vec<_>>(),
            ),
        }
    };
    let rows = vec![
        row("held out", &held, &test, &|_| true),
        row("  at the first frame", &held, &test, &|i| i.first),
        row("  farther than 20 mm", &held, &test, &|i| !i.near()),
        row("  within 20 mm", &held, &test, &|i| i.near()),
        row("trained on", &fit, &train, &|_| true),
    ];
    let result = LocaliseProbe {
        dataset: root,
        task: tasks,
        workspace: env.workspace.size,
        image_size: size,
        vision: c.vision.head(),
        from: a.from.as_ref().map(|p| p.display().to_string()),
        frozen: a.frozen,
        image_shift: a.image_shift,
        steps: a.steps,
        batch_size: a.batch_size,
        episodes: [train_eps, test_eps],
        parameters: trained,
        train_s,
        rows,
    };
    if let Some(path) = &a.save_encoder {
        let meta = std::collections::BTreeMap::from([(
            "fact.probe".to_string(),
            serde_json::to_string(&result)?,
        )]);
        fact_policy::write_image_encoder(path, &model.backbone, &c, meta)?;
    }
    Ok(result)
}

/// The probe's result as a table (lines ending in a newline).
pub fn table(r: &LocaliseProbe) -> String {
    use std::fmt::Write as _;
    let mut s = String::new();
    let v = &r.vision;
    writeln!(
        s,
        "{}: {} over {:.0} x {:.0} cm, {} px; encoder {}{}{}{}, shift {} px; {} steps x {} frames in {:.0} s ({} parameters); {} episodes trained, {} held out",
        r.dataset,
        r.task,
        100.0 * r.workspace[0],
        100.0 * r.workspace[1],
        r.image_size,
        v.encoder,
        if v.encoder == ImageEncoder::Keypoints {
            format!(" ({})", v.keypoints)
        } else {
            String::new()
        },
        if v.coords { " + coords" } else { "" },
        match (&r.from, r.frozen) {
            (Some(f), true) => format!(" from {f}, frozen"),
            (Some(f), false) => format!(" from {f}"),
            (None, true) => " (random, frozen)".to_string(),
            (None, false) => String::new(),
        },
        r.image_shift,
        r.steps,
        r.batch_size,
        r.train_s,
        r.parameters,
        r.episodes[0],
        r.episodes[1]
    )
    .expect("writing to a String");
    writeln!(
        s,
        "  offset tool -> object (mm)   frames  median xy  p90 xy  median z   blind: median xy  p90 xy"
    )
    .expect("writing to a String");
    for r in &r.rows {
        let (p, b) = (&r.probe, &r.blind);
        writeln!(
            s,
            "  {:<26} {:>7}  {:>9.1}  {:>6.1}  {:>8.1}   {:>16.1}  {:>6.1}",
            r.frames,
            p.frames,
            p.median_xy_mm,
            p.p90_xy_mm,
            p.median_z_mm,
            b.median_xy_mm,
            b.p90_xy_mm
        )
        .expect("writing to a String");
    }
    s
}
