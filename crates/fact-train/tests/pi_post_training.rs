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
