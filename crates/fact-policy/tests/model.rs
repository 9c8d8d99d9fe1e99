//! Contract tests of the policy model over every preset and conditioning variant.

use std::collections::BTreeMap;

use burn::tensor::{Device, Tensor, TensorData};
use fact_nn::params::{param_info, param_values, set_param_values};
use fact_nn::to_vec;
use fact_policy::flow::{draw_noise, sample, sample_uncached};
use fact_policy::{ImageEncoder, ImageHead, InferenceWeights, PolicyConfig, PolicyModel, Variant};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

mod common;

const VARIANTS: [Variant; 3] = [Variant::Pi05, Variant::Pi0, Variant::Pi0Adarms];

fn dev() -> Device {
    Device::flex()
}

/// The image encoders: the grid (each preset's default), the grid on coordinate channels, and
/// spatial-softmax keypoints without and with them.
fn visions() -> Vec<ImageHead> {
    let mut out = Vec::new();
    for encoder in [ImageEncoder::Grid, ImageEncoder::Keypoints] {
        for coords in [false, true] {
            out.push(ImageHead {
                encoder,
                keypoints: 3,
                coords,
            });
        }
    }
    out
}

/// The preset under every variant and image encoder.
fn configs(preset: &str) -> Vec<(Variant, ImageHead, PolicyConfig)> {
    let mut out = Vec::new();
    for variant in VARIANTS {
        for vision in visions() {
            let mut c = PolicyConfig::preset(preset).unwrap().with_variant(variant);
            c.vision.set_head(&vision);
            out.push((variant, vision, c));
        }
    }
    out
}

/// A model built from `seed` with every weight replaced by U(-0.3, 0.3) drawn from `seed`, so
/// zero-initialised gates are live.
fn randomized(config: &PolicyConfig, seed: u64) -> PolicyModel {
    common::randomized(PolicyModel::new(config, seed, &dev()), seed)
}

fn with_delta_gamma(
    mut input: fact_policy::PolicyInput,
    d: usize,
    value: f32,
) -> fact_policy::PolicyInput {
    let b = input.batch;
    input.force.delta_gamma = Some(Tensor::from_data(
        TensorData::new(vec![value; b * d], [b, d]),
        &dev(),
    ));
    input
}

#[test]
fn shapes_for_every_preset_and_variant() {
    for preset in ["tiny", "small"] {
        for (variant, vision, c) in configs(preset) {
            c.validate().unwrap();
            let m = PolicyModel::new(&c, 1, &dev());
            assert_eq!(
                c.prefix_len(),
                c.vision.cameras
                    * if vision.encoder == ImageEncoder::Grid {
                        c.vision.grid * c.vision.grid
                    } else {
                        3
                    }
                    + c.language.max_tokens
                    + usize::from(variant == Variant::Pi05)
            );
            for extra in [0, 3] {
                let input = with_delta_gamma(m.fake_input(2, extra, &dev()), c.expert.width, 0.1);
                let noisy = Tensor::<3>::zeros([2, c.horizon, c.action_dim], &dev());
                let out = m.forward(&input, noisy, &[0.5, 0.25]);
                assert_eq!(
                    out.dims(),
                    [2, c.horizon, c.action_dim],
                    "{preset} {variant:?} {vision:?} extra {extra}"
                );
                assert!(to_vec(out).iter().all(|v| v.is_finite()));
            }
        }
    }
}

#[test]
fn parameter_counts_from_config_match_the_built_model() {
    for preset in ["tiny", "small"] {
        for (variant, vision, c) in configs(preset) {
            let m = PolicyModel::new(&c, 1, &dev());
            let mut actual: BTreeMap<String, usize> = BTreeMap::new();
            for p in param_info(&m) {
                let mut parts = p.name.split('.');
                let top = parts.next().unwrap();
                let second = parts.next().unwrap();
                let group = match (top, second) {
                    (
                        "backbone",
                        "cnn" | "image_proj" | "keypoint_logits" | "camera_emb" | "image_pos",
                    ) => "backbone.vision",
                    ("backbone", "text_emb" | "text_pos") => "backbone.text",
                    ("backbone", "state_proj") => "backbone.state",
                    ("backbone", "layers") => "backbone.layers",
                    ("expert", "layers") => "expert.layers",
                    ("expert", "final_norm" | "action_out") => "expert.head",
                    ("expert", _) => "expert.embed",
                    _ => panic!("unexpected parameter {}", p.name),
                };
                *actual.entry(group.to_string()).or_default() += p.shape.iter().product::<usize>();
            }
            for (group, n) in PolicyModel::param_counts(&c) {
                assert_eq!(
                    actual.get(group).copied().unwrap_or(0),
                    n,
                    "{preset} {variant:?} {vision:?} {group}"
                );
            }
        }
    }
    // pi05_base is counted, never built: about 2.3 B in the backbone layers (gemma 2B's
    // 18 x (2 x 2048 x 2304 + 3 x 2048 x 16384)) and about 0.3 B in the expert. It is a valid
    // config (`fact bench policy --preset pi05_base` times it), with PaliGemma's 256 tokens
    // per image.
    let c = PolicyConfig::pi05_base();
    c.validate().unwrap();
    assert_eq!(c.vision.tokens(), 256);
    let counts: BTreeMap<_, _> = PolicyModel::param_counts(&c).into_iter().collect();
    assert_eq!(
        counts["backbone.layers"],
        18 * (2 * 2048 * 2048 + 2 * 2048 * 256 + 3 * 2048 * 16384 + 2 * 2048)
    );
    let expert: usize = counts["expert.layers"];
    assert!(
        (250_000_000..450_000_000).contains(&expert),
        "expert layers {expert}"
    );
}

#[test]
fn cached_and_uncached_sampling_agree() {
    for (variant, vision, c) in configs("tiny") {
        let m = randomized(&c, 3);
        for extra in [0, 2] {
            let input = with_delta_gamma(m.fake_input(2, extra, &dev()), c.expert.width, 0.2);
            let mut rng = ChaCha8Rng::seed_from_u64(4);
            let noise = draw_noise(&mut rng, 2, c.horizon, c.action_dim);
            let w = InferenceWeights::new(&m);
            let a = sample(&m, &w, &input, noise.clone(), 10);
            let b = sample_uncached(&m, &input, noise, 10);
            let worst = a
                .iter()
                .zip(&b)
                .map(|(x, y)| (x - y).abs())
                .fold(0.0f32, f32::max);
            assert!(
                worst < 1e-5,
                "{variant:?} {vision:?} extra {extra}: cached and uncached differ by {worst}"
            );
            // The prefix matters (the test is not vacuous): other images, other actions.
            let mut other = input.clone();
            other.images = other.images.add_scalar(0.5);
            let mut rng = ChaCha8Rng::seed_from_u64(4);
            let c2 = sample(
                &m,
                &w,
                &other,
                draw_noise(&mut rng, 2, c.horizon, c.action_dim),
                10,
            );
            let moved = a
                .iter()
                .zip(&c2)
                .map(|(x, y)| (x - y).abs())
                .fold(0.0f32, f32::max);
            assert!(
                moved > 1e-4,
                "{variant:?} {vision:?}: images do not reach the actions"
            );
        }
    }
}

#[test]
fn zero_initialised_adarms_makes_expert_blocks_identity() {
    for variant in [Variant::Pi05, Variant::Pi0Adarms] {
        let c = PolicyConfig::tiny().with_variant(variant);
        let m = PolicyModel::new(&c, 5, &dev());
        let input = m.fake_input(2, 2, &dev());
        let noisy = Tensor::<3>::from_data(
            TensorData::new(
                (0..2 * c.horizon * c.action_dim)
                    .map(|i| (i as f32 * 0.37).sin())
                    .collect::<Vec<_>>(),
                [2, c.horizon, c.action_dim],
            ),
            &dev(),
        );
        let tau = [0.3, 0.8];
        let out = to_vec(m.forward(&input, noisy.clone(), &tau));
        // Identity blocks: the head applied straight to the embedded actions gives the same.
        let emb = m.expert.embed_actions(&c, noisy, &tau);
        let direct = to_vec(m.expert.head(&c, emb.tokens, emb.cond.as_ref(), None, None));
        for (a, b) in out.iter().zip(&direct) {
            assert!((a - b).abs() < 1e-6, "{variant:?}: {a} vs {b}");
        }
    }
}

#[test]
fn zero_delta_gamma_is_the_plain_policy_and_nonzero_changes_it() {
    for variant in VARIANTS {
        let c = PolicyConfig::tiny().with_variant(variant);
        let m = randomized(&c, 6);
        let plain = m.fake_input(1, 0, &dev());
        let noisy = Tensor::<3>::ones([1, c.horizon, c.action_dim], &dev());
        let a = to_vec(m.forward(&plain, noisy.clone(), &[0.4]));
        let b = to_vec(m.forward(
            &with_delta_gamma(plain.clone(), c.expert.width, 0.0),
            noisy.clone(),
            &[0.4],
        ));
        let d = to_vec(m.forward(&with_delta_gamma(plain, c.expert.width, 0.5), noisy, &[0.4]));
        assert_eq!(a, b, "{variant:?}");
        assert!(
            a.iter().zip(&d).any(|(x, y)| (x - y).abs() > 1e-4),
            "{variant:?}"
        );
    }
}

#[test]
fn same_seed_same_weights() {
    let c = PolicyConfig::tiny();
    let a = param_values(&PolicyModel::new(&c, 9, &dev()));
    let b = param_values(&PolicyModel::new(&c, 9, &dev()));
    let other = param_values(&PolicyModel::new(&c, 10, &dev()));
    assert_eq!(a, b);
    assert_ne!(a, other);
}

/// The model with every LoRA adapter weight drawn from U(-`bound`, `bound`) (B is zero when
/// added, so the adapters would otherwise change nothing).
fn random_adapters(m: PolicyModel, bound: f32, seed: u64) -> PolicyModel {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let values: Vec<Vec<f32>> = param_info(&m)
        .iter()
        .zip(param_values(&m))
        .map(|(i, v)| {
            if i.name.contains(".lora.") {
                v.iter().map(|_| rng.random_range(-bound..bound)).collect()
            } else {
                v
            }
        })
        .collect();
    set_param_values(m, &values)
}

#[test]
fn lora_starts_as_the_base_and_merged_equals_unmerged() {
    let device = dev();
    let c = PolicyConfig::tiny();
    let base = randomized(&c, 21);
    let input = base.fake_input(2, 0, &device);
    let noisy = Tensor::<3>::ones([2, c.horizon, c.action_dim], &device);
    let want = to_vec(base.forward(&input, noisy.clone(), &[0.2, 0.7]));
    let lora = fact_policy::LoraConfig {
        rank: 4,
        alpha: 8.0,
        ..Default::default()
    };
    let adapted = base.with_lora(&lora, 3);
    assert!(adapted.has_lora());
    // B = 0: exactly the base.
    assert_eq!(
        to_vec(adapted.forward(&input, noisy.clone(), &[0.2, 0.7])),
        want
    );
    // Random adapters: merged and unmerged agree to 1e-5.
    let adapted = random_adapters(adapted, 0.2, 22);
    let unmerged = to_vec(adapted.forward(&input, noisy.clone(), &[0.2, 0.7]));
    let merged_model = adapted.merge_lora();
    assert!(!merged_model.has_lora());
    let merged = to_vec(merged_model.forward(&input, noisy, &[0.2, 0.7]));
    let worst = unmerged
        .iter()
        .zip(&merged)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(worst < 1e-5, "merged and unmerged differ by {worst}");
    assert!(
        unmerged
            .iter()
            .zip(&want)
            .any(|(a, b)| (a - b).abs() > 1e-3),
        "adapters had no effect"
    );
}

/// The cached sampler on a model whose LoRA adapters are not merged gives the actions of the
/// joint network and of the merged model: its fused projections carry the adapters too.
#[test]
fn the_cached_sampler_of_an_unmerged_lora_model_is_the_merged_models() {
    let device = dev();
    for variant in VARIANTS {
        let c = PolicyConfig::tiny().with_variant(variant);
        let lora = fact_policy::LoraConfig {
            rank: 4,
            alpha: 8.0,
            ..Default::default()
        };
        let adapted = randomized(&c, 31).with_lora(&lora, 3);
        let adapted = random_adapters(adapted, 0.3, 32);
        let input = adapted.fake_input(2, 0, &device);
        let mut rng = ChaCha8Rng::seed_from_u64(33);
        let noise = draw_noise(&mut rng, 2, c.horizon, c.action_dim);
        let cached = sample(
            &adapted,
            &InferenceWeights::new(&adapted),
            &input,
            noise.clone(),
            6,
        );
        let joint = sample_uncached(&adapted, &input, noise.clone(), 6);
        let merged = adapted.clone().merge_lora();
        let of_merged = sample(&merged, &InferenceWeights::new(&merged), &input, noise, 6);
        let worst = |a: &[f32], b: &[f32]| {
            a.iter()
                .zip(b)
                .map(|(x, y)| (x - y).abs())
                .fold(0.0f32, f32::max)
        };
        assert!(
            worst(&cached, &joint) < 1e-4,
            "{variant:?}: cached and joint differ by {}",
            worst(&cached, &joint)
        );
        assert!(
            worst(&cached, &of_merged) < 1e-4,
            "{variant:?}: unmerged and merged differ by {}",
            worst(&cached, &of_merged)
        );
    }
}

#[test]
fn a_spatial_softmax_keypoint_lands_on_the_brightest_spot_and_reads_its_features() {
    use fact_policy::backbone::spatial_keypoints;
    let (h, w) = (5, 7);
    for (r, col) in [(0, 0), (2, 3), (4, 6), (1, 5)] {
        // One channel, zero but at (r, col); the keypoint's logit is 40 x the channel.
        let mut v = vec![0.0f32; h * w];
        v[r * w + col] = 1.0;
        let map = Tensor::<1>::from_data(TensorData::new(v, [h * w]), &dev()).reshape([1, 1, h, w]);
        let mut init = fact_nn::Init::new(1, &dev());
        let logits = fact_nn::Linear::zeros(&mut init, 1, 1, true);
        let logits = set_param_values(logits, &[vec![40.0], vec![0.0]]);
        let k = to_vec(spatial_keypoints(map, &logits));
        let (x, y) = (2.0 * col as f32 / 6.0 - 1.0, 2.0 * r as f32 / 4.0 - 1.0);
        assert!(
            (k[0] - x).abs() < 1e-3 && (k[1] - y).abs() < 1e-3,
            "({r}, {col}): {k:?}"
        );
        assert!((k[2] - 1.0).abs() < 1e-3, "the feature there: {k:?}");
    }
}

/// The config's parts: left out, each takes the small preset's values; written and read back,
/// the same config; every size named by its part in errors; and the old flat layout (every
/// size at the top, as configs and checkpoints before format 3 hold it) reads into the same
/// config, a size given both ways refused naming both.
#[test]
fn policy_configs_read_by_part_and_in_the_old_flat_layout() {
    let small = PolicyConfig::small();
    assert_eq!(PolicyConfig::from_toml("").unwrap(), small);
    assert_eq!(
        PolicyConfig::from_toml("[vision]\nimage_size = 32\n")
            .unwrap()
            .vision
            .cnn_channels,
        small.vision.cnn_channels
    );
    let tiny = PolicyConfig::tiny();
    let mut k = tiny.clone();
    k.vision.encoder = ImageEncoder::Keypoints;
    k.vision.keypoints = 3;
    for c in [&small, &tiny, &k] {
        let json = serde_json::to_string(c).unwrap();
        assert_eq!(&serde_json::from_str::<PolicyConfig>(&json).unwrap(), c);
        let text = toml::to_string(c).unwrap();
        assert!(
            [
                "[vision]",
                "[language]",
                "[attention]",
                "[backbone]",
                "[expert]"
            ]
            .iter()
            .all(|p| text.contains(p))
                && !text.contains("d_backbone"),
            "{text}"
        );
        assert_eq!(&PolicyConfig::from_toml(&text).unwrap(), c);
    }
    // The tiny preset as a flat config of before the parts, with its image head in [vision].
    let flat = "horizon = 4\nstate_dim = 8\nimage_size = 16\ncnn_channels = [4, 8]\nimage_grid = 2\n\
        vocab_size = 64\nmax_text_tokens = 6\nd_backbone = 16\nd_expert = 16\nlayers = 2\n\
        heads = 2\nkv_heads = 2\nhead_dim = 8\nmlp_backbone = 32\nmlp_expert = 32\n\
        [vision]\nencoder = \"keypoints\"\nkeypoints = 3\n";
    assert_eq!(PolicyConfig::from_toml(flat).unwrap(), k);
    let both = PolicyConfig::from_toml("image_size = 16\n[vision]\nimage_size = 32\n");
    let msg = format!("{both:?}");
    assert!(
        msg.contains("vision.image_size") && msg.contains("image_size"),
        "{msg}"
    );
    // A part given in part takes the rest from the small preset.
    let wide = PolicyConfig::from_toml("[expert]\nwidth = 96\n").unwrap();
    assert_eq!((wide.expert.width, wide.expert.mlp), (96, small.expert.mlp));
    let kind = PolicyConfig::from_toml("[backbone]\nkind = \"paligemma\"\n");
    assert!(format!("{kind:?}").contains("paligemma"), "{kind:?}");
    let both = PolicyConfig::from_toml("d_expert = 16\n[expert]\nwidth = 16\nmlp = 8\n");
    assert!(format!("{both:?}").contains("d_expert"), "{both:?}");
    for (text, field) in [
        (
            "[vision]\nencoder = \"keypoints\"\nkeypoints = 0\n",
            "vision.keypoints",
        ),
        ("[vision]\ngrid = 3\n", "vision.grid"),
        ("[attention]\nheads = 3\n", "attention.kv_heads"),
        ("[expert]\nwidth = 63\nmlp = 8\n", "expert.width"),
        ("[language]\nvocab_size = 2\n", "language.vocab_size"),
    ] {
        let bad = PolicyConfig::from_toml(text);
        assert!(
            matches!(&bad, Err(fact_policy::PolicyError::Config { field: f, .. }) if f == field),
            "{text}: {bad:?}"
        );
    }
    for text in [
        "[vision]\nencoder = \"pixels\"\n",
        "[attention]\ndepth = 2\n",
    ] {
        let bad = PolicyConfig::from_toml(text);
        let word = if text.contains("pixels") {
            "pixels"
        } else {
            "depth"
        };
        assert!(format!("{bad:?}").contains(word), "{bad:?}");
    }
}

/// An image encoder written from one model goes into another in full and in nothing else; a
/// policy of another image size, or a file with a stray or missing tensor, is refused naming it.
#[test]
fn an_image_encoder_file_moves_exactly_the_encoder_between_policies() {
    use fact_policy::checkpoint::is_image_encoder_param;
    use fact_policy::{load_image_encoder, write_image_encoder};
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("encoder.safetensors");
    for (_, vision, cfg) in configs("tiny") {
        let source = PolicyModel::new(&cfg, 1, &dev());
        write_image_encoder(&path, &source.backbone, &cfg, BTreeMap::new()).unwrap();
        let target = PolicyModel::new(&cfg, 2, &dev());
        let before = param_values(&target);
        let (loaded, n) = load_image_encoder(target, &path).unwrap();
        let after = param_values(&loaded);
        let src = param_values(&source);
        let mut encoder_values = 0;
        for (k, info) in param_info(&loaded).iter().enumerate() {
            if is_image_encoder_param(&info.name) {
                assert_eq!(after[k], src[k], "{} ({vision:?}) not taken", info.name);
                encoder_values += after[k].len();
            } else {
                assert_eq!(after[k], before[k], "{} changed", info.name);
            }
        }
        assert_eq!(n, encoder_values);
        // Every parameter the encoder counts as its own is in the file.
        let counted = PolicyModel::param_counts(&cfg)
            .into_iter()
            .find(|(part, _)| *part == "backbone.vision")
            .unwrap()
            .1;
        assert_eq!(n, counted, "{vision:?}");
        assert!(
            n > 0
                && param_info(&loaded)
                    .iter()
                    .any(|i| i.name.starts_with("backbone.cnn."))
        );

        // Another image size: refused, naming the file and the entry.
        let mut other = cfg.clone();
        other.vision.image_size *= 2;
        let err = load_image_encoder(PolicyModel::new(&other, 2, &dev()), &path)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("encoder.safetensors") && err.contains("fact.encoder"),
            "{err}"
        );
    }
    // A checkpoint is not an encoder file: it has no spec.
    let cfg = PolicyConfig::tiny();
    let model = PolicyModel::new(&cfg, 1, &dev());
    let ck = dir.path().join("checkpoint.safetensors");
    fact_policy::write_checkpoint(
        &ck,
        &model,
        &fact_policy::NormStats::identity(cfg.state_dim, cfg.action_dim),
        Vec::new(),
        BTreeMap::new(),
    )
    .unwrap();
    let err = load_image_encoder(PolicyModel::new(&cfg, 2, &dev()), &ck)
        .unwrap_err()
        .to_string();
    assert!(err.contains("fact.encoder"), "{err}");

    // An encoder file with one more tensor (the text embedding), or one fewer.
    write_image_encoder(&path, &model.backbone, &cfg, BTreeMap::new()).unwrap();
    let (tensors, meta) = fact_nn::params::read_safetensors(&path).unwrap();
    let text = to_vec(model.backbone.text_emb.val());
    let stored = || -> Vec<fact_nn::params::TensorOut<'_>> {
        tensors
            .iter()
            .map(|(name, t)| fact_nn::params::TensorOut {
                name: name.clone(),
                shape: t.shape.clone(),
                values: &t.values,
            })
            .collect()
    };
    let mut out = stored();
    let dropped = out.pop().unwrap().name;
    let fewer = dir.path().join("fewer.safetensors");
    fact_nn::params::write_safetensors(&fewer, &out, &meta).unwrap();
    let err = load_image_encoder(PolicyModel::new(&cfg, 2, &dev()), &fewer)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains(&dropped) && err.contains("fewer.safetensors"),
        "{err}"
    );
    let mut more = stored();
    more.push(fact_nn::params::TensorOut {
        name: "backbone.text_emb".into(),
        shape: model.backbone.text_emb.val().dims().to_vec(),
        values: &text,
    });
    let stray = dir.path().join("stray.safetensors");
    fact_nn::params::write_safetensors(&stray, &more, &meta).unwrap();
    let err = load_image_encoder(PolicyModel::new(&cfg, 2, &dev()), &stray)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("backbone.text_emb") && err.contains("stray.safetensors"),
        "{err}"
    );
}

#[test]
fn the_localisation_head_adds_three_outputs_and_changes_nothing_else() {
    for variant in VARIANTS {
        let plain_c = PolicyConfig::tiny().with_variant(variant);
        let c = PolicyConfig {
            localise_head: true,
            ..plain_c.clone()
        };
        c.validate().unwrap();
        let (plain, with) = (
            PolicyModel::new(&plain_c, 4, &dev()),
            PolicyModel::new(&c, 4, &dev()),
        );
        let (pi, wi) = (param_info(&plain), param_info(&with));
        let extra: Vec<&str> = wi
            .iter()
            .filter(|p| !pi.iter().any(|q| q.name == p.name))
            .map(|p| p.name.as_str())
            .collect();
        assert_eq!(extra, ["localise.weight", "localise.bias"], "{variant:?}");
        let built: usize = wi.iter().map(|p| p.shape.iter().product::<usize>()).sum();
        let counted: usize = PolicyModel::param_counts(&c).iter().map(|(_, n)| n).sum();
        assert_eq!(built, counted, "{variant:?}");
        // Every other weight is drawn as without the head.
        let (pv, wv) = (param_values(&plain), param_values(&with));
        for (k, p) in pi.iter().enumerate() {
            let j = wi.iter().position(|q| q.name == p.name).unwrap();
            assert_eq!(pv[k], wv[j], "{variant:?} {}", p.name);
        }
        let input = plain.fake_input(2, 0, &dev());
        let noisy = Tensor::<3>::ones([2, c.horizon, c.action_dim], &dev());
        let (a, none) = plain.forward_with_heads(&input, noisy.clone(), &[0.3, 0.8]);
        let (b, head) = with.forward_with_heads(&input, noisy, &[0.3, 0.8]);
        assert!(none.localised.is_none());
        assert_eq!(to_vec(a), to_vec(b), "{variant:?}");
        assert_eq!(head.localised.expect("the head's output").dims(), [2, 3]);
        // Stored configs say so only when it is on (checkpoints store them as JSON).
        let json = serde_json::to_string(&plain_c).unwrap();
        assert!(!json.contains("localise_head"), "{json}");
        let json = serde_json::to_string(&c).unwrap();
        assert_eq!(serde_json::from_str::<PolicyConfig>(&json).unwrap(), c);
    }
}
