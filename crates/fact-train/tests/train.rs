//! Trainer behaviour on the synthetic source: learning, exact resume, NaN handling, bad input.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use fact_core::{CoreError, Sample, SampleSource};
use fact_nn::DeviceKind;
use fact_policy::{PolicyConfig, load_policy};
use fact_train::{
    SourceConfig, SyntheticConfig, SyntheticSource, TrainConfig, TrainError, Trainer, build_source,
    read_metrics,
};

/// A new run of `cfg` in `dir`, not trained yet.
fn fresh(cfg: &TrainConfig, dir: &std::path::Path) -> Trainer {
    Trainer::new(
        cfg.clone(),
        build_source(cfg).unwrap(),
        dir,
        DeviceKind::Flex,
    )
    .unwrap()
}

/// A new run of `cfg` in `dir`, trained to its last step.
fn trained(cfg: &TrainConfig, dir: &std::path::Path) -> Trainer {
    let mut t = fresh(cfg, dir);
    t.run(&mut |_| {}).unwrap();
    t
}

fn tiny_config(steps: u64) -> TrainConfig {
    TrainConfig {
        preset: "tiny".into(),
        steps,
        batch_size: 16,
        seed: 3,
        checkpoint_every: 10,
        log_every: 5,
        diag_every: 5,
        stats_samples: 512,
        source: SourceConfig::Synthetic(SyntheticConfig {
            samples: 512,
            seed: 11,
        }),
        ..TrainConfig::default()
    }
}

#[test]
fn training_lowers_the_loss_and_sampled_actions_follow_the_known_function() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = tiny_config(1200);
    cfg.optim.lr = 3e-3;
    cfg.optim.warmup_steps = 20;
    cfg.schedule = fact_policy::NoiseSchedule::fact();
    cfg.checkpoint_every = 1200;
    cfg.batch_size = 32;
    let source = build_source(&cfg).unwrap();
    let mut t = Trainer::new(cfg.clone(), source, dir.path(), DeviceKind::Flex).unwrap();
    t.run(&mut |_| {}).unwrap();
    let m = read_metrics(&dir.path().join("metrics.jsonl")).unwrap();
    let first: f32 = m[..3].iter().map(|r| r.loss).sum::<f32>() / 3.0;
    let last: f32 = m[m.len() - 5..].iter().map(|r| r.loss).sum::<f32>() / 5.0;
    assert!(last < 0.5 * first, "loss {first} -> {last}");
    // Diagnostic lines carry gradient shares that sum to one.
    let d = m
        .iter()
        .find_map(|r| r.grad_share.clone())
        .expect("a diagnostic step");
    assert!((d.iter().sum::<f32>() - 1.0).abs() < 1e-4);
    // A policy without a force path has no force shares.
    assert!(m.iter().all(|r| r.force_grad_share.is_none()));

    // Sampled chunks against the known function on held-out observations. Tolerance: the
    // motion RMSE must be under 25 % of the motion values' own RMS spread, and the gripper
    // (0 or 1 by instruction) within 0.25.
    let policy = load_policy(
        &dir.path().join("checkpoint.safetensors"),
        &burn::tensor::Device::flex(),
    )
    .unwrap();
    let pc = PolicyConfig::tiny();
    let src = SyntheticSource::new(
        SyntheticConfig {
            samples: 512,
            seed: 11,
        },
        &pc,
    );
    let (mut err, mut spread, mut n, mut grip) = (0.0f64, 0.0f64, 0usize, 0.0f32);
    let mean_motion = {
        let mut s = 0.0f64;
        let mut k = 0;
        for i in 1000..1040 {
            let (o, task) = src.observation(i);
            let e = src.expected(&o.state, task);
            for h in 0..pc.horizon {
                for j in 0..6 {
                    s += e.step(h)[j] as f64;
                    k += 1;
                }
            }
        }
        s / k as f64
    };
    for i in 1000..1040 {
        let (o, task) = src.observation(i);
        let want = src.expected(&o.state, task);
        let got = policy.predict(&o, i as u64).unwrap();
        for h in 0..pc.horizon {
            for j in 0..6 {
                err += (got.step(h)[j] - want.step(h)[j]).powi(2) as f64;
                spread += (want.step(h)[j] as f64 - mean_motion).powi(2);
                n += 1;
            }
            grip = grip.max((got.step(h)[6] - want.step(h)[6]).abs());
        }
    }
    let ratio = (err / n as f64).sqrt() / (spread / n as f64).sqrt();
    eprintln!("motion RMSE / spread = {ratio:.3}, gripper error {grip:.3}");
    assert!(ratio < 0.25, "motion RMSE is {ratio:.3} of the spread");
    assert!(grip < 0.25, "gripper off by {grip}");
}

#[test]
fn twenty_steps_equal_ten_plus_resume_plus_ten_bit_for_bit() {
    let a = tempfile::tempdir().unwrap();
    let b = tempfile::tempdir().unwrap();
    let mut cfg = tiny_config(20);
    cfg.optim.ema = Some(0.9);
    let source = build_source(&cfg).unwrap();
    let mut full = Trainer::new(cfg.clone(), source.clone(), a.path(), DeviceKind::Flex).unwrap();
    full.run(&mut |_| {}).unwrap();

    let mut half_cfg = cfg.clone();
    half_cfg.steps = 10;
    let mut first = Trainer::new(half_cfg, source.clone(), b.path(), DeviceKind::Flex).unwrap();
    first.run(&mut |_| {}).unwrap();
    drop(first);
    let mut second = Trainer::resume(cfg.clone(), source, b.path(), DeviceKind::Flex).unwrap();
    assert_eq!(second.step(), 10);
    second.run(&mut |_| {}).unwrap();

    assert_eq!(
        full.params(),
        second.params(),
        "weights differ after resume"
    );
    let fa = std::fs::read(a.path().join("checkpoint.safetensors")).unwrap();
    let fb = std::fs::read(b.path().join("checkpoint.safetensors")).unwrap();
    assert!(fa == fb, "checkpoint files differ");
    let ma = std::fs::read_to_string(a.path().join("metrics.jsonl")).unwrap();
    let mb = std::fs::read_to_string(b.path().join("metrics.jsonl")).unwrap();
    let strip = |s: &str| -> Vec<(u64, f32)> {
        s.lines()
            .map(|l| {
                let r: fact_train::StepReport = serde_json::from_str(l).unwrap();
                (r.step, r.loss)
            })
            .collect()
    };
    assert_eq!(strip(&ma), strip(&mb));
}

/// Wraps a source and yields NaN actions once poisoned.
struct Poisonable {
    inner: SyntheticSource,
    poison: Arc<AtomicBool>,
}

impl SampleSource for Poisonable {
    fn len(&self) -> usize {
        self.inner.len()
    }
    fn get(&self, i: usize) -> Result<Sample, CoreError> {
        let mut s = self.inner.get(i)?;
        if self.poison.load(Ordering::SeqCst) {
            s.actions.data.iter_mut().for_each(|v| *v = f32::NAN);
        }
        Ok(s)
    }
    fn describe(&self) -> String {
        "poisonable".into()
    }
}

#[test]
fn nan_loss_stops_with_the_step_and_keeps_the_last_good_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny_config(50);
    let poison = Arc::new(AtomicBool::new(false));
    let src = Arc::new(Poisonable {
        inner: SyntheticSource::new(
            SyntheticConfig {
                samples: 512,
                seed: 11,
            },
            &PolicyConfig::tiny(),
        ),
        poison: poison.clone(),
    });
    let mut t = Trainer::new(cfg, src, dir.path(), DeviceKind::Flex).unwrap();
    for _ in 0..12 {
        t.train_step().unwrap();
    }
    poison.store(true, Ordering::SeqCst);
    let err = t.train_step().unwrap_err();
    match &err {
        TrainError::NonFinite {
            step, checkpoint, ..
        } => {
            assert_eq!(*step, 13);
            assert!(checkpoint.contains("step 10"), "{checkpoint}");
        }
        other => panic!("unexpected error {other}"),
    }
    assert!(err.to_string().contains("step 13"));
    // The checkpoint on disk is the good one from step 10.
    let p = load_policy(
        &dir.path().join("checkpoint.safetensors"),
        &burn::tensor::Device::flex(),
    )
    .unwrap();
    assert!(
        fact_nn::params::param_values(p.model())
            .iter()
            .flatten()
            .all(|v| v.is_finite())
    );
}

#[test]
fn bad_inputs_give_errors_naming_file_and_field() {
    // Unknown field in a config.
    let err = TrainConfig::from_toml("steps = 10\nbatchsize = 3\n")
        .unwrap_err()
        .to_string();
    assert!(err.contains("batchsize"), "{err}");
    let err = TrainConfig::from_toml("preset = \"tiny\"\n[policy]\nlayers = 2\nwidth = 3\n")
        .unwrap_err()
        .to_string();
    assert!(err.contains("width"), "{err}");
    let err = TrainConfig::from_toml("preset = \"huge\"\n")
        .unwrap_err()
        .to_string();
    assert!(err.contains("huge"), "{err}");
    let dir = tempfile::tempdir().unwrap();
    let f = dir.path().join("bad.toml");
    std::fs::write(&f, "steps = 0\n").unwrap();
    let err = TrainConfig::from_file(&f).unwrap_err().to_string();
    assert!(err.contains("bad.toml") && err.contains("steps"), "{err}");

    // A trained checkpoint, then damaged copies of it.
    let cfg = tiny_config(10);
    trained(&cfg, dir.path());
    let ck = dir.path().join("checkpoint.safetensors");
    let bytes = std::fs::read(&ck).unwrap();
    let trunc = dir.path().join("truncated.safetensors");
    std::fs::write(&trunc, &bytes[..bytes.len() / 2]).unwrap();
    let err = load_policy(&trunc, &burn::tensor::Device::flex())
        .unwrap_err()
        .to_string();
    assert!(err.contains("truncated.safetensors"), "{err}");

    // A checkpoint whose config does not match its weights: rewrite the metadata.
    let mut ckpt = fact_policy::Checkpoint::read(&ck).unwrap();
    let mut wider = ckpt.policy.clone();
    wider.expert.width = 24;
    ckpt.meta
        .insert("fact.policy".into(), serde_json::to_string(&wider).unwrap());
    let tensors: Vec<fact_nn::params::TensorOut> = ckpt
        .tensors
        .iter()
        .map(|(k, v)| fact_nn::params::TensorOut {
            name: k.clone(),
            shape: v.shape.clone(),
            values: &v.values,
        })
        .collect();
    let mismatch = dir.path().join("mismatch.safetensors");
    fact_nn::params::write_safetensors(&mismatch, &tensors, &ckpt.meta).unwrap();
    let err = load_policy(&mismatch, &burn::tensor::Device::flex())
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("mismatch.safetensors") && err.contains("expert."),
        "{err}"
    );

    // Resuming with a different schedule is refused, naming the field.
    let mut other = cfg.clone();
    other.schedule = fact_policy::NoiseSchedule::Uniform;
    let err = Trainer::resume(
        other,
        build_source(&cfg).unwrap(),
        dir.path(),
        DeviceKind::Flex,
    )
    .err()
    .unwrap()
    .to_string();
    assert!(err.contains("schedule"), "{err}");

    // An observation of the wrong shape.
    let policy = load_policy(&ck, &burn::tensor::Device::flex()).unwrap();
    let mut o = fact_core::Observation::blank(2, 16, 8, "push");
    o.state.pop();
    let err = policy.predict(&o, 0).unwrap_err().to_string();
    assert!(err.contains("state") && err.contains('7'), "{err}");
}

#[test]
fn data_parallel_shards_match_one_worker_to_rounding() {
    let run = |workers: usize| {
        let dir = tempfile::tempdir().unwrap();
        let mut cfg = tiny_config(5);
        cfg.workers = workers;
        let mut t = fresh(&cfg, dir.path());
        let losses: Vec<f32> = (0..5).map(|_| t.train_step().unwrap().loss).collect();
        (losses, t.params().to_vec())
    };
    let (l1, p1) = run(1);
    let (l3, p3) = run(3);
    for (a, b) in l1.iter().zip(&l3) {
        assert!((a - b).abs() <= 1e-5 * a.abs().max(1.0), "loss {a} vs {b}");
    }
    let worst = p1
        .iter()
        .flatten()
        .zip(p3.iter().flatten())
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(worst < 1e-4, "weights differ by {worst}");
    // And the sharded run is itself reproducible bit for bit.
    assert_eq!(run(3).1, p3);
}

#[test]
fn shipped_configs_parse_and_policy_small_is_the_preset() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs");
    for name in [
        "synthetic-tiny.toml",
        "synthetic-small.toml",
        "synthetic-tiny-fact.toml",
    ] {
        let c = TrainConfig::from_file(&root.join(name)).unwrap_or_else(|e| panic!("{name}: {e}"));
        c.validate().unwrap();
    }
    let fact = TrainConfig::from_file(&root.join("synthetic-tiny-fact.toml")).unwrap();
    let p = fact.policy_config().unwrap();
    assert_eq!(p.force.label(), "fact");
    assert_eq!(
        PolicyConfig {
            force: Default::default(),
            ..p
        },
        PolicyConfig::tiny()
    );
    let text = std::fs::read_to_string(root.join("policy-small.toml")).unwrap();
    assert_eq!(
        PolicyConfig::from_toml(&text).unwrap(),
        PolicyConfig::small()
    );
}

#[test]
fn every_force_method_and_ablation_trains_and_its_loss_falls() {
    use fact_policy::ForceMethod;
    use fact_policy::force::{FactConfig, TaVlaConfig};
    let f = FactConfig::default();
    let methods = [
        (ForceMethod::Fact(f.clone()), false),
        (
            ForceMethod::Fact(FactConfig {
                gate: false,
                ..f.clone()
            }),
            false,
        ),
        (
            ForceMethod::Fact(FactConfig {
                current: false,
                ..f.clone()
            }),
            false,
        ),
        (
            ForceMethod::Fact(FactConfig {
                history: false,
                ..f.clone()
            }),
            false,
        ),
        (ForceMethod::TaVla(TaVlaConfig::default()), false),
        (
            ForceMethod::ForceVla(fact_policy::force::ForceVlaConfig::default()),
            false,
        ),
        (ForceMethod::Fact(f), true),
    ];
    for (method, noise) in methods {
        let dir = tempfile::tempdir().unwrap();
        let mut cfg = tiny_config(30);
        cfg.policy = Some(PolicyConfig::tiny().with_force(method.clone(), noise));
        cfg.batch_size = 8;
        cfg.optim.lr = 3e-3;
        cfg.optim.warmup_steps = 5;
        cfg.log_every = 1;
        let mut t = fresh(&cfg, dir.path());
        let reports: Vec<_> = (0..30).map(|_| t.train_step().unwrap()).collect();
        let losses: Vec<f32> = reports.iter().map(|r| r.loss).collect();
        // Diagnostic steps (every 5th) split the force path's own gradient over the tau bins
        // (all zero where no sample reached it), and once it trains they sum to one.
        let mut shared = false;
        for r in reports.iter().filter(|r| r.grad_share.is_some()) {
            let f = r
                .force_grad_share
                .as_ref()
                .unwrap_or_else(|| panic!("{method:?}: step {} has no force shares", r.step));
            let sum = f.iter().sum::<f32>();
            assert!(sum.abs() < 1e-6 || (sum - 1.0).abs() < 1e-4, "{f:?}");
            shared |= (sum - 1.0).abs() < 1e-4;
        }
        assert!(shared, "{method:?}: no diagnostic step with force gradient");
        let first = losses[..5].iter().sum::<f32>() / 5.0;
        let last = losses[25..].iter().sum::<f32>() / 5.0;
        assert!(
            last < 0.8 * first,
            "{method:?} noise {noise}: loss {first} -> {last}"
        );
        // The checkpoint loads back as a force policy that samples.
        let p = load_policy(
            &dir.path().join("checkpoint.safetensors"),
            &burn::tensor::Device::flex(),
        )
        .unwrap();
        assert!(p.model().force.is_some());
        let (o, _) = SyntheticSource::new(
            SyntheticConfig {
                samples: 512,
                seed: 11,
            },
            &PolicyConfig::tiny(),
        )
        .observation(2);
        assert!(p.predict(&o, 0).unwrap().data.iter().all(|v| v.is_finite()));
    }
}

#[test]
fn pretrain_then_lora_post_training_trains_only_adapters_and_force_modules() {
    use fact_policy::ForceMethod;
    use fact_policy::force::FactConfig;
    let base_dir = tempfile::tempdir().unwrap();
    let post_dir = tempfile::tempdir().unwrap();
    let base_cfg = tiny_config(10);
    trained(&base_cfg, base_dir.path());
    let base_ck = base_dir.path().join("checkpoint.safetensors");
    let base = load_policy(&base_ck, &burn::tensor::Device::flex()).unwrap();
    let base_values: std::collections::BTreeMap<String, Vec<f32>> =
        fact_nn::params::param_info(base.model())
            .into_iter()
            .map(|i| i.name)
            .zip(fact_nn::params::param_values(base.model()))
            .collect();

    let mut post = tiny_config(8);
    post.policy =
        Some(PolicyConfig::tiny().with_force(ForceMethod::Fact(FactConfig::default()), false));
    post.init = Some(base_ck.display().to_string());
    post.lora = Some(fact_policy::LoraConfig {
        rank: 2,
        alpha: 4.0,
        ..Default::default()
    });
    post.schedule = fact_policy::NoiseSchedule::fact();
    post.optim.warmup_steps = 1;
    post.optim.lr = 1e-2;
    let mut t = Trainer::new(
        post.clone(),
        build_source(&post).unwrap(),
        post_dir.path(),
        DeviceKind::Flex,
    )
    .unwrap();
    let before = t.params().to_vec();
    t.run(&mut |_| {}).unwrap();
    let after = t.params().to_vec();
    let post_ck = post_dir.path().join("checkpoint.safetensors");
    let mut ck = fact_policy::Checkpoint::read(&post_ck).unwrap();
    let m = ck
        .model("model.", &burn::tensor::Device::flex(), &post_ck)
        .unwrap();
    let names: Vec<String> = fact_nn::params::param_info(&m)
        .into_iter()
        .map(|i| i.name)
        .collect();
    let (mut moved_lora, mut moved_force) = (false, false);
    for ((name, b), a) in names.iter().zip(&before).zip(&after) {
        if name.contains(".lora.") {
            moved_lora |= a != b;
        } else if name.starts_with("force.") {
            moved_force |= a != b;
        } else {
            assert_eq!(a, b, "{name}: a frozen base parameter moved");
            assert_eq!(
                Some(a),
                base_values.get(name),
                "{name}: not the base's value"
            );
        }
    }
    assert!(moved_lora && moved_force);
    // The post-trained checkpoint loads (adapters merged) and resumes.
    let p = load_policy(
        &post_dir.path().join("checkpoint.safetensors"),
        &burn::tensor::Device::flex(),
    )
    .unwrap();
    assert!(!p.model().has_lora() && p.model().force.is_some());
    let mut more = post.clone();
    more.steps = 10;
    let mut r = Trainer::resume(
        more,
        build_source(&post).unwrap(),
        post_dir.path(),
        DeviceKind::Flex,
    )
    .unwrap();
    r.run(&mut |_| {}).unwrap();
    assert_eq!(r.step(), 10);
}

#[test]
fn a_new_run_refuses_a_folder_that_holds_a_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny_config(10);
    trained(&cfg, dir.path());
    let ck = dir.path().join("checkpoint.safetensors");
    let before = std::fs::read(&ck).unwrap();
    let err = Trainer::new(
        cfg.clone(),
        build_source(&cfg).unwrap(),
        dir.path(),
        DeviceKind::Flex,
    )
    .err()
    .expect("a folder with a checkpoint must be refused");
    let msg = err.to_string();
    assert!(matches!(err, TrainError::Exists { .. }), "{msg}");
    assert!(
        msg.contains("checkpoint.safetensors")
            && msg.contains("step 10")
            && msg.contains("--resume"),
        "{msg}"
    );
    // Nothing was touched: the checkpoint and its metrics are the earlier run's.
    assert_eq!(std::fs::read(&ck).unwrap(), before);
    assert_eq!(
        read_metrics(&dir.path().join("metrics.jsonl"))
            .unwrap()
            .last()
            .unwrap()
            .step,
        10
    );
    // Removing the run on purpose lets a new one start.
    fact_train::remove_run(dir.path()).unwrap();
    assert!(!ck.exists());
    fresh(&cfg, dir.path());
}

#[test]
fn an_update_that_goes_non_finite_is_never_written() {
    // The step's loss is finite, but its update is not: a weight decay factor of 1 - 1e40
    // turns every weight infinite.
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = tiny_config(3);
    cfg.checkpoint_every = 1;
    cfg.optim.lr = 1e30;
    cfg.optim.weight_decay = 1e10;
    cfg.optim.warmup_steps = 0;
    let mut t = fresh(&cfg, dir.path());
    let err = t.train_step().unwrap_err();
    match &err {
        TrainError::NonFinite {
            step,
            what,
            checkpoint,
        } => {
            assert_eq!(*step, 1);
            assert!(
                what.starts_with("parameter ") && what.contains("inf"),
                "{what}"
            );
            assert_eq!(checkpoint, "none written yet");
        }
        other => panic!("unexpected error {other}"),
    }
    assert!(!dir.path().join("checkpoint.safetensors").exists());
    // Saving by hand refuses too.
    assert!(matches!(t.save(), Err(TrainError::NonFinite { .. })));
    assert!(!dir.path().join("checkpoint.safetensors").exists());
}

#[test]
fn temporary_files_of_killed_checkpoint_writes_are_removed_at_the_next_start() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny_config(10);
    trained(&cfg, dir.path());
    // A write killed before its rename (pid 4e9: above any Linux pid, so never running).
    let stale = dir.path().join("checkpoint.safetensors.tmp4000000000");
    std::fs::write(&stale, b"half a checkpoint").unwrap();
    let mut longer = cfg.clone();
    longer.steps = 12;
    Trainer::resume(
        longer,
        build_source(&cfg).unwrap(),
        dir.path(),
        DeviceKind::Flex,
    )
    .unwrap();
    assert!(!stale.exists());
}

#[test]
fn non_finite_numbers_are_refused_in_every_config_field() {
    for (field, text) in [
        ("optim.eps", "[optim]\neps = nan\n"),
        ("optim.grad_clip", "[optim]\ngrad_clip = inf\n"),
        ("optim.weight_decay", "[optim]\nweight_decay = -inf\n"),
        (
            "optim.final_lr_fraction",
            "[optim]\nfinal_lr_fraction = nan\n",
        ),
        (
            "schedule.m",
            "[schedule]\nkind = \"logit_normal\"\nm = nan\ns = 1.0\n",
        ),
    ] {
        let err = TrainConfig::from_toml(&format!("steps = 10\n{text}"))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains(field) && err.contains("finite"),
            "{field}: {err}"
        );
    }
    assert!(TrainConfig::from_toml("steps = 10\n[optim]\neps = 1e-8\n").is_ok());
}

#[test]
fn a_policy_that_cannot_fit_in_memory_is_refused_naming_its_size() {
    let text = "steps = 10\n[policy]\nhorizon = 4\nstate_dim = 8\nimage_size = 16\n\
        cnn_channels = [4, 8]\nimage_grid = 2\nvocab_size = 2000000000\nmax_text_tokens = 6\n\
        d_backbone = 16\nd_expert = 16\nlayers = 2\nheads = 2\nkv_heads = 2\nhead_dim = 8\n\
        mlp_backbone = 32\nmlp_expert = 32\n";
    let err = TrainConfig::from_toml(text).unwrap_err().to_string();
    assert!(err.contains("vocab_size") && err.contains("GB"), "{err}");
}

#[test]
fn random_image_shifts_change_training_and_still_resume_bit_for_bit() {
    let (a, b, c) = (
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
    );
    let mut cfg = tiny_config(20);
    cfg.image_shift = 3;
    let full = trained(&cfg, a.path());
    let mut half = cfg.clone();
    half.steps = 10;
    drop(trained(&half, b.path()));
    let mut second = Trainer::resume(
        cfg.clone(),
        build_source(&cfg).unwrap(),
        b.path(),
        DeviceKind::Flex,
    )
    .unwrap();
    second.run(&mut |_| {}).unwrap();
    assert_eq!(
        full.params(),
        second.params(),
        "a resumed shifted run differs"
    );
    // The shifts reach the model: without them the same seed trains other weights.
    let plain = trained(&tiny_config(20), c.path());
    assert_ne!(full.params(), plain.params());
    // A shift as large as the image is refused, naming the field.
    let mut bad = tiny_config(20);
    bad.image_shift = 16;
    let err = bad.validate().unwrap_err().to_string();
    assert!(err.contains("image_shift") && err.contains("16"), "{err}");
}

/// A run started from a pretrained image encoder begins with that encoder and the rest from
/// its seed; it cannot also start from a base, which brings its own.
#[test]
fn a_run_can_start_from_a_pretrained_image_encoder_and_nothing_else_changes() {
    use fact_nn::params::{param_info, param_values};
    use fact_policy::checkpoint::is_image_encoder_param;
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let cfg = tiny_config(1);
    let policy = cfg.policy_config().unwrap();
    let source =
        fact_policy::PolicyModel::new(&policy, 99, &fact_nn::device(DeviceKind::Flex, true));
    let enc = a.path().join("encoder.safetensors");
    fact_policy::write_image_encoder(&enc, &source.backbone, &policy, Default::default()).unwrap();
    let mut with = cfg.clone();
    with.init_vision = Some(enc.display().to_string());
    let started = Trainer::new(
        with.clone(),
        build_source(&with).unwrap(),
        b.path(),
        DeviceKind::Flex,
    )
    .unwrap();
    let plain =
        fact_policy::PolicyModel::new(&policy, cfg.seed, &fact_nn::device(DeviceKind::Flex, true));
    let (got, src, own) = (
        started.params(),
        param_values(&source),
        param_values(&plain),
    );
    for (k, info) in param_info(&plain).iter().enumerate() {
        let want = if is_image_encoder_param(&info.name) {
            &src[k]
        } else {
            &own[k]
        };
        assert_eq!(&got[k], want, "{}", info.name);
    }
    let mut both = with.clone();
    both.init = Some("base.safetensors".into());
    let err = both.validate().unwrap_err().to_string();
    assert!(
        err.contains("init_vision") && err.contains("base.safetensors"),
        "{err}"
    );
}

/// The synthetic source with an object place on every sample: a known function of the state,
/// which reaches the backbone's prefix (the tiny preset is pi0.5).
struct WithGoals(SyntheticSource);

impl SampleSource for WithGoals {
    fn len(&self) -> usize {
        self.0.len()
    }
    fn get(&self, i: usize) -> Result<Sample, CoreError> {
        let mut s = self.0.get(i)?;
        let x = &s.observation.state;
        s.goal_offset = Some([0.1 * x[0], -0.1 * x[1], 0.05]);
        Ok(s)
    }
    fn describe(&self) -> String {
        "synthetic with goals".into()
    }
}

#[test]
fn localisation_co_training_learns_the_offset_and_the_policy_samples_as_before() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = tiny_config(150);
    cfg.localise = Some(1.0);
    cfg.diag_every = 25;
    cfg.optim.lr = 3e-3;
    cfg.optim.warmup_steps = 10;
    let source = |cfg: &TrainConfig| {
        Arc::new(WithGoals(SyntheticSource::new(
            SyntheticConfig {
                samples: 512,
                seed: 11,
            },
            &cfg.policy_config().unwrap(),
        )))
    };
    let mut t = Trainer::new(cfg.clone(), source(&cfg), dir.path(), DeviceKind::Flex).unwrap();
    assert!(t.policy_config().localise_head);
    t.run(&mut |_| {}).unwrap();
    let m = read_metrics(&dir.path().join("metrics.jsonl")).unwrap();
    let aux: Vec<f32> = m.iter().map(|r| r.localise_loss.unwrap()).collect();
    let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len() as f32;
    let (first, last) = (mean(&aux[..3]), mean(&aux[aux.len() - 3..]));
    assert!(last < 0.25 * first, "localisation loss {aux:?}");
    // The head is the only parameter the plain policy lacks, and the checkpoint samples.
    let plain = fact_policy::PolicyModel::new(
        &PolicyConfig::tiny(),
        0,
        &fact_nn::device(DeviceKind::Flex, true),
    );
    let names = |m: &fact_policy::PolicyModel| -> Vec<String> {
        fact_nn::params::param_info(m)
            .into_iter()
            .map(|p| p.name)
            .collect()
    };
    let policy = load_policy(&t.checkpoint_path(), &burn::tensor::Device::flex()).unwrap();
    let mut want = names(&plain);
    want.extend(["localise.weight".to_string(), "localise.bias".to_string()]);
    let mut got = names(policy.model());
    let o = source(&cfg).get(3).unwrap().observation;
    assert!(
        policy
            .predict(&o, 0)
            .unwrap()
            .data
            .iter()
            .all(|v| v.is_finite())
    );
    got.sort();
    want.sort();
    assert_eq!(got, want);
    // A run resumes with its head.
    let mut longer = cfg.clone();
    longer.steps = 155;
    let mut r = Trainer::resume(
        longer.clone(),
        source(&longer),
        dir.path(),
        DeviceKind::Flex,
    )
    .unwrap();
    r.run(&mut |_| {}).unwrap();
    assert_eq!(r.step(), 155);

    // A base without the head can be co-trained further (full training from it): the head
    // is the one new module.
    let (base, from) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let plain_base = trained(&tiny_config(2), base.path());
    let mut onward = cfg.clone();
    onward.init = Some(plain_base.checkpoint_path().display().to_string());
    let mut t = Trainer::new(
        onward.clone(),
        source(&onward),
        from.path(),
        DeviceKind::Flex,
    )
    .unwrap();
    assert!(t.train_step().unwrap().localise_loss.is_some());

    // Data without object places is refused at the first step, naming the setting.
    let other = tempfile::tempdir().unwrap();
    let mut plain_data = fresh(&cfg, other.path());
    let err = plain_data.train_step().unwrap_err().to_string();
    assert!(err.contains("localise") && err.contains("sample"), "{err}");
    // So are a weight that is not positive and LoRA beside it.
    for w in [0.0, -1.0] {
        let mut c = cfg.clone();
        c.localise = Some(w);
        let err = c.validate().unwrap_err().to_string();
        assert!(err.contains("localise must be > 0"), "{err}");
    }
    let mut c = cfg.clone();
    c.lora = Some(fact_policy::LoraConfig {
        rank: 2,
        alpha: 4.0,
        ..Default::default()
    });
    let err = c.validate().unwrap_err().to_string();
    assert!(err.contains("localise") && err.contains("lora"), "{err}");
}

/// `cfg` changed by `change` fails validation with an error naming `field` and saying `want`.
fn assert_refused(
    cfg: &TrainConfig,
    field: &str,
    want: &str,
    change: impl FnOnce(&mut TrainConfig),
) {
    let mut c = cfg.clone();
    change(&mut c);
    let err = c.validate().unwrap_err().to_string();
    assert!(err.contains(field) && err.contains(want), "{err}");
}

/// The tiny FACT policy with the force action loss at weight 1, trained at a learning rate of
/// 3e-3 with `warmup` steps of warm-up.
fn force_aux_config(steps: u64, warmup: u64) -> TrainConfig {
    use fact_policy::ForceMethod;
    use fact_policy::force::FactConfig;
    let mut cfg = tiny_config(steps);
    cfg.policy =
        Some(PolicyConfig::tiny().with_force(ForceMethod::Fact(FactConfig::default()), false));
    cfg.force_aux = Some(1.0);
    cfg.optim.lr = 3e-3;
    cfg.optim.warmup_steps = warmup;
    cfg
}

#[test]
fn force_token_action_prediction_trains_its_head_beside_the_flow_loss() {
    use fact_policy::ForceMethod;
    use fact_policy::force::FactConfig;
    let dir = tempfile::tempdir().unwrap();
    let cfg = force_aux_config(60, 5);
    let policy = cfg.policy_config().unwrap();
    assert!(matches!(&policy.force.method, ForceMethod::Fact(f) if f.predict_actions));
    let t = trained(&cfg, dir.path());
    let m = read_metrics(&dir.path().join("metrics.jsonl")).unwrap();
    let aux: Vec<f32> = m.iter().map(|r| r.force_aux_loss.unwrap()).collect();
    let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len() as f32;
    let (first, last) = (mean(&aux[..3]), mean(&aux[aux.len() - 3..]));
    // The synthetic chunks are a function of the state, and the F/T of contact samples reads
    // part of it (two of its values): the head learns to read part of the chunk from the
    // force tokens.
    assert!(last < 0.85 * first, "force action loss {aux:?}");
    // The head is in the checkpoint, and the policy samples with it.
    let loaded = load_policy(&t.checkpoint_path(), &burn::tensor::Device::flex()).unwrap();
    assert!(
        fact_nn::params::param_info(loaded.model())
            .iter()
            .any(|p| p.name == "force.Fact.predict.weight")
    );
    let o = build_source(&cfg).unwrap().get(2).unwrap().observation;
    assert!(
        loaded
            .predict(&o, 0)
            .unwrap()
            .data
            .iter()
            .all(|v| v.is_finite())
    );

    // Without the setting no loss is reported and no head is built.
    let plain = tempfile::tempdir().unwrap();
    let mut p = cfg.clone();
    p.force_aux = None;
    p.steps = 5;
    let r = trained(&p, plain.path());
    assert!(matches!(&r.policy_config().force.method, ForceMethod::Fact(f) if !f.predict_actions));
    let m = read_metrics(&plain.path().join("metrics.jsonl")).unwrap();
    assert!(m.iter().all(|r| r.force_aux_loss.is_none()));

    // A weight that is not positive, and a method without FACT's history, are refused.
    for w in [0.0, -1.0, f32::NAN] {
        let mut c = cfg.clone();
        c.force_aux = Some(w);
        let err = c.validate().unwrap_err().to_string();
        assert!(err.contains("force_aux must be > 0"), "{err}");
    }
    for method in [
        ForceMethod::None,
        ForceMethod::Fact(FactConfig {
            history: false,
            ..FactConfig::default()
        }),
    ] {
        let mut c = cfg.clone();
        c.policy = Some(PolicyConfig::tiny().with_force(method, false));
        let err = c.validate().unwrap_err().to_string();
        assert!(
            err.contains("force_aux") && err.contains("history"),
            "{err}"
        );
    }
    // The loss's dimensions: only with its weight, at least one, each within the actions and
    // named once.
    let mut c = cfg.clone();
    c.force_aux_dims = Some(vec![2]);
    c.validate().unwrap();
    let a = policy.action_dim;
    for (dims, weight, want) in [
        (vec![2], None, "without force_aux".to_string()),
        (vec![], Some(1.0), "is empty".to_string()),
        (
            vec![0, a],
            Some(1.0),
            format!("holds {a}, but the actions have {a}"),
        ),
        (vec![1, 1], Some(1.0), "holds 1 twice".to_string()),
    ] {
        assert_refused(&cfg, "force_aux_dims", &want, |c| {
            c.force_aux = weight;
            c.force_aux_dims = Some(dims);
        });
    }
    c.force_aux_steps = Some(policy.horizon);
    c.force_aux_dims = None;
    c.force_aux = Some(1.0);
    c.validate().unwrap();
    for (k, weight, want) in [
        (4, None, "without force_aux"),
        (0, Some(1.0), "must be 1..="),
        (policy.horizon + 1, Some(1.0), "must be 1..="),
    ] {
        assert_refused(&cfg, "force_aux_steps", want, |c| {
            c.force_aux = weight;
            c.force_aux_steps = Some(k);
        });
    }
}

#[test]
fn force_pretraining_trains_the_force_encoder_alone_then_the_whole_model() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = force_aux_config(12, 2);
    cfg.force_pretrain = Some(8);
    cfg.log_every = 1;
    let mut t = fresh(&cfg, dir.path());
    let model = fact_policy::PolicyModel::new(
        &t.policy_config().clone(),
        0,
        &fact_nn::device(DeviceKind::Flex, true),
    );
    let force: Vec<bool> = fact_nn::params::param_info(&model)
        .iter()
        .map(|p| p.name.starts_with("force."))
        .collect();
    assert_eq!(force.len(), t.params().len());
    let start = t.params().to_vec();
    let moved =
        |t: &Trainer| -> Vec<bool> { t.params().iter().zip(&start).map(|(a, b)| a != b).collect() };
    for _ in 0..8 {
        let r = t.train_step().unwrap();
        // The reported loss is the force action loss; no flow losses per tau bin.
        assert_eq!(Some(r.loss), r.force_aux_loss);
        assert!(r.bin_loss.iter().all(Option::is_none));
        assert!(r.grad_share.is_none());
    }
    // Only the force encoder and its head moved (the delta-gamma path has no part in the
    // head's loss and stays as it was too).
    let after = moved(&t);
    for (k, (&m, &f)) in after.iter().zip(&force).enumerate() {
        assert!(
            !m || f,
            "parameter {k} moved in pretraining but is not the force encoder's"
        );
    }
    assert!(after.iter().any(|&m| m), "pretraining moved nothing");
    // Then the flow loss trains the whole model.
    let r = t.train_step().unwrap();
    assert!(r.bin_loss.iter().any(Option::is_some));
    assert!(r.force_aux_loss.is_some_and(|a| a != r.loss));
    let moved_now = moved(&t);
    assert!(
        moved_now.iter().zip(&force).any(|(&m, &f)| m && !f),
        "after pretraining the rest of the model trains"
    );

    // Refused: without force_aux, and as many pretraining steps as the run has.
    for (n, weight, want) in [
        (4, None, "without force_aux"),
        (0, Some(1.0), "must be 1..12"),
        (12, Some(1.0), "must be 1..12"),
    ] {
        assert_refused(&cfg, "force_pretrain", want, |c| {
            c.force_aux = weight;
            c.force_pretrain = Some(n);
        });
    }
}

/// The gradient diagnostic only measures: a FACT run with it every 3 steps trains to the same
/// losses, step for step, as the same run without it.
#[test]
fn the_gradient_diagnostic_does_not_change_training() {
    use fact_policy::ForceMethod;
    use fact_policy::force::FactConfig;
    let losses = |diag_every: u64| -> Vec<f32> {
        let dir = tempfile::tempdir().unwrap();
        let mut cfg = tiny_config(12);
        cfg.policy =
            Some(PolicyConfig::tiny().with_force(ForceMethod::Fact(FactConfig::default()), false));
        cfg.batch_size = 8;
        cfg.diag_every = diag_every;
        let mut t = fresh(&cfg, dir.path());
        (0..12).map(|_| t.train_step().unwrap().loss).collect()
    };
    assert_eq!(losses(3), losses(0));
}
