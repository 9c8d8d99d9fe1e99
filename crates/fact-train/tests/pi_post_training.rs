//! FACT post-trained with LoRA on a loaded pi0.5 base (LeRobot's layout, the tiny parity
//! fixture of `fact-policy`): the base frozen, the adapters, FACT's modules and the action
//! projections trained by AdamW on the flow loss; the loss must fall.

use std::path::Path;

use fact_core::{HISTORY_LEN, WINDOW_LEN, WRENCH_DIM};
use fact_nn::params::{freeze_except, param_grads, param_info, param_values, set_param_values};
use fact_nn::{DeviceKind, Tensor, TensorData, device};
use fact_policy::force::WrenchInput;
use fact_policy::pi::{PiInput, PiModel, load_pi};
use fact_policy::{ForceConfig, LoraConfig};
use fact_train::OptimConfig;
use fact_train::optim::AdamState;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

fn fixture() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../fact-policy/tests/fixtures/lerobot_pi05_tiny")
}

#[test]
fn fact_post_training_on_a_loaded_pi05_base_lowers_the_loss() {
    let dev = device(DeviceKind::Flex, true);
    let ck = load_pi(&fixture(), &dev).unwrap();
    let c = ck.config.clone();
    let (r, _) =
        fact_nn::params::read_safetensors(&fixture().join("reference.safetensors")).unwrap();
    let t = |name: &str, shape: Vec<usize>| -> Tensor<4> {
        let s: [usize; 4] = shape.try_into().unwrap();
        Tensor::from_data(TensorData::new(r[name].values.clone(), s), &dev)
    };
    let flags = |name: &str| r[name].values.iter().map(|&v| v != 0.0).collect::<Vec<_>>();
    let b = 2;
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let w = WINDOW_LEN * WRENCH_DIM;
    let current: Vec<f32> = (0..b * w).map(|_| rng.random_range(-1.0..1.0)).collect();
    let history: Vec<f32> = (0..b * HISTORY_LEN * w)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let input = PiInput {
        images: vec![
            t("input.image0", r["input.image0"].shape.clone()),
            t("input.image1", r["input.image1"].shape.clone()),
        ],
        image_masks: vec![flags("input.image0_mask"), flags("input.image1_mask")],
        tokens: r["input.tokens"].values.iter().map(|&v| v as i64).collect(),
        token_mask: flags("input.token_mask"),
        state: None,
        force: Some(WrenchInput {
            current: Tensor::from_data(
                TensorData::new(current.clone(), [b, WINDOW_LEN, WRENCH_DIM]),
                &dev,
            ),
            history: Tensor::from_data(
                TensorData::new(history.clone(), [b * HISTORY_LEN, WINDOW_LEN, WRENCH_DIM]),
                &dev,
            ),
            contact: vec![1.0; b],
            history_host: history,
            current_host: current,
            cache: None,
        }),
    };
    let prefix_len = r["output.prefix_pad"].shape[1];
    let force = ForceConfig {
        method: "fact".parse().unwrap(),
        noise: false,
    };
    let model = ck
        .model
        .with_force(&c, &force, prefix_len, 5)
        .unwrap()
        .with_lora(
            &LoraConfig {
                rank: 4,
                alpha: 8.0,
                ..Default::default()
            },
            6,
        );
    let mut model = freeze_except(model, &PiModel::post_training_trainable);
    let info = param_info(&model);
    let trained: Vec<&str> = info
        .iter()
        .filter(|p| p.trainable)
        .map(|p| p.name.as_str())
        .collect();
    assert!(
        trained.iter().any(|n| n == &"expert.0.attn.q.lora.b"),
        "{trained:?}"
    );
    assert!(
        trained.iter().any(|n| n.starts_with("force.")),
        "{trained:?}"
    );
    assert!(
        !trained
            .iter()
            .any(|n| n.starts_with("vision.") || n == &"embed"),
        "{trained:?}"
    );
    let frozen_before: Vec<Vec<f32>> = param_values(&model)
        .into_iter()
        .zip(&info)
        .filter(|(_, p)| !p.trainable)
        .map(|(v, _)| v)
        .collect();

    let target = r["input.actions"].values.clone();
    let shape = r["input.actions"].shape.clone();
    let actions = || {
        Tensor::<3>::from_data(
            TensorData::new(target.clone(), [shape[0], shape[1], shape[2]]),
            &dev,
        )
    };
    let o = OptimConfig {
        lr: 3e-3,
        weight_decay: 0.0,
        ..OptimConfig::default()
    };
    // The loss at the reference's fixed noise and flow times, before and after.
    let eval = |m: &PiModel| {
        let noise = Tensor::<3>::from_data(
            TensorData::new(
                r["input.noise"].values.clone(),
                [shape[0], shape[1], shape[2]],
            ),
            &dev,
        );
        let (_, l) = m
            .loss(&c, &input, actions(), noise, &r["input.time"].values)
            .unwrap();
        fact_nn::to_vec(l.mean())[0]
    };
    let before = eval(&model);
    let mut params = param_values(&model);
    let mut adam = AdamState::zeros(&params.iter().map(Vec::len).collect::<Vec<_>>());
    let mut losses = Vec::new();
    for step in 1..=80u64 {
        let n = target.len();
        let noise: Vec<f32> = (0..n).map(|_| StandardNormal.sample(&mut rng)).collect();
        let tau: Vec<f32> = (0..b).map(|_| rng.random_range(0.05..0.95)).collect();
        let noise =
            Tensor::<3>::from_data(TensorData::new(noise, [shape[0], shape[1], shape[2]]), &dev);
        let (_, l) = model.loss(&c, &input, actions(), noise, &tau).unwrap();
        let loss = l.mean();
        losses.push(fact_nn::to_vec(loss.clone())[0]);
        let mut grads = loss.backward();
        let g = param_grads(&model, &mut grads);
        assert!(
            g.iter().any(Option::is_some),
            "no gradient reached a trained parameter"
        );
        adam.step(&o, step, o.lr, 1.0, &mut params, &g);
        model = set_param_values(model, &params);
    }
    let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len() as f32;
    let (first, last) = (mean(&losses[..10]), mean(&losses[70..]));
    let after = eval(&model);
    eprintln!("training loss {first} -> {last}, at fixed noise and time {before} -> {after}");
    assert!(last < 0.8 * first, "loss {first} -> {last}: {losses:?}");
    assert!(
        after < 0.75 * before,
        "loss at fixed noise and time {before} -> {after}"
    );
    // The base stayed frozen.
    let frozen_after: Vec<Vec<f32>> = param_values(&model)
        .into_iter()
        .zip(&info)
        .filter(|(_, p)| !p.trainable)
        .map(|(v, _)| v)
        .collect();
    assert_eq!(frozen_before, frozen_after);
}

/// A small LeRobot dataset of the tiny fixture's data shapes (two cameras, here 24 x 32;
/// state 8; action 7; F/T windows), whose actions follow the state, written by fact's writer.
fn write_dataset(root: &Path) {
    use fact_core::{ForceWindow, Image};
    use fact_data::{DatasetSpec, DatasetWriter, EpisodeRecord, Frame};
    let spec = DatasetSpec {
        fps: 15,
        image_size: [24, 32],
        state_names: (0..8).map(|i| format!("s{i}")).collect(),
        action_names: (0..7).map(|i| format!("a{i}")).collect(),
        simulator: None,
        recording: None,
        video: false,
    };
    let w = DatasetWriter::create(root, spec).unwrap();
    for e in 0..2 {
        let frames = (0..14)
            .map(|f| {
                let x = (f as f32 / 13.0) * if e == 0 { 1.0 } else { -1.0 };
                Frame {
                    images: (0..2)
                        .map(|c| {
                            Image::new(
                                24,
                                32,
                                (0..24 * 32 * 3)
                                    .map(|k| ((k * 5 + 9 * f + 40 * c + 70 * e) % 256) as u8)
                                    .collect(),
                            )
                            .unwrap()
                        })
                        .collect(),
                    state: (0..8).map(|i| x * (i as f32 + 1.0) * 0.1).collect(),
                    wrench: ForceWindow(
                        (0..WINDOW_LEN * WRENCH_DIM)
                            .map(|k| x * 3.0 + (k % 6) as f32 * 0.2)
                            .collect(),
                    ),
                    action: (0..7).map(|i| x * 0.02 * (i as f32 - 3.0)).collect(),
                }
            })
            .collect();
        let ep = EpisodeRecord {
            task: "insert the key".into(),
            frames,
            success: true,
            failure: None,
            seed: e,
        };
        w.stage(e as usize, &ep).unwrap();
    }
    w.finalize().unwrap();
}

fn pi_config(data: &Path, steps: u64) -> fact_train::TrainConfig {
    let mut c = fact_train::TrainConfig::from_toml(&format!(
        r#"
steps = {steps}
batch_size = 4
seed = 3
checkpoint_every = 5
log_every = 1
[policy.force.method.fact]
[schedule]
kind = "logit_normal"
m = 1.5
s = 1.0
[optim]
lr = 3e-3
warmup_steps = 2
[source]
kind = "lerobot"
paths = ["{}"]
"#,
        data.display()
    ))
    .unwrap();
    c.lora = Some(LoraConfig {
        rank: 4,
        alpha: 8.0,
        ..Default::default()
    });
    c
}

#[test]
fn post_training_a_lerobot_pi05_folder_on_a_lerobot_dataset_learns_resumes_and_exports() {
    use fact_policy::pi::PiPolicy;
    use fact_train::pi::{PI_STATE_FILE, PiTrainer};
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    write_dataset(&data);
    let kind = DeviceKind::Flex;

    // One run of 30 steps straight.
    let a = tmp.path().join("a");
    let mut t = PiTrainer::new(pi_config(&data, 30), &fixture(), &a, kind, false).unwrap();
    let mut losses = Vec::new();
    t.run(&mut |r| losses.push(r.loss)).unwrap();
    let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len() as f32;
    let (first, last) = (mean(&losses[..8]), mean(&losses[22..]));
    eprintln!("pi0.5 + FACT post-training loss {first} -> {last}");
    assert!(last < 0.7 * first, "{losses:?}");
    let policy_dir = t.export().unwrap();

    // The same run killed after 12 steps (its last state at step 10) and resumed ends in the
    // same bytes.
    let b = tmp.path().join("b");
    let mut t = PiTrainer::new(pi_config(&data, 30), &fixture(), &b, kind, false).unwrap();
    for _ in 0..12 {
        t.train_step().unwrap();
    }
    drop(t);
    assert!(
        PiTrainer::new(pi_config(&data, 30), &fixture(), &b, kind, false).is_err(),
        "a folder with a run is not started over without --resume"
    );
    let mut t = PiTrainer::new(pi_config(&data, 30), &fixture(), &b, kind, true).unwrap();
    assert_eq!(t.step(), 10);
    t.run(&mut |_| {}).unwrap();
    assert!(
        std::fs::read(a.join(PI_STATE_FILE)).unwrap()
            == std::fs::read(b.join(PI_STATE_FILE)).unwrap(),
        "the resumed run's state differs from the straight run's"
    );
    let metrics = fact_train::read_metrics(&b.join(fact_train::trainer::METRICS_FILE)).unwrap();
    assert_eq!(
        metrics.iter().map(|r| r.step).collect::<Vec<_>>(),
        (1..=30).collect::<Vec<_>>()
    );

    // The exported folder is a pi0.5 checkpoint folder with FACT on top: it loads and acts.
    let dev = device(kind, false);
    let p = PiPolicy::load(&policy_dir, &dev).unwrap();
    assert!(p.meta().force.enabled());
    assert_eq!((p.meta().state_dim, p.meta().action_dim), (8, 7));
    let ds = fact_data::Dataset::open(&data).unwrap();
    let src = fact_data::LeRobotSource::new(vec![std::sync::Arc::new(ds)], p.config().chunk);
    let s = fact_core::SampleSource::get(&src, 5).unwrap();
    let chunk = p.predict(&s.observation, 1).unwrap();
    assert_eq!((chunk.horizon, chunk.action_dim), (p.config().chunk, 7));
    assert!(chunk.data.iter().all(|x| x.is_finite()));
    // LeRobot's names, and the processor's statistics are the dataset's.
    let (base, _) =
        fact_nn::params::read_safetensors(&fixture().join("model.safetensors")).unwrap();
    let (got, _) =
        fact_nn::params::read_safetensors(&policy_dir.join("model.safetensors")).unwrap();
    assert_eq!(
        base.keys().collect::<Vec<_>>(),
        got.keys().collect::<Vec<_>>()
    );
    let changed = got
        .iter()
        .filter(|(k, v)| v.values != base[*k].values)
        .count();
    assert!(
        changed > 0,
        "the merged adapters and trained projections were saved"
    );
    let stats = p.processor().action.clone();
    let actions: Vec<f32> = (0..fact_core::SampleSource::len(&src))
        .map(|i| fact_core::SampleSource::get(&src, i).unwrap().actions.data[0])
        .collect();
    let lo = actions.iter().copied().fold(f32::INFINITY, f32::min);
    assert!(
        stats.lo[0] >= lo - 1e-6 && stats.lo[0] < 0.0,
        "{:?}",
        stats.lo
    );
}

#[test]
fn vision_lora_adapts_siglip_starts_as_the_base_and_merges_into_it() {
    let dev = device(DeviceKind::Flex, false);
    let ck = load_pi(&fixture(), &dev).unwrap();
    let c = ck.config.clone();
    let (r, _) =
        fact_nn::params::read_safetensors(&fixture().join("reference.safetensors")).unwrap();
    let t = |name: &str| -> Tensor<4> {
        let s: [usize; 4] = r[name].shape.clone().try_into().unwrap();
        Tensor::from_data(TensorData::new(r[name].values.clone(), s), &dev)
    };
    let flags = |name: &str| r[name].values.iter().map(|&v| v != 0.0).collect::<Vec<_>>();
    let input = PiInput {
        images: vec![t("input.image0"), t("input.image1")],
        image_masks: vec![flags("input.image0_mask"), flags("input.image1_mask")],
        tokens: r["input.tokens"].values.iter().map(|&v| v as i64).collect(),
        token_mask: flags("input.token_mask"),
        state: None,
        force: None,
    };
    let noise = || {
        let s: [usize; 3] = r["input.noise"].shape.clone().try_into().unwrap();
        Tensor::<3>::from_data(TensorData::new(r["input.noise"].values.clone(), s), &dev)
    };
    let base = fact_nn::to_vec(ck.model.sample(&c, &input, noise()).unwrap());
    let lora = LoraConfig {
        rank: 2,
        alpha: 4.0,
        vision: true,
    };
    let adapted = ck.model.with_lora(&lora, 9);
    let names: Vec<String> = param_info(&adapted).into_iter().map(|p| p.name).collect();
    for want in ["vision.layers.0.q.lora.b", "vision.layers.1.fc2.lora.a"] {
        assert!(names.iter().any(|n| n == want), "{want} in {names:?}");
    }
    assert_eq!(
        fact_nn::to_vec(adapted.sample(&c, &input, noise()).unwrap()),
        base,
        "B at zero: the base's actions"
    );
    // Move every adapter (B included): the merged model samples what the adapted one does.
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let info = param_info(&adapted);
    let moved: Vec<Vec<f32>> = param_values(&adapted)
        .into_iter()
        .zip(&info)
        .map(|(v, i)| {
            if i.name.contains(".lora.") {
                v.into_iter()
                    .map(|x| x + rng.random_range(-0.1..0.1))
                    .collect()
            } else {
                v
            }
        })
        .collect();
    let adapted = set_param_values(adapted, &moved);
    let unmerged = fact_nn::to_vec(adapted.sample(&c, &input, noise()).unwrap());
    assert_ne!(unmerged, base, "the vision adapters change the actions");
    let merged = adapted.merge_lora();
    assert!(
        !fact_nn::params::param_info(&merged)
            .iter()
            .any(|p| p.name.contains(".lora."))
    );
    let merged = fact_nn::to_vec(merged.sample(&c, &input, noise()).unwrap());
    let worst = merged
        .iter()
        .zip(&unmerged)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(worst < 1e-4, "merged and unmerged differ by {worst}");
}
