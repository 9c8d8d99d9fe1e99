//! Parity with LeRobot's own pi0.5 and pi0 (`lerobot.policies.pi05`, `lerobot.policies.pi0`,
//! LeRobot 0.6.1): tiny models with random weights, saved by LeRobot, and their outputs on
//! fixed inputs, noise and time (`tests/fixtures/lerobot_{pi05,pi0}_tiny`, made by
//! `bench/lerobot/make_fixture.py`). fact loads
//! the folder with the loader that loads real checkpoints and must agree with every saved
//! output.

use std::path::{Path, PathBuf};

use fact_core::{HISTORY_LEN, WINDOW_LEN, WRENCH_DIM};
use fact_nn::params::{Tensors, read_safetensors};
use fact_nn::{DeviceKind, Tensor, TensorData, device, to_vec};
use fact_policy::ForceConfig;
use fact_policy::force::{ForceModule, WrenchInput};
use fact_policy::pi::{PiInput, PiLayout, PiVariant, load_pi};

/// Largest deviation allowed, relative to max(1, |reference|).
const TOL: f32 = 1e-4;

fn fixture(v: PiVariant) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(format!("lerobot_{}_tiny", v.name()))
}

fn reference(v: PiVariant) -> Tensors {
    read_safetensors(&fixture(v).join("reference.safetensors"))
        .expect("reference outputs")
        .0
}

fn tensor<const D: usize>(r: &Tensors, name: &str, dev: &fact_nn::Device) -> Tensor<D> {
    let t = &r[name];
    let shape: [usize; D] = t.shape.clone().try_into().expect("rank");
    Tensor::from_data(TensorData::new(t.values.clone(), shape), dev)
}

/// The worst deviation over the elements, relative to max(1, |reference|).
fn worst(got: &[f32], want: &[f32]) -> f32 {
    assert_eq!(got.len(), want.len());
    got.iter()
        .zip(want)
        .map(|(g, w)| (g - w).abs() / w.abs().max(1.0))
        .fold(0.0, f32::max)
}

fn check(what: &str, got: &[f32], want: &[f32]) {
    let e = worst(got, want);
    eprintln!("{what}: {e:e}");
    assert!(
        e <= TOL,
        "{what}: deviates by {e:e} from LeRobot's (allowed {TOL:e})"
    );
}

fn input(v: PiVariant, r: &Tensors, dev: &fact_nn::Device) -> PiInput {
    let flags = |name: &str| r[name].values.iter().map(|&v| v != 0.0).collect::<Vec<_>>();
    PiInput {
        images: vec![
            tensor(r, "input.image0", dev),
            tensor(r, "input.image1", dev),
        ],
        image_masks: vec![flags("input.image0_mask"), flags("input.image1_mask")],
        tokens: r["input.tokens"].values.iter().map(|&v| v as i64).collect(),
        token_mask: flags("input.token_mask"),
        state: (v == PiVariant::Pi0).then(|| tensor(r, "input.state", dev)),
        force: None,
    }
}

fn loads_with_the_sizes_of_its_tensors(v: PiVariant) {
    let dev = device(DeviceKind::Flex, false);
    let ck = load_pi(&fixture(v), &dev).unwrap();
    let c = &ck.config;
    assert_eq!(c.variant, v);
    assert_eq!(c.state_dim, (v == PiVariant::Pi0).then_some(32));
    assert_eq!(
        (c.vision.width, c.vision.heads, c.vision.layers),
        (144, 2, 2)
    );
    assert_eq!(
        (c.vision.patch, c.vision.image, c.vision.tokens()),
        (14, 56, 16)
    );
    assert_eq!((c.backbone.width, c.backbone.mlp), (64, 128));
    assert_eq!((c.expert.width, c.expert.mlp), (48, 96));
    let a = &c.attention;
    assert_eq!((a.layers, a.heads, a.kv_heads, a.head_dim), (2, 8, 1, 16));
    assert_eq!((c.vocab, c.action_dim, c.chunk, c.steps), (300, 32, 10, 10));
    assert_eq!(ck.dtype, "F32");
    assert_eq!(ck.layout, PiLayout::LeRobot);
}

fn prefix_and_cache_match_the_reference(v: PiVariant) {
    let dev = device(DeviceKind::Flex, false);
    let ck = load_pi(&fixture(v), &dev).unwrap();
    let (c, m) = (&ck.config, &ck.model);
    let r = reference(v);
    let inp = input(v, &r, &dev);
    for i in 0..2 {
        let got = m.image_tokens(c, inp.images[i].clone(), true);
        check(
            &format!("camera {i}'s image tokens"),
            &to_vec(got),
            &r[&format!("output.image{i}_tokens")].values,
        );
    }
    let prefix = m.embed_prefix(c, &inp, true);
    check(
        "prefix embeddings",
        &to_vec(prefix.tokens),
        &r["output.prefix_embs"].values,
    );
    let want_pad: Vec<bool> = r["output.prefix_pad"]
        .values
        .iter()
        .map(|&v| v != 0.0)
        .collect();
    assert_eq!(prefix.pad, want_pad);
    let cache = m.prefix_cache(c, &inp).unwrap();
    // LeRobot caches the one key/value head; fact repeats it to the query heads.
    let k = cache.layers[0].k.clone();
    let [b, _, l, dh] = k.dims();
    check(
        "layer 0's keys",
        &to_vec(k.narrow(1, 0, 1).reshape([b, 1, l, dh])),
        &r["output.layer0_k"].values,
    );
    check(
        "layer 0's values",
        &to_vec(cache.layers[0].v.clone().narrow(1, 0, 1)),
        &r["output.layer0_v"].values,
    );
    let noise = tensor(&r, "input.noise", &dev);
    let vel = m
        .velocity(c, &cache, inp.state.as_ref(), noise, &[1.0, 1.0])
        .unwrap();
    check(
        "velocity at tau = 1",
        &to_vec(vel),
        &r["output.velocity_t1"].values,
    );
}

fn samples_and_trains_as_the_reference(v: PiVariant) {
    let dev = device(DeviceKind::Flex, false);
    let ck = load_pi(&fixture(v), &dev).unwrap();
    let (c, m) = (&ck.config, &ck.model);
    let r = reference(v);
    let inp = input(v, &r, &dev);
    let actions = m.sample(c, &inp, tensor(&r, "input.noise", &dev)).unwrap();
    check(
        "sampled actions",
        &to_vec(actions),
        &r["output.actions"].values,
    );
    let tau = r["input.time"].values.clone();
    let (_, loss) = m
        .loss(
            c,
            &inp,
            tensor(&r, "input.actions", &dev),
            tensor(&r, "input.noise", &dev),
            &tau,
        )
        .unwrap();
    check("training loss", &to_vec(loss), &r["output.loss"].values);
}

#[test]
fn lerobot_pi05_loads_with_the_sizes_of_its_tensors() {
    loads_with_the_sizes_of_its_tensors(PiVariant::Pi05);
}

#[test]
fn lerobot_pi0_loads_with_the_sizes_of_its_tensors() {
    loads_with_the_sizes_of_its_tensors(PiVariant::Pi0);
}

#[test]
fn lerobot_pi05_prefix_and_cache_match_the_reference() {
    prefix_and_cache_match_the_reference(PiVariant::Pi05);
}

#[test]
fn lerobot_pi0_prefix_and_cache_match_the_reference() {
    prefix_and_cache_match_the_reference(PiVariant::Pi0);
}

#[test]
fn lerobot_pi05_samples_and_trains_as_the_reference() {
    samples_and_trains_as_the_reference(PiVariant::Pi05);
}

#[test]
fn lerobot_pi0_samples_and_trains_as_the_reference() {
    samples_and_trains_as_the_reference(PiVariant::Pi0);
}

/// The fixture's tensors, renamed and filtered, written to a new checkpoint folder (with the
/// fixture's config.json).
fn rewritten(
    v: PiVariant,
    dir: &Path,
    edit: impl Fn(&str, &fact_nn::params::TensorIn) -> Option<(String, Vec<usize>, Vec<f32>)>,
) {
    let (tensors, _) = read_safetensors(&fixture(v).join("model.safetensors")).unwrap();
    let kept: Vec<(String, Vec<usize>, Vec<f32>)> =
        tensors.iter().filter_map(|(k, t)| edit(k, t)).collect();
    let out: Vec<fact_nn::params::TensorOut<'_>> = kept
        .iter()
        .map(|(name, shape, values)| fact_nn::params::TensorOut {
            name: name.clone(),
            shape: shape.clone(),
            values,
        })
        .collect();
    fact_nn::params::write_safetensors(&dir.join("model.safetensors"), &out, &Default::default())
        .unwrap();
    std::fs::copy(fixture(v).join("config.json"), dir.join("config.json")).unwrap();
}

fn sampled(dir: &Path, v: PiVariant) -> Vec<f32> {
    let dev = device(DeviceKind::Flex, false);
    let ck = load_pi(dir, &dev).unwrap();
    let r = reference(v);
    let inp = input(v, &r, &dev);
    to_vec(
        ck.model
            .sample(&ck.config, &inp, tensor(&r, "input.noise", &dev))
            .unwrap(),
    )
}

#[test]
fn openpi_names_load_as_lerobot_names_do() {
    // openpi's PyTorch conversion names the same tensors without LeRobot's `model.`.
    for v in [PiVariant::Pi05, PiVariant::Pi0] {
        let dir = tempfile::tempdir().unwrap();
        // And older pi0.5 conversions name its time MLP as pi0's.
        rewritten(v, dir.path(), |k, t| {
            let k = k.strip_prefix("model.").unwrap();
            let k = match k.strip_prefix("time_mlp_") {
                Some(rest) => format!("action_time_mlp_{rest}"),
                None => k.to_string(),
            };
            Some((k, t.shape.clone(), t.values.clone()))
        });
        let dev = device(DeviceKind::Flex, false);
        assert_eq!(load_pi(dir.path(), &dev).unwrap().layout, PiLayout::Openpi);
        check(
            "openpi-named checkpoint's actions",
            &sampled(dir.path(), v),
            &reference(v)["output.actions"].values,
        );
    }
}

fn refusal(dir: &Path) -> String {
    let dev = device(DeviceKind::Flex, false);
    match load_pi(dir, &dev) {
        Ok(_) => panic!("an altered checkpoint loaded"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn a_missing_unexpected_or_misshaped_tensor_is_named() {
    let v = PiVariant::Pi05;
    let gone = "model.paligemma_with_expert.gemma_expert.model.layers.1.mlp.up_proj.weight";
    let dir = tempfile::tempdir().unwrap();
    rewritten(v, dir.path(), |k, t| {
        (k != gone).then(|| (k.to_string(), t.shape.clone(), t.values.clone()))
    });
    let e = refusal(dir.path());
    assert!(
        e.contains("missing") && e.contains("layers.1.mlp.up_proj.weight"),
        "{e}"
    );
    assert!(e.contains("model.safetensors"), "{e}");

    let dir = tempfile::tempdir().unwrap();
    rewritten(v, dir.path(), |k, t| {
        let shape = if k == gone {
            vec![t.shape[0] + 1, t.shape[1]]
        } else {
            t.shape.clone()
        };
        let n: usize = shape.iter().product();
        let mut values = t.values.clone();
        values.resize(n, 0.0);
        Some((k.to_string(), shape, values))
    });
    let e = refusal(dir.path());
    assert!(
        e.contains("up_proj.weight") && e.contains("[97, 48]"),
        "{e}"
    );

    let dir = tempfile::tempdir().unwrap();
    rewritten(v, dir.path(), |k, t| {
        Some((k.to_string(), t.shape.clone(), t.values.clone()))
    });
    // One more tensor than the model has.
    let (mut tensors, _) = read_safetensors(&dir.path().join("model.safetensors")).unwrap();
    tensors.insert(
        "model.paligemma_with_expert.gemma_expert.model.layers.0.extra.weight".into(),
        fact_nn::params::TensorIn {
            shape: vec![2],
            values: vec![0.0; 2],
            dtype: "F32",
        },
    );
    let out: Vec<fact_nn::params::TensorOut<'_>> = tensors
        .iter()
        .map(|(k, t)| fact_nn::params::TensorOut {
            name: k.clone(),
            shape: t.shape.clone(),
            values: &t.values,
        })
        .collect();
    fact_nn::params::write_safetensors(
        &dir.path().join("model.safetensors"),
        &out,
        &Default::default(),
    )
    .unwrap();
    let e = refusal(dir.path());
    assert!(
        e.contains("does not belong")
            && e.contains("model.paligemma_with_expert.gemma_expert.model.layers.0.extra.weight"),
        "{e}"
    );

    // A config.json of another policy type.
    let dir = tempfile::tempdir().unwrap();
    rewritten(v, dir.path(), |k, t| {
        Some((k.to_string(), t.shape.clone(), t.values.clone()))
    });
    let cfg = std::fs::read_to_string(dir.path().join("config.json"))
        .unwrap()
        .replace("\"type\": \"pi05\"", "\"type\": \"act\"");
    std::fs::write(dir.path().join("config.json"), cfg).unwrap();
    let e = refusal(dir.path());
    assert!(
        e.contains("config.json") && e.contains("type") && e.contains("act"),
        "{e}"
    );
}

/// A safetensors file of bf16 tensors (round to nearest even from f32).
fn write_bf16(path: &Path, tensors: &Tensors) {
    let mut header = serde_json::Map::new();
    let mut data = Vec::new();
    for (name, t) in tensors {
        let start = data.len();
        for &x in &t.values {
            let b = x.to_bits();
            let round = 0x7fff + ((b >> 16) & 1);
            data.extend_from_slice(&(((b + round) >> 16) as u16).to_le_bytes());
        }
        header.insert(
            name.clone(),
            serde_json::json!({"dtype": "BF16", "shape": t.shape, "data_offsets": [start, data.len()]}),
        );
    }
    let mut head = serde_json::to_vec(&serde_json::Value::Object(header)).unwrap();
    while !head.len().is_multiple_of(8) {
        head.push(b' ');
    }
    let mut bytes = (head.len() as u64).to_le_bytes().to_vec();
    bytes.extend_from_slice(&head);
    bytes.extend_from_slice(&data);
    std::fs::write(path, bytes).unwrap();
}

#[test]
fn bf16_weights_load_and_sample_near_the_f32_reference() {
    let v = PiVariant::Pi05;
    let dir = tempfile::tempdir().unwrap();
    let (tensors, _) = read_safetensors(&fixture(v).join("model.safetensors")).unwrap();
    write_bf16(&dir.path().join("model.safetensors"), &tensors);
    std::fs::copy(
        fixture(v).join("config.json"),
        dir.path().join("config.json"),
    )
    .unwrap();
    let dev = device(DeviceKind::Flex, false);
    assert_eq!(load_pi(dir.path(), &dev).unwrap().dtype, "BF16");
    // bf16 keeps 8 bits of mantissa: the actions move, but stay near (10 Euler steps through
    // two layers of random weights).
    let got = sampled(dir.path(), v);
    let e = worst(&got, &reference(v)["output.actions"].values);
    eprintln!("bf16 actions deviate by {e:e}");
    assert!(e > 1e-5 && e < 0.1, "bf16 actions deviate by {e}");
}

/// A batch's F/T input: seeded normalised windows, the first sample in contact.
fn wrench(batch: usize, seed: u64, dev: &fact_nn::Device) -> WrenchInput {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let w = WINDOW_LEN * WRENCH_DIM;
    let mut draw = |n: usize| -> Vec<f32> { (0..n).map(|_| rng.random_range(-2.0..2.0)).collect() };
    let current = draw(batch * w);
    let history = draw(batch * HISTORY_LEN * w);
    WrenchInput {
        current: Tensor::from_data(
            TensorData::new(current.clone(), [batch, WINDOW_LEN, WRENCH_DIM]),
            dev,
        ),
        history: Tensor::from_data(
            TensorData::new(
                history.clone(),
                [batch * HISTORY_LEN, WINDOW_LEN, WRENCH_DIM],
            ),
            dev,
        ),
        contact: (0..batch).map(|i| if i == 0 { 1.0 } else { 0.0 }).collect(),
        history_host: history,
        current_host: current,
        cache: None,
    }
}

fn methods() -> Vec<(&'static str, ForceConfig)> {
    ["fact", "tavla", "forcevla"]
        .iter()
        .map(|name| {
            (
                *name,
                ForceConfig {
                    method: name.parse().unwrap(),
                    noise: false,
                },
            )
        })
        .collect()
}

#[test]
fn a_force_model_made_from_a_loaded_base_samples_what_the_base_samples() {
    let dev = device(DeviceKind::Flex, false);
    for v in [PiVariant::Pi05, PiVariant::Pi0] {
        let ck = load_pi(&fixture(v), &dev).unwrap();
        let r = reference(v);
        let base_in = input(v, &r, &dev);
        let noise = || tensor::<3>(&r, "input.noise", &dev);
        let base = to_vec(ck.model.sample(&ck.config, &base_in, noise()).unwrap());
        let (_, base_loss) = ck
            .model
            .loss(
                &ck.config,
                &base_in,
                tensor(&r, "input.actions", &dev),
                noise(),
                &r["input.time"].values,
            )
            .unwrap();
        let base_loss = to_vec(base_loss);
        let prefix_len = r["output.prefix_pad"].shape[1];
        for (name, force) in methods() {
            let ck = load_pi(&fixture(v), &dev).unwrap();
            let model = ck
                .model
                .with_force(&ck.config, &force, prefix_len, 7)
                .unwrap();
            let mut inp = base_in.clone();
            inp.force = Some(wrench(2, 3, &dev));
            let cond = model.conditioning(&ck.config, &inp, prefix_len);
            // ForceVLA adds no tokens: it reads the prefix's last hidden states.
            assert_eq!(
                cond.extra_len() > 0,
                name != "forcevla",
                "{name}: force tokens"
            );
            let got = to_vec(model.sample(&ck.config, &inp, noise()).unwrap());
            assert_eq!(got, base, "{} + {name}: sampled actions moved", v.name());
            let (_, loss) = model
                .loss(
                    &ck.config,
                    &inp,
                    tensor(&r, "input.actions", &dev),
                    noise(),
                    &r["input.time"].values,
                )
                .unwrap();
            let e = worst(&to_vec(loss), &base_loss);
            assert!(
                e <= 1e-6,
                "{} + {name}: training loss moved by {e:e}",
                v.name()
            );
        }
    }
}

#[test]
fn the_force_path_reaches_the_actions_once_its_zero_weights_move() {
    // The same model with its zero-initialised weights set: the actions must move, and
    // follow the F/T input (the contact gate gates gradients only, not values).
    let dev = device(DeviceKind::Flex, false);
    let v = PiVariant::Pi05;
    let r = reference(v);
    let prefix_len = r["output.prefix_pad"].shape[1];
    let ck = load_pi(&fixture(v), &dev).unwrap();
    let base = to_vec(
        ck.model
            .sample(
                &ck.config,
                &input(v, &r, &dev),
                tensor(&r, "input.noise", &dev),
            )
            .unwrap(),
    );
    let force = &methods()[0].1;
    let model = ck
        .model
        .with_force(&ck.config, force, prefix_len, 7)
        .unwrap();
    let Some(ForceModule::Fact(mut enc)) = model.force.clone() else {
        panic!("a FACT encoder");
    };
    let bump = |p: burn::module::Param<Tensor<2>>| p.map(|t| t.ones_like().mul_scalar(0.05));
    enc.attn_gates = enc.attn_gates.map(bump);
    if let Some(wg) = enc.w_gamma.as_mut() {
        wg.weight = bump(wg.weight.clone());
    }
    let model = fact_policy::pi::PiModel {
        force: Some(ForceModule::Fact(enc)),
        ..model
    };
    let run = |seed: u64| {
        let mut inp = input(v, &r, &dev);
        inp.force = Some(wrench(2, seed, &dev));
        to_vec(
            model
                .sample(&ck.config, &inp, tensor(&r, "input.noise", &dev))
                .unwrap(),
        )
    };
    let (a, b) = (run(3), run(4));
    let moved = |x: &[f32], y: &[f32]| {
        x.iter()
            .zip(y)
            .map(|(p, q)| (p - q).abs())
            .fold(0.0, f32::max)
    };
    assert!(
        moved(&a, &base) > 1e-3,
        "actions moved by {}",
        moved(&a, &base)
    );
    assert!(
        moved(&a, &b) > 1e-3,
        "another F/T input moved them by {}",
        moved(&a, &b)
    );
    // ForceVLA's offset, through its zero-initialised projection into the expert.
    let ck = load_pi(&fixture(v), &dev).unwrap();
    let vla = ForceConfig {
        method: "forcevla".parse().unwrap(),
        noise: false,
    };
    let model = ck
        .model
        .with_force(&ck.config, &vla, prefix_len, 7)
        .unwrap();
    let Some(ForceModule::ForceVla(mut enc)) = model.force.clone() else {
        panic!("a ForceVLA encoder");
    };
    enc.to_expert.weight = bump(enc.to_expert.weight.clone());
    let model = fact_policy::pi::PiModel {
        force: Some(ForceModule::ForceVla(enc)),
        ..model
    };
    let mut inp = input(v, &r, &dev);
    inp.force = Some(wrench(2, 3, &dev));
    let got = to_vec(
        model
            .sample(&ck.config, &inp, tensor(&r, "input.noise", &dev))
            .unwrap(),
    );
    let moved_vla = got
        .iter()
        .zip(&base)
        .map(|(p, q)| (p - q).abs())
        .fold(0.0, f32::max);
    assert!(
        moved_vla > 1e-3,
        "ForceVLA moved the actions by {moved_vla}"
    );
}

#[test]
fn a_force_method_that_does_not_fit_the_prefix_is_refused_by_field() {
    // ForceVLA reads its offsets for the chunk from the prefix's last hidden states: a prefix
    // of 5 tokens (and its force token) is too short for a chunk of 10.
    let dev = device(DeviceKind::Flex, false);
    let ck = load_pi(&fixture(PiVariant::Pi05), &dev).unwrap();
    let force = ForceConfig {
        method: "forcevla".parse().unwrap(),
        noise: false,
    };
    let e = ck
        .model
        .with_force(&ck.config, &force, 5, 7)
        .unwrap_err()
        .to_string();
    assert!(e.contains("force") && e.contains("6"), "{e}");
}

#[test]
fn a_random_model_has_the_loaded_models_structure() {
    // `PiModel::random` (for timing at the real shapes) builds what the loader builds.
    let dev = device(DeviceKind::Flex, false);
    for v in [PiVariant::Pi05, PiVariant::Pi0] {
        let ck = load_pi(&fixture(v), &dev).unwrap();
        let random = fact_policy::pi::PiModel::random(&ck.config, 3, &dev);
        let names = |m: &fact_policy::pi::PiModel| {
            fact_nn::params::param_info(m)
                .into_iter()
                .map(|p| (p.name, p.shape))
                .collect::<Vec<_>>()
        };
        assert_eq!(names(&random), names(&ck.model), "{}", v.name());
    }
    // And the real sizes are what LeRobot's pi0.5 base holds: 3.6 B parameters with its
    // unused heads, 3.35 B without them.
    let base = fact_policy::pi::PiConfig::base(PiVariant::Pi05);
    assert_eq!(base.vision.tokens(), 256);
    assert_eq!(base.attention.heads * base.attention.head_dim, 2048);
}

#[test]
fn lerobot_pi05_processor_writes_and_tokenizes_the_prompt_as_lerobot_does() {
    processor_matches_lerobot(PiVariant::Pi05);
}

#[test]
fn lerobot_pi0_processor_writes_and_tokenizes_the_prompt_as_lerobot_does() {
    processor_matches_lerobot(PiVariant::Pi0);
}

fn processor_matches_lerobot(v: PiVariant) {
    use fact_policy::pi::PiProcessor;
    let dir = fixture(v);
    let p = PiProcessor::load(&dir).unwrap();
    assert_eq!(p.variant, v);
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("reference.json")).unwrap())
            .unwrap();
    let proc_meta = &meta["processor"];
    assert_eq!(
        p.max_length,
        proc_meta["max_length"].as_u64().unwrap() as usize
    );
    let (r, _) = read_safetensors(&dir.join("processor_reference.safetensors")).unwrap();
    let tasks: Vec<&str> = proc_meta["tasks"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t.as_str().unwrap())
        .collect();
    let states = &r["input.state"].values;
    let dims = p.state.dims();
    // The normalised state, bit for bit (the same f32 operations in the same order).
    let normalised: Vec<f32> = states
        .chunks(dims)
        .flat_map(|s| p.normalize_state(s).unwrap())
        .collect();
    assert_eq!(normalised, r["output.state"].values);
    // The prompts LeRobot wrote (recorded as its tokenizer step received them), bins below -1
    // and above 1 included.
    for (i, want) in proc_meta["prompts"].as_array().unwrap().iter().enumerate() {
        let got = match v {
            PiVariant::Pi05 => PiProcessor::prompt(tasks[i], &normalised[i * dims..(i + 1) * dims]),
            PiVariant::Pi0 => PiProcessor::prompt_pi0(tasks[i]),
        };
        assert_eq!(got, want.as_str().unwrap());
    }
    let (ids, mask) = p.prompts(&tasks, states).unwrap();
    let want_ids: Vec<i64> = r["output.tokens"]
        .values
        .iter()
        .map(|&v| v as i64)
        .collect();
    let want_mask: Vec<bool> = r["output.token_mask"]
        .values
        .iter()
        .map(|&v| v != 0.0)
        .collect();
    assert_eq!(ids, want_ids);
    assert_eq!(mask, want_mask);
    // Actions back in the dataset's units.
    let chunk = &r["input.chunk"].values;
    let n = p.action.dims();
    let got = p.unnormalize_actions(chunk, n);
    check("unnormalised actions", &got, &r["output.chunk"].values);
    if v == PiVariant::Pi0 {
        return;
    }
    // A 40 x 64 frame resized and padded to the model's 56 x 56 as openpi's resize_with_pad.
    let frame = fact_policy::pi::prepare_image(&r["input.frame"].values, 40, 64, 56).unwrap();
    assert!(fact_policy::pi::prepare_image(&r["input.frame"].values, 40, 63, 56).is_err());
    check("prepared camera frame", &frame, &r["output.frame"].values);
    // A state of another width is refused by name.
    let e = p
        .prompts(&tasks[..1], &states[..dims - 1])
        .unwrap_err()
        .to_string();
    assert!(e.contains("state"), "{e}");
}

#[test]
fn a_batch_that_does_not_fit_the_model_is_refused_by_field() {
    let dev = device(DeviceKind::Flex, false);
    let refused = |v: PiVariant, edit: &dyn Fn(&mut PiInput), noise: Option<Tensor<3>>| {
        let ck = load_pi(&fixture(v), &dev).unwrap();
        let r = reference(v);
        let mut inp = input(v, &r, &dev);
        edit(&mut inp);
        let noise = noise.unwrap_or_else(|| tensor(&r, "input.noise", &dev));
        match ck.model.sample(&ck.config, &inp, noise) {
            Ok(_) => panic!("a bad batch was sampled"),
            Err(e) => e.to_string(),
        }
    };
    let e = refused(
        PiVariant::Pi05,
        &|i| i.images[1] = i.images[1].clone().narrow(2, 0, 28),
        None,
    );
    assert!(
        e.contains("images[1]") && e.contains("[2, 3, 28, 56]"),
        "{e}"
    );
    let e = refused(PiVariant::Pi05, &|i| i.tokens[3] = 300, None);
    assert!(e.contains("tokens") && e.contains("300"), "{e}");
    let e = refused(
        PiVariant::Pi05,
        &|i| i.token_mask.pop().map_or((), |_| ()),
        None,
    );
    assert!(e.contains("tokens"), "{e}");
    let e = refused(PiVariant::Pi0, &|i| i.state = None, None);
    assert!(e.contains("state") && e.contains("pi0"), "{e}");
    let wrong = Tensor::<3>::zeros([2, 9, 32], &dev);
    let e = refused(PiVariant::Pi05, &|_| {}, Some(wrong));
    assert!(e.contains("x_t") && e.contains("[2, 9, 32]"), "{e}");
}
