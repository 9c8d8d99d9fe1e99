//! A pi0.5 / pi0 checkpoint folder as a policy ([`PiPolicy`]): observations in, action chunks
//! out; saved as a LeRobot folder that holds exactly the tensors LeRobot's holds, loaded back to
//! the same actions, with and without a force module.

use std::path::{Path, PathBuf};

use fact_core::{ForceWindow, HISTORY_LEN, Image, Observation, WINDOW_LEN, WRENCH_DIM};
use fact_nn::params::{param_values, read_safetensors, set_param_values};
use fact_nn::{DeviceKind, device};
use fact_policy::ForceConfig;
use fact_policy::normalize::FeatureStats;
use fact_policy::pi::{FACT_JSON, FORCE_FILE, PiMeta, PiPolicy, PiProcessor, PiVariant, load_pi};
use fact_policy::{NormMode, PolicyError};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn fixture(v: PiVariant) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(format!("lerobot_{}_tiny", v.name()))
}

/// An observation of the fixtures' data (two cameras, a state of 8), camera frames of another
/// size than the model's.
fn observation(seed: u64) -> Observation {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let image = |rng: &mut ChaCha8Rng| Image {
        height: 40,
        width: 70,
        rgb: (0..40 * 70 * 3).map(|_| rng.random()).collect(),
    };
    let window = |rng: &mut ChaCha8Rng| {
        ForceWindow(
            (0..WINDOW_LEN * WRENCH_DIM)
                .map(|_| rng.random_range(-3.0..3.0))
                .collect(),
        )
    };
    Observation {
        images: vec![image(&mut rng), image(&mut rng)],
        state: (0..8).map(|_| rng.random_range(-1.0..1.0)).collect(),
        wrench: window(&mut rng),
        history: (0..HISTORY_LEN).map(|_| window(&mut rng)).collect(),
        instruction: "insert the key".into(),
    }
}

fn chunk(p: &PiPolicy, seed: u64) -> Vec<f32> {
    p.predict(&observation(3), seed).unwrap().data
}

fn saves_exactly_lerobots_tensors(v: PiVariant) {
    let dev = device(DeviceKind::Flex, false);
    let p = PiPolicy::load(&fixture(v), &dev).unwrap();
    assert_eq!(
        p.meta().cameras,
        [
            "observation.images.base_0_rgb",
            "observation.images.left_wrist_0_rgb"
        ]
    );
    assert_eq!((p.meta().state_dim, p.meta().action_dim), (8, 7));
    let a = p.predict(&observation(3), 7).unwrap();
    assert_eq!((a.horizon, a.action_dim), (p.config().chunk, 7));
    assert!(a.data.iter().all(|x| x.is_finite()));
    assert_eq!(a.data, chunk(&p, 7), "the same seed gives the same chunk");
    assert_ne!(a.data, chunk(&p, 8));

    let dir = tempfile::tempdir().unwrap();
    p.save(dir.path(), None, serde_json::Value::Null).unwrap();
    let (want, _) = read_safetensors(&fixture(v).join("model.safetensors")).unwrap();
    let (got, _) = read_safetensors(&dir.path().join("model.safetensors")).unwrap();
    assert_eq!(
        want.keys().collect::<Vec<_>>(),
        got.keys().collect::<Vec<_>>()
    );
    for (k, w) in &want {
        assert_eq!(w.shape, got[k].shape, "{k}");
        assert_eq!(w.values, got[k].values, "{k}");
    }
    // The data in name order, as PyTorch's safetensors writes it (LeRobot keeps the later of
    // two tied tensors in file order).
    let bytes = std::fs::read(dir.path().join("model.safetensors")).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Map<String, serde_json::Value> =
        serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    let mut by_offset: Vec<(u64, &String)> = header
        .iter()
        .map(|(k, v)| (v["data_offsets"][0].as_u64().unwrap(), k))
        .collect();
    by_offset.sort();
    let names: Vec<&String> = by_offset.iter().map(|(_, k)| *k).collect();
    let mut sorted = names.clone();
    sorted.sort();
    assert_eq!(names, sorted);
    let back = PiPolicy::load(dir.path(), &dev).unwrap();
    assert_eq!(back.meta().cameras, p.meta().cameras);
    assert_eq!(chunk(&back, 7), a.data);
}

#[test]
fn a_saved_pi05_folder_holds_lerobots_tensors_and_samples_the_same() {
    saves_exactly_lerobots_tensors(PiVariant::Pi05);
}

#[test]
fn a_saved_pi0_folder_holds_lerobots_tensors_and_samples_the_same() {
    saves_exactly_lerobots_tensors(PiVariant::Pi0);
}

#[test]
fn a_force_module_is_saved_and_loaded_with_its_trained_weights() {
    let dev = device(DeviceKind::Flex, false);
    let dir = fixture(PiVariant::Pi05);
    let ck = load_pi(&dir, &dev).unwrap();
    let processor = PiProcessor::load(&dir).unwrap();
    let plain = PiPolicy::load(&dir, &dev).unwrap();
    let mut meta = plain.meta().clone();
    meta.force = ForceConfig {
        method: "fact".parse().unwrap(),
        noise: false,
    };
    meta.wrench_mode = NormMode::MeanStd;
    meta.wrench = FeatureStats::from_rows(&observation(1).wrench.0, WRENCH_DIM);
    let n = fact_policy::pi::policy::prefix_len(&ck.config, meta.cameras.len(), &processor);
    let mut model = ck.model.with_force(&ck.config, &meta.force, n, 3).unwrap();
    // Move the zero-initialised weights, as training would.
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let force = model.force.take().unwrap();
    let moved: Vec<Vec<f32>> = param_values(&force)
        .into_iter()
        .map(|v| {
            v.into_iter()
                .map(|x| x + rng.random_range(-0.2..0.2))
                .collect()
        })
        .collect();
    model.force = Some(set_param_values(force, &moved));
    let p = PiPolicy::new(ck.config, model, processor, meta, &dir, &dev).unwrap();
    let with_force = chunk(&p, 7);
    assert_ne!(
        with_force,
        chunk(&plain, 7),
        "the force path changes the chunk"
    );

    let out = tempfile::tempdir().unwrap();
    p.save(out.path(), None, serde_json::json!({"by": "test"}))
        .unwrap();
    assert!(out.path().join(FORCE_FILE).exists());
    let text = std::fs::read_to_string(out.path().join(FACT_JSON)).unwrap();
    let meta: PiMeta = serde_json::from_str(&text).unwrap();
    assert!(
        meta.force.enabled() && !meta.force.noise,
        "{}",
        meta.force.label()
    );
    let back = PiPolicy::load(out.path(), &dev).unwrap();
    assert_eq!(chunk(&back, 7), with_force);
}

#[test]
fn an_observation_that_does_not_fit_is_refused_by_field() {
    let dev = device(DeviceKind::Flex, false);
    let p = PiPolicy::load(&fixture(PiVariant::Pi05), &dev).unwrap();
    let field = |o: Observation| match p.predict(&o, 0) {
        Err(PolicyError::Observation { field, message }) => format!("{field}: {message}"),
        other => panic!("expected an observation error, got {other:?}"),
    };
    let mut o = observation(1);
    o.images.pop();
    let e = field(o);
    assert!(
        e.starts_with("images (sample 0)") && e.contains("base_0_rgb"),
        "{e}"
    );
    let mut o = observation(1);
    o.state.push(0.0);
    assert!(field(o).starts_with("state (sample 0)"));
    let mut o = observation(1);
    o.images[1].rgb.pop();
    assert!(field(o).starts_with("images[1] (sample 0)"));
}

#[test]
fn a_checkpoint_with_relative_actions_is_refused_naming_the_step() {
    let dir = tempfile::tempdir().unwrap();
    let src = fixture(PiVariant::Pi05);
    for e in std::fs::read_dir(&src).unwrap() {
        let p = e.unwrap().path();
        std::fs::copy(&p, dir.path().join(p.file_name().unwrap())).unwrap();
    }
    let pre = dir.path().join("policy_preprocessor.json");
    let text = std::fs::read_to_string(&pre).unwrap();
    let mut json: serde_json::Value = serde_json::from_str(&text).unwrap();
    for s in json["steps"].as_array_mut().unwrap() {
        if s["registry_name"] == "relative_actions_processor" {
            s["config"]["enabled"] = serde_json::Value::Bool(true);
        }
    }
    std::fs::write(&pre, serde_json::to_string(&json).unwrap()).unwrap();
    let e = PiProcessor::load(dir.path())
        .err()
        .expect("refused")
        .to_string();
    assert!(
        e.contains("policy_preprocessor.json") && e.contains("relative_actions_processor.enabled"),
        "{e}"
    );
}
