//! Contract tests over every force method and ablation.

use std::collections::BTreeMap;

use burn::tensor::{Device, Tensor, TensorData};
use fact_core::{ForceWindow, HISTORY_LEN, Observation, WINDOW_LEN, WRENCH_DIM};
use fact_nn::params::{copy_matching, param_grads, param_info};
use fact_nn::to_vec;
use fact_policy::flow::{FlowTargets, draw_noise, flow_loss, sample};
use fact_policy::force::{
    FactConfig, ForceVlaConfig, MethodSpec, TaVlaConfig, TcnPool, window_in_contact, wrench_input,
};
use fact_policy::{
    ForceConfig, ForceMethod, InferenceWeights, NormStats, PolicyConfig, PolicyModel, Variant,
    prepare_input,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

mod common;
use common::{observation, randomized};

/// Every force method but the plain policy's, by its name: a method added to
/// `ForceMethod::NAMES` is under every contract test here.
fn methods() -> Vec<ForceMethod> {
    let all: Vec<ForceMethod> = ForceMethod::NAMES
        .iter()
        .map(|n| n.parse().unwrap())
        .collect();
    assert!(matches!(all[0], ForceMethod::None));
    all[1..].to_vec()
}

/// The tiny policy with FACT as `f` sets it.
fn tiny_fact(f: FactConfig) -> PolicyConfig {
    PolicyConfig::tiny().with_force(ForceMethod::Fact(f), false)
}

/// The tiny FACT policy with FACT's defaults, its weights random (seed 3), and the one with
/// `option`, given those weights wherever they match: `option`'s config, the two models and
/// the second's parameters that had no match.
fn default_and(
    option: FactConfig,
    device: &Device,
) -> (PolicyConfig, PolicyModel, PolicyModel, Vec<String>) {
    let plain = randomized(
        PolicyModel::new(&tiny_fact(FactConfig::default()), 1, device),
        3,
    );
    let cfg = tiny_fact(option);
    let (m, unmatched) = copy_matching(PolicyModel::new(&cfg, 1, device), &plain);
    (cfg, plain, m, unmatched)
}

fn norm(c: &PolicyConfig) -> NormStats {
    NormStats::identity(c.state_dim, c.action_dim)
}

#[test]
fn a_force_model_fresh_from_a_base_gives_exactly_the_base_actions() {
    let device = Device::flex();
    for variant in [Variant::Pi05, Variant::Pi0, Variant::Pi0Adarms] {
        let base_cfg = PolicyConfig::tiny().with_variant(variant);
        let base = randomized(PolicyModel::new(&base_cfg, 1, &device), 2);
        let obs = [
            observation(&base_cfg, -4.0, 3),
            observation(&base_cfg, 0.0, 4),
        ];
        let refs: Vec<&Observation> = obs.iter().collect();
        let base_in = prepare_input(&base_cfg, &norm(&base_cfg), &refs, &[0, 1], &device).unwrap();
        let noisy = Tensor::<3>::from_data(
            TensorData::new(
                (0..2 * base_cfg.horizon * base_cfg.action_dim)
                    .map(|i| (i as f32 * 0.7).sin())
                    .collect::<Vec<_>>(),
                [2, base_cfg.horizon, base_cfg.action_dim],
            ),
            &device,
        );
        let want = to_vec(base.forward(&base_in, noisy.clone(), &[0.3, 0.9]));
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let noise = draw_noise(&mut rng, 2, base_cfg.horizon, base_cfg.action_dim);
        let want_sample = sample(
            &base,
            &InferenceWeights::new(&base),
            &base_in,
            noise.clone(),
            10,
        );
        for method in methods() {
            let cfg = base_cfg.clone().with_force(method.clone(), false);
            let (m, unmatched) = copy_matching(PolicyModel::new(&cfg, 7, &device), &base);
            assert!(
                !unmatched.is_empty() && unmatched.iter().all(|n| n.starts_with("force.")),
                "{unmatched:?}"
            );
            let input = prepare_input(&cfg, &norm(&cfg), &refs, &[0, 1], &device).unwrap();
            assert!(input.wrench.is_some());
            let got = to_vec(m.forward(&input, noisy.clone(), &[0.3, 0.9]));
            assert_eq!(
                got, want,
                "{variant:?} {method:?}: forward differs from the base"
            );
            let got_sample = sample(&m, &InferenceWeights::new(&m), &input, noise.clone(), 10);
            assert_eq!(
                got_sample, want_sample,
                "{variant:?} {method:?}: sampling differs from the base"
            );
        }
    }
}

/// Gradients of every force parameter for the loss of sample `which` of the batch.
fn force_grads(
    m: &PolicyModel,
    cfg: &PolicyConfig,
    obs: &[Observation],
    which: usize,
) -> BTreeMap<String, Vec<f32>> {
    force_grads_at(m, cfg, obs, which, None)
}

/// [`force_grads`] with the batch's flow times set to `tau` where given.
fn force_grads_at(
    m: &PolicyModel,
    cfg: &PolicyConfig,
    obs: &[Observation],
    which: usize,
    tau: Option<&[f32]>,
) -> BTreeMap<String, Vec<f32>> {
    let device = Device::flex().autodiff();
    let refs: Vec<&Observation> = obs.iter().collect();
    let input = prepare_input(cfg, &norm(cfg), &refs, &[0, 1], &device).unwrap();
    let b = obs.len();
    let n = b * cfg.horizon * cfg.action_dim;
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let actions: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
    let t = FlowTargets::draw(
        actions,
        vec![1.0; b * cfg.horizon],
        b,
        &fact_policy::NoiseSchedule::Uniform,
        &mut rng,
    );
    let mut t = t;
    if let Some(tau) = tau {
        t.tau = tau.to_vec();
    }
    let (_, per) = flow_loss(m, &input, &t);
    let mut grads = per.narrow(0, which, 1).sum().backward();
    param_info(m)
        .into_iter()
        .zip(param_grads(m, &mut grads))
        .filter(|(i, _)| i.name.starts_with("force."))
        .map(|(i, g)| (i.name, g.unwrap_or_default()))
        .collect()
}

#[test]
fn the_contact_gate_blocks_exactly_the_non_contact_gradients() {
    let device = Device::flex().autodiff();
    let cfg = tiny_fact(FactConfig::default());
    let m = randomized(PolicyModel::new(&cfg, 1, &device), 3);
    // Sample 0 reads 0.2 N (no contact), sample 1 reads 6 N.
    let obs = vec![observation(&cfg, -0.2, 1), observation(&cfg, -6.0, 2)];
    assert!(!window_in_contact(&obs[0].wrench.0, 0.5) && window_in_contact(&obs[1].wrench.0, 0.5));
    let free = force_grads(&m, &cfg, &obs, 0);
    assert!(!free.is_empty());
    for (name, g) in &free {
        assert!(
            g.iter().all(|v| *v == 0.0),
            "{name}: gradient reached a non-contact sample"
        );
    }
    let touch = force_grads(&m, &cfg, &obs, 1);
    for (name, g) in &touch {
        assert!(
            g.iter().any(|v| *v != 0.0),
            "{name}: no gradient from a contact sample"
        );
    }
    // Without the gate (the "w/o grad th" ablation) the non-contact sample trains the encoder.
    let cfg = PolicyConfig::tiny().with_force(
        ForceMethod::Fact(FactConfig {
            gate: false,
            ..FactConfig::default()
        }),
        false,
    );
    let m = randomized(PolicyModel::new(&cfg, 1, &device), 3);
    let open = force_grads(&m, &cfg, &obs, 0);
    assert!(open.values().all(|g| g.iter().any(|v| *v != 0.0)));
}

/// The flow-time gate (`tau_gate`, not in the paper): a contact sample whose tau lies below
/// it passes no gradient into the force path, one above it does; without the gate both do.
#[test]
fn the_tau_gate_blocks_the_force_gradient_of_small_flow_times_only() {
    let device = Device::flex().autodiff();
    // Two contact samples (6 N each).
    let base = tiny_fact(FactConfig::default());
    let obs = vec![observation(&base, -6.0, 1), observation(&base, -6.0, 2)];
    let tau = [0.1, 0.6];
    for (gate, blocked) in [(0.3, true), (0.0, false)] {
        let cfg = tiny_fact(FactConfig {
            tau_gate: gate,
            ..FactConfig::default()
        });
        let m = randomized(PolicyModel::new(&cfg, 1, &device), 3);
        let low = force_grads_at(&m, &cfg, &obs, 0, Some(&tau));
        let high = force_grads_at(&m, &cfg, &obs, 1, Some(&tau));
        assert!(!low.is_empty());
        for (name, g) in &low {
            assert_eq!(
                g.iter().all(|v| *v == 0.0),
                blocked,
                "tau_gate {gate}, {name}: tau 0.1"
            );
        }
        for (name, g) in &high {
            assert!(
                g.iter().any(|v| *v != 0.0),
                "tau_gate {gate}, {name}: tau 0.6"
            );
        }
    }
    // It needs the contact gate, and lies in [0, 1).
    let bad = |f: FactConfig| {
        PolicyConfig::tiny()
            .with_force(ForceMethod::Fact(f), false)
            .validate()
    };
    assert!(
        bad(FactConfig {
            tau_gate: 0.2,
            gate: false,
            ..FactConfig::default()
        })
        .is_err()
    );
    assert!(
        bad(FactConfig {
            tau_gate: 1.0,
            ..FactConfig::default()
        })
        .is_err()
    );
}

#[test]
fn force_to_noise_keeps_shapes_and_replaces_the_readings() {
    let device = Device::flex();
    let c = PolicyConfig::tiny();
    let obs = [observation(&c, -5.0, 1), observation(&c, 0.0, 2)];
    let refs: Vec<&Observation> = obs.iter().collect();
    let stats = norm(&c);
    let real = ForceConfig {
        method: ForceMethod::Fact(FactConfig::default()),
        noise: false,
    };
    let noisy = ForceConfig {
        noise: true,
        ..real.clone()
    };
    let a = wrench_input(&real, 0.5, &stats, &refs, &[1, 2], &device).unwrap();
    let b = wrench_input(&noisy, 0.5, &stats, &refs, &[1, 2], &device).unwrap();
    let b2 = wrench_input(&noisy, 0.5, &stats, &refs, &[1, 2], &device).unwrap();
    let b3 = wrench_input(&noisy, 0.5, &stats, &refs, &[3, 4], &device).unwrap();
    assert_eq!(a.current.dims(), b.current.dims());
    assert_eq!(a.history.dims(), b.history.dims());
    let (va, vb) = (to_vec(a.current.clone()), to_vec(b.current.clone()));
    assert!(va.iter().zip(&vb).filter(|(x, y)| x != y).count() > va.len() * 9 / 10);
    assert_eq!(vb, to_vec(b2.current.clone()), "same seeds, same noise");
    assert_ne!(vb, to_vec(b3.current), "other seeds, other noise");
    // Standard normal: mean near 0, variance near 1.
    let h = to_vec(b.history);
    let mean = h.iter().sum::<f32>() / h.len() as f32;
    let var = h.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / h.len() as f32;
    assert!(
        mean.abs() < 0.05 && (var - 1.0).abs() < 0.05,
        "mean {mean} var {var}"
    );
    assert_eq!(a.contact, vec![1.0, 0.0]);
}

#[test]
fn added_parameters_match_the_built_encoders_and_the_papers_sizes() {
    let device = Device::flex();
    for method in methods() {
        let cfg = PolicyConfig::tiny().with_force(method.clone(), false);
        let m = PolicyModel::new(&cfg, 1, &device);
        let built: usize = param_info(&m)
            .iter()
            .filter(|p| p.name.starts_with("force."))
            .map(|p| p.shape.iter().product::<usize>())
            .sum();
        let counted: usize = PolicyModel::param_counts(&cfg)
            .iter()
            .filter(|(k, _)| k.starts_with("force."))
            .map(|(_, n)| n)
            .sum();
        assert_eq!(built, counted, "{method:?}");
    }
    // At pi0.5's widths: FACT about 2.2 M, TA-VLA about 2.1 M, ForceVLA about 45 M (paper
    // table A.2).
    let added = |method| -> usize {
        PolicyModel::param_counts(&PolicyConfig::pi05_base().with_force(method, false))
            .iter()
            .filter(|(k, _)| k.starts_with("force."))
            .map(|(_, n)| n)
            .sum()
    };
    let fact = added(ForceMethod::Fact(FactConfig::default()));
    let tavla = added(ForceMethod::TaVla(TaVlaConfig::default()));
    assert!((2_000_000..2_500_000).contains(&fact), "FACT adds {fact}");
    assert!(
        (1_900_000..2_400_000).contains(&tavla),
        "TA-VLA adds {tavla}"
    );
    // ForceVLA about 45 M.
    let forcevla = added(ForceMethod::ForceVla(ForceVlaConfig::default()));
    assert!(
        (40_000_000..50_000_000).contains(&forcevla),
        "ForceVLA adds {forcevla}"
    );
}

#[test]
fn streaming_history_cache_gives_the_same_actions_and_encodes_only_new_windows() {
    for (pool, fall_feature, fall_gamma) in [
        (TcnPool::Last, 0.0, 0.0),
        (TcnPool::Max, 0.0, 0.0),
        (TcnPool::Last, 2.0, 0.0),
        (TcnPool::Last, 0.0, 2.0),
    ] {
        streaming_history_cache_with(pool, fall_feature, fall_gamma);
    }
}

fn streaming_history_cache_with(pool: TcnPool, fall_feature: f32, fall_gamma: f32) {
    let device = Device::flex();
    let f = FactConfig {
        pool,
        fall_feature,
        fall_gamma,
        ..FactConfig::default()
    };
    let cfg = tiny_fact(f);
    let build = || {
        let model = randomized(PolicyModel::new(&cfg, 1, &device), 8);
        fact_policy::Policy::new(model, norm(&cfg), device.clone())
    };
    let (warm, cold) = (build(), build());
    let mut obs = observation(&cfg, -3.0, 1);
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    for step in 0..4 {
        if step > 0 {
            // The history shifts by one window per step; the old current window enters it.
            obs.push_window(ForceWindow(
                (0..WINDOW_LEN * WRENCH_DIM)
                    .map(|_| rng.random_range(-4.0..0.5))
                    .collect(),
            ));
        }
        let a = warm.predict(&obs, 9).unwrap();
        // The current window is encoded too (its token), and reused when it enters the
        // history at the next step: one new window per step.
        assert_eq!(
            warm.window_cache().len(),
            HISTORY_LEN + 1 + step,
            "step {step}: one new window per step"
        );
        cold.reset();
        let b = cold.predict(&obs, 9).unwrap();
        for (x, y) in a.data.iter().zip(&b.data) {
            assert!((x - y).abs() < 1e-5, "{pool:?} step {step}: {x} vs {y}");
        }
    }
    warm.reset();
    assert!(warm.window_cache().is_empty());
}

/// The sampler's fast path (prefix cache, fused weights) gives the actions of the plain joint
/// network for every force method fed a real wrench, so no force path (delta-gamma on every
/// norm, history tokens, gates, ForceVLA's offset) is lost at inference.
#[test]
fn cached_sampling_matches_the_joint_network_for_every_force_method() {
    let device = Device::flex();
    // FACT's options beside the defaults: max-pooled TCN steps, the action head, the fall
    // feature, the click latch.
    let options = ForceMethod::Fact(FactConfig {
        pool: TcnPool::Max,
        predict_actions: true,
        fall_feature: 2.0,
        fall_gamma: 2.0,
        ..FactConfig::default()
    });
    for method in methods().into_iter().chain([options]) {
        let cfg = PolicyConfig::tiny().with_force(method.clone(), false);
        let m = randomized(PolicyModel::new(&cfg, 1, &device), 5);
        let obs = [observation(&cfg, -4.0, 7), observation(&cfg, 0.0, 8)];
        let refs: Vec<&Observation> = obs.iter().collect();
        let input = prepare_input(&cfg, &norm(&cfg), &refs, &[0, 1], &device).unwrap();
        assert!(input.wrench.is_some());
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let noise = draw_noise(&mut rng, 2, cfg.horizon, cfg.action_dim);
        let w = InferenceWeights::new(&m);
        let fast = sample(&m, &w, &input, noise.clone(), 4);
        let slow = fact_policy::flow::sample_uncached(&m, &input, noise, 4);
        let worst = fast
            .iter()
            .zip(&slow)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(
            worst < 1e-4,
            "{}: cached and uncached differ by {worst}",
            method_name(&method)
        );
    }
}

fn method_name(m: &ForceMethod) -> String {
    format!("{m:?}").chars().take(60).collect()
}

/// A click inside the current window that keeps the window's mean (a dip and an equal rise)
/// is invisible to the contact-state path, which mean-pools; with the current window's TCN
/// token (the paper's appendix) it reaches the actions on the step it happens.
#[test]
fn a_click_that_keeps_the_window_mean_reaches_the_actions_only_through_the_current_token() {
    let device = Device::flex();
    let actions = |current_token: bool, click: bool| {
        let f = FactConfig {
            current_token,
            ..FactConfig::default()
        };
        let cfg = tiny_fact(f);
        let model = randomized(PolicyModel::new(&cfg, 1, &device), 8);
        let policy = fact_policy::Policy::new(model, norm(&cfg), device.clone());
        let mut obs = observation(&cfg, -3.0, 1);
        if click {
            // fz of samples 10-12 falls by 1.5 N, of samples 13-15 rises by as much.
            for (i, d) in [
                (10, 1.5),
                (11, 1.5),
                (12, 1.5),
                (13, -1.5),
                (14, -1.5),
                (15, -1.5),
            ] {
                obs.wrench.0[i * WRENCH_DIM + 2] += d;
            }
        }
        policy.predict(&obs, 9).unwrap().data
    };
    let moved = |token: bool| {
        let (a, b) = (actions(token, false), actions(token, true));
        a.iter()
            .zip(&b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max)
    };
    assert!(moved(false) < 1e-5, "without the token: {}", moved(false));
    assert!(moved(true) > 1e-4, "with the token: {}", moved(true));
}

/// A fresh checkpoint of `cfg` at `dir/ck.safetensors`, and a copy at `dir/<name>` written
/// after `edit` changed its tensors and metadata (what another tool, an old version or an
/// attacker might have written).
fn edited_checkpoint(
    cfg: &PolicyConfig,
    dir: &std::path::Path,
    name: &str,
    edit: impl FnOnce(&mut fact_nn::params::Tensors, &mut fact_nn::params::Metadata),
) -> (std::path::PathBuf, std::path::PathBuf) {
    use fact_nn::params::{TensorOut, read_safetensors, write_safetensors};
    let path = dir.join("ck.safetensors");
    let model = PolicyModel::new(cfg, 1, &Device::flex());
    fact_policy::checkpoint::write_checkpoint(&path, &model, &norm(cfg), vec![], BTreeMap::new())
        .unwrap();
    let (mut tensors, mut meta) = read_safetensors(&path).unwrap();
    edit(&mut tensors, &mut meta);
    let outs: Vec<TensorOut<'_>> = tensors
        .iter()
        .map(|(n, t)| TensorOut {
            name: n.clone(),
            shape: t.shape.clone(),
            values: &t.values,
        })
        .collect();
    let edited = dir.join(name);
    write_safetensors(&edited, &outs, &meta).unwrap();
    (path, edited)
}

/// A checkpoint of format 1 (before FACT's current-window token) reads with the token off, so
/// its weights give the actions they were trained to give; a new one keeps the setting.
#[test]
fn a_format_1_checkpoint_reads_without_the_current_token() {
    use fact_policy::checkpoint::{Checkpoint, META_FORMAT};
    let cfg = tiny_fact(FactConfig::default());
    let dir = tempfile::tempdir().unwrap();
    // The same file as format 1 wrote it: no `current_token` in the config, format "1".
    let (new, old) = edited_checkpoint(&cfg, dir.path(), "old.safetensors", |_, meta| {
        meta.insert(META_FORMAT.into(), "1".into());
        let policy = meta.get_mut("fact.policy").unwrap();
        *policy = policy
            .replace("\"current_token\":true,", "")
            .replace(",\"current_token\":true", "");
        assert!(!policy.contains("current_token"));
    });
    let token = |p: &std::path::Path| match Checkpoint::read(p).unwrap().policy.force.method {
        ForceMethod::Fact(f) => f.current_token,
        m => panic!("{m:?}"),
    };
    assert!(token(&new));
    assert!(!token(&old));
}

/// A file of a format this fact does not know (a newer fact's) is refused naming the format,
/// not read as the current one.
#[test]
fn a_checkpoint_of_an_unknown_format_is_refused_naming_it() {
    use fact_policy::checkpoint::{Checkpoint, META_FORMAT};
    let dir = tempfile::tempdir().unwrap();
    let (_, future) = edited_checkpoint(
        &PolicyConfig::tiny(),
        dir.path(),
        "future.safetensors",
        |_, meta| {
            meta.insert(META_FORMAT.into(), "9".into());
        },
    );
    let err = Checkpoint::read(&future).unwrap_err().to_string();
    assert!(
        err.contains("future.safetensors") && err.contains("\"9\"") && err.contains("fact.format"),
        "{err}"
    );
}

/// A checkpoint holding a non-finite weight is refused at load, naming the tensor, so it is
/// never sampled or served.
#[test]
fn a_checkpoint_with_a_non_finite_weight_is_refused_naming_the_tensor() {
    let dir = tempfile::tempdir().unwrap();
    let mut name = String::new();
    let (_, bad) = edited_checkpoint(
        &PolicyConfig::tiny(),
        dir.path(),
        "nan.safetensors",
        |t, _| {
            name = t.keys().find(|k| k.contains("expert")).unwrap().clone();
            t.get_mut(&name).unwrap().values[3] = f32::NAN;
        },
    );
    let err = fact_policy::load_policy(&bad, &Device::flex())
        .err()
        .unwrap()
        .to_string();
    assert!(
        err.contains(&name) && err.contains("NaN") && err.contains("nan.safetensors"),
        "{err}"
    );
}

/// Normalisation statistics shorter than the policy's widths (or empty) are refused at load,
/// naming the entry and field, instead of panicking at the first request.
#[test]
fn short_normalisation_statistics_are_refused_at_load() {
    let cfg = PolicyConfig::tiny();
    let dir = tempfile::tempdir().unwrap();
    for (edit, want) in [
        (
            (|n: &mut NormStats| n.state.std.truncate(3)) as fn(&mut NormStats),
            "state.std has 3 values",
        ),
        (
            |n: &mut NormStats| n.action.mean.clear(),
            "action.mean has 0 values",
        ),
        (
            |n: &mut NormStats| n.wrench.q99.pop().map(|_| ()).unwrap(),
            "wrench.q99 has 5",
        ),
    ] {
        let (_, bad) = edited_checkpoint(&cfg, dir.path(), "short.safetensors", |_, meta| {
            let mut stats = norm(&cfg);
            edit(&mut stats);
            meta.insert("fact.norm".into(), serde_json::to_string(&stats).unwrap());
        });
        let err = fact_policy::load_policy(&bad, &Device::flex())
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("fact.norm") && err.contains(want), "{err}");
    }
}

/// An observation whose image claims a shape whose byte count overflows is an error naming
/// the image, not a panic.
#[test]
fn an_image_whose_shape_overflows_is_an_error() {
    let device = Device::flex();
    let cfg = PolicyConfig::tiny();
    let policy = fact_policy::Policy::new(PolicyModel::new(&cfg, 1, &device), norm(&cfg), device);
    let mut obs = observation(&cfg, -1.0, 3);
    obs.images[1].height = usize::MAX / 2;
    obs.images[1].width = 4;
    let err = policy.predict(&obs, 0).unwrap_err().to_string();
    assert!(err.contains("images[1]"), "{err}");
}

/// A checkpoint whose config claims far more parameters than its file holds (a vocabulary of
/// 2e9) is refused before anything is allocated, naming the largest part.
#[test]
fn a_config_larger_than_its_weights_is_refused_before_allocating() {
    let dir = tempfile::tempdir().unwrap();
    let (_, bad) = edited_checkpoint(
        &PolicyConfig::tiny(),
        dir.path(),
        "huge.safetensors",
        |_, meta| {
            let policy = meta.get_mut("fact.policy").unwrap();
            *policy = policy.replace("\"vocab_size\":64", "\"vocab_size\":2000000000");
            assert!(policy.contains("2000000000"));
        },
    );
    let err = fact_policy::load_policy(&bad, &Device::flex())
        .err()
        .unwrap()
        .to_string();
    assert!(
        err.contains("fact.policy") && err.contains("the file holds"),
        "{err}"
    );
}

/// Checkpoint bytes mutated at random (bytes changed, cut, inserted, set to 0xff, metadata
/// JSON edited) are read into a model or refused with an error, never a panic; the fuzz
/// target `read_checkpoint` (`fuzz/`) searches further.
#[test]
fn mutated_checkpoints_never_panic() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny_fact(FactConfig::default());
    let (path, _) = edited_checkpoint(&cfg, dir.path(), "same.safetensors", |_, _| {});
    let base = std::fs::read(&path).unwrap();
    // Where the JSON header ends: mutations there hit the metadata and tensor table.
    let header = 8 + u64::from_le_bytes(base[..8].try_into().unwrap()) as usize;
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    let device = Device::flex();
    let (mut refused, mut loaded) = (0, 0);
    for round in 0..600 {
        let mut b = base.clone();
        // Half the mutations inside the header, where the sizes and shapes are.
        let span = if round % 2 == 0 { header } else { b.len() };
        match rng.random_range(0..5) {
            0 => {
                for _ in 0..rng.random_range(1..8) {
                    let i = rng.random_range(0..span);
                    b[i] = rng.random();
                }
            }
            1 => b.truncate(rng.random_range(0..b.len())),
            2 => {
                let i = rng.random_range(0..span);
                let junk: Vec<u8> = (0..rng.random_range(1..16)).map(|_| rng.random()).collect();
                b.splice(i..i, junk);
            }
            3 => {
                let i = rng.random_range(0..span);
                b[i] = 0xff;
            }
            _ => {
                // A digit of the header (a shape, an offset, a width) made a 9.
                let digits: Vec<usize> = (8..header).filter(|&i| b[i].is_ascii_digit()).collect();
                let i = digits[rng.random_range(0..digits.len())];
                b[i] = b'9';
            }
        }
        let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            fact_policy::Checkpoint::from_bytes(&b, "mutated").and_then(|mut ck| {
                let prefix = if ck.has_ema() { "ema." } else { "model." };
                ck.model(prefix, &device, std::path::Path::new("mutated"))
            })
        }));
        match outcome {
            Ok(Ok(_)) => loaded += 1,
            Ok(Err(e)) => {
                assert!(e.to_string().contains("mutated"), "{e}");
                refused += 1;
            }
            Err(_) => panic!("round {round}: reading mutated checkpoint bytes panicked"),
        }
    }
    assert!(
        refused > 300,
        "only {refused} of 600 mutations were refused ({loaded} loaded)"
    );
}

/// JSON observations mutated at random are parsed and sampled, or refused with an error,
/// never a panic (the `fact sample --observation` path).
#[test]
fn mutated_json_observations_never_panic() {
    let device = Device::flex();
    let cfg = tiny_fact(FactConfig::default());
    let policy = fact_policy::Policy::new(
        randomized(PolicyModel::new(&cfg, 1, &device), 3),
        norm(&cfg),
        device,
    );
    let mut obs = observation(&cfg, -2.0, 4);
    for img in &mut obs.images {
        *img = fact_core::Image::black(4, 4);
    }
    let base = serde_json::to_string(&obs).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut refused = 0;
    for round in 0..400 {
        let mut b = base.clone().into_bytes();
        match rng.random_range(0..3) {
            0 => b.truncate(rng.random_range(0..b.len())),
            1 => {
                let digits: Vec<usize> = (0..b.len()).filter(|&i| b[i].is_ascii_digit()).collect();
                for _ in 0..rng.random_range(1..4) {
                    b[digits[rng.random_range(0..digits.len())]] = b'9';
                }
            }
            _ => {
                let i = rng.random_range(0..b.len());
                b[i] = rng.random_range(b' '..b'~');
            }
        }
        let text = String::from_utf8_lossy(&b).into_owned();
        let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            serde_json::from_str::<Observation>(&text)
                .map_err(|e| e.to_string())
                .and_then(|o| policy.predict(&o, 1).map_err(|e| e.to_string()))
        }));
        match outcome {
            Ok(Ok(_)) => {}
            Ok(Err(_)) => refused += 1,
            Err(_) => panic!("round {round}: a mutated observation panicked: {text:.200}"),
        }
    }
    assert!(
        refused > 100,
        "only {refused} of 400 mutations were refused"
    );
}

#[test]
fn every_force_method_name_reads_back_as_itself_and_others_are_refused_with_the_choices() {
    for name in ForceMethod::NAMES {
        let m: ForceMethod = name.parse().unwrap();
        assert_eq!(m.to_string(), name);
    }
    // Every contract-tested method, ablations combined, is named and read back.
    for m in methods() {
        let back: ForceMethod = m.to_string().parse().unwrap();
        assert_eq!(back.to_string(), m.to_string());
    }
    let all: ForceMethod = "fact-no-gate-no-current-no-history".parse().unwrap();
    assert!(matches!(all, ForceMethod::Fact(f) if !f.gate && !f.current && !f.history));
    assert!(matches!("ta-vla".parse(), Ok(ForceMethod::TaVla(_))));
    for bad in [
        "fakt",
        "fact-no-gate-no-gate",
        "fact-no-history-no-gate",
        "",
        "FACT",
    ] {
        let err = bad.parse::<ForceMethod>().unwrap_err().to_string();
        assert!(
            err.contains(&format!("{bad:?}")) && err.contains("forcevla"),
            "{bad}: {err}"
        );
    }
    for v in [Variant::Pi05, Variant::Pi0, Variant::Pi0Adarms] {
        assert_eq!(v.to_string().parse::<Variant>().unwrap(), v);
    }
    let err = "pi1".parse::<Variant>().unwrap_err().to_string();
    assert!(
        err.contains("\"pi1\"") && err.contains("pi0_adarms"),
        "{err}"
    );
}

/// `fall_feature = w` adds `w` times each window's largest fall of its normalised `fz` to every
/// channel of that window's token, and nothing else: no new weights, the same tokens where a
/// window does not fall, and the setting refused where it cannot apply.
#[test]
fn the_fall_feature_adds_each_windows_fz_fall_to_its_token() {
    let device = Device::flex();
    let (cfg, plain, m, unmatched) = default_and(
        FactConfig {
            fall_feature: 2.5,
            ..FactConfig::default()
        },
        &device,
    );
    assert!(unmatched.is_empty(), "new weights: {unmatched:?}");
    // A rising push (no fall but noise) with a click in one history window and in the
    // current one: fz drops by 2 N for three samples and comes back.
    let mut obs = observation(&cfg, -3.0, 4);
    let click = |w: &mut ForceWindow, at: usize| {
        for i in at..at + 3 {
            w.0[i * WRENCH_DIM + 2] -= 2.0;
        }
    };
    click(&mut obs.history[HISTORY_LEN - 3], 10);
    click(&mut obs.wrench, 20);
    let input = prepare_input(&cfg, &norm(&cfg), &[&obs], &[0], &device).unwrap();
    let tokens = |m: &PolicyModel| to_vec(m.conditioning(&input).extra_tokens.unwrap());
    let (with, without) = (tokens(&m), tokens(&plain));
    // The expected falls, from the normalised windows the encoder reads, by brute force.
    let w = input.wrench.as_ref().unwrap();
    let windows: Vec<&[f32]> = w
        .history_host
        .chunks_exact(WINDOW_LEN * WRENCH_DIM)
        .chain([w.current_host.as_slice()])
        .collect();
    let d = with.len() / windows.len();
    assert_eq!(windows.len(), HISTORY_LEN + 1);
    let mut falls = Vec::new();
    for (k, win) in windows.iter().enumerate() {
        let fz: Vec<f32> = win.iter().skip(2).step_by(WRENCH_DIM).copied().collect();
        let fall = (0..fz.len())
            .flat_map(|i| (i..fz.len()).map(move |j| (i, j)))
            .map(|(i, j)| fz[i] - fz[j])
            .fold(0.0f32, f32::max);
        falls.push(fall);
        for c in 0..d {
            let got = with[k * d + c] - without[k * d + c];
            assert!(
                (got - 2.5 * fall).abs() < 1e-4,
                "window {k} channel {c}: {got} against 2.5 x {fall}"
            );
        }
    }
    // The clicked windows fall far more than the noisy steady ones.
    let steady = falls[..HISTORY_LEN - 3]
        .iter()
        .copied()
        .fold(0.0f32, f32::max);
    assert!(falls[HISTORY_LEN - 3] > 5.0 * steady, "{falls:?}");
    assert!(falls[HISTORY_LEN] > 5.0 * steady, "{falls:?}");
    // Refused where it cannot apply, naming the field.
    for (fall_feature, history) in [(-1.0, true), (f32::NAN, true), (1.0, false)] {
        let bad = FactConfig {
            fall_feature,
            history,
            ..FactConfig::default()
        };
        let err = bad.validate(&cfg.force_dims()).unwrap_err();
        assert_eq!(err.0, "force.fall_feature", "{fall_feature} {history}");
    }
}

/// `fall_gamma = w` widens the contact-state MLP's first layer by one input, the click latch:
/// a click anywhere in the history moves delta-gamma (and wherever it lies, by the same
/// amount), where without the latch a history click leaves delta-gamma as it was; the setting
/// is refused where it cannot apply.
#[test]
fn the_click_latch_brings_a_history_click_into_delta_gamma() {
    let device = Device::flex();
    let plain_cfg = tiny_fact(FactConfig::default());
    let (cfg, plain, m, unmatched) = default_and(
        FactConfig {
            fall_gamma: 2.0,
            ..FactConfig::default()
        },
        &device,
    );
    assert_eq!(unmatched, ["force.Fact.state1.weight"]);
    let m = randomized(m, 4);
    // A rising push; one window with a 2 N click for three samples, as the oldest of the
    // history or its third newest, or none.
    let push = observation(&cfg, -3.0, 4);
    let mut click = push.history[HISTORY_LEN - 3].clone();
    for i in 10..13 {
        click.0[i * WRENCH_DIM + 2] -= 2.0;
    }
    let clicked = |k: usize| {
        let mut o = push.clone();
        o.history[k] = click.clone();
        o
    };
    let (old, new) = (clicked(0), clicked(HISTORY_LEN - 3));
    let delta_gamma = |m: &PolicyModel, c: &PolicyConfig, o: &Observation| {
        let input = prepare_input(c, &norm(c), &[o], &[0], &device).unwrap();
        to_vec(m.conditioning(&input).delta_gamma.unwrap())
    };
    let gap = |a: &[f32], b: &[f32]| {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max)
    };
    let (steady, at_old, at_new) = (
        delta_gamma(&m, &cfg, &push),
        delta_gamma(&m, &cfg, &old),
        delta_gamma(&m, &cfg, &new),
    );
    assert!(
        gap(&steady, &at_new) > 1e-3,
        "the latch does not move delta-gamma"
    );
    assert!(
        gap(&at_old, &at_new) < 1e-6,
        "the latch depends on where the click lies"
    );
    assert_eq!(
        delta_gamma(&plain, &plain_cfg, &push),
        delta_gamma(&plain, &plain_cfg, &new),
        "without the latch a history click reaches delta-gamma"
    );
    // Refused where it cannot apply, naming the field.
    for (fall_gamma, current) in [(-1.0, true), (f32::INFINITY, true), (1.0, false)] {
        let bad = FactConfig {
            fall_gamma,
            current,
            ..FactConfig::default()
        };
        let err = bad.validate(&cfg.force_dims()).unwrap_err();
        assert_eq!(err.0, "force.fall_gamma", "{fall_gamma} {current}");
    }
}

#[test]
fn the_force_action_head_reads_the_force_tokens_behind_the_gate_and_changes_no_action() {
    let device = Device::flex().autodiff();
    let (cfg, plain, m, unmatched) = default_and(
        FactConfig {
            predict_actions: true,
            ..FactConfig::default()
        },
        &device,
    );
    assert_eq!(
        unmatched,
        ["force.Fact.predict.weight", "force.Fact.predict.bias"]
    );
    // Sample 0 reads 0.2 N (no contact), 1 and 2 differ only in how hard they push.
    let obs = [
        observation(&cfg, -0.2, 1),
        observation(&cfg, -3.0, 2),
        observation(&cfg, -6.0, 2),
    ];
    let refs: Vec<&Observation> = obs.iter().collect();
    let input = prepare_input(&cfg, &norm(&cfg), &refs, &[0, 1, 2], &device).unwrap();
    let (b, h, a) = (3, cfg.horizon, cfg.action_dim);
    let noisy = Tensor::<3>::from_data(
        TensorData::new(
            (0..b * h * a)
                .map(|i| (i as f32 * 0.3).cos())
                .collect::<Vec<_>>(),
            [b, h, a],
        ),
        &device,
    );
    let tau = [0.2, 0.5, 0.8];
    let (v, heads) = m.forward_with_heads(&input, noisy.clone(), &tau);
    let (want, none) = plain.forward_with_heads(&input, noisy.clone(), &tau);
    assert_eq!(to_vec(v), to_vec(want), "the head changed the velocity");
    assert!(none.force_actions.is_none());
    let pred = heads.force_actions.expect("the head's chunk");
    assert_eq!(pred.dims(), [b, h * a]);
    let rows = to_vec(pred);
    assert_ne!(
        rows[h * a..2 * h * a],
        rows[2 * h * a..],
        "the push did not reach it"
    );
    // Like every encoder output, the head's input is gated: a non-contact sample's chunk
    // trains the head but none of the encoder.
    let grads_of = |row: usize| -> BTreeMap<String, Vec<f32>> {
        let pred = m
            .forward_with_heads(&input, noisy.clone(), &tau)
            .1
            .force_actions;
        let mut g = pred.unwrap().narrow(0, row, 1).sum().backward();
        param_info(&m)
            .into_iter()
            .zip(param_grads(&m, &mut g))
            .filter(|(i, _)| i.name.starts_with("force.Fact.t"))
            .map(|(i, g)| (i.name, g.unwrap_or_default()))
            .collect()
    };
    let (free, touch) = (grads_of(0), grads_of(1));
    assert!(!free.is_empty());
    for (name, g) in &free {
        assert!(
            g.iter().all(|v| *v == 0.0),
            "{name}: reached from no contact"
        );
        assert!(touch[name].iter().any(|v| *v != 0.0), "{name}: not reached");
    }
    // The head counts as FACT's, and it needs the history tokens it reads.
    let counted: usize = PolicyModel::param_counts(&cfg)
        .iter()
        .filter(|(k, _)| *k == "force.fact.predict")
        .map(|(_, n)| n)
        .sum();
    assert_eq!(counted, (FactConfig::default().tokens() * 16 + 1) * h * a);
    let no_history = PolicyConfig::tiny().with_force(
        ForceMethod::Fact(FactConfig {
            predict_actions: true,
            history: false,
            ..FactConfig::default()
        }),
        false,
    );
    let err = no_history.validate().unwrap_err().to_string();
    assert!(err.contains("predict_actions"), "{err}");
}
