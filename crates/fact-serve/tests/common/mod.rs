//! Shared by the serving tests (each test binary uses a part of it).
#![allow(dead_code)]

use fact_nn::params::{param_values, set_param_values};
use fact_policy::force::FactConfig;
use fact_policy::{ForceMethod, NormStats, Policy, PolicyConfig, PolicyModel};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A tiny FACT policy with random weights (every force path active).
pub fn policy() -> Policy {
    let device = burn::tensor::Device::flex();
    let cfg = PolicyConfig::tiny().with_force(ForceMethod::Fact(FactConfig::default()), false);
    let m = PolicyModel::new(&cfg, 1, &device);
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let v: Vec<Vec<f32>> = param_values(&m)
        .into_iter()
        .map(|v| v.iter().map(|_| rng.random_range(-0.3f32..0.3)).collect())
        .collect();
    let m = set_param_values(m, &v);
    Policy::new(
        m,
        NormStats::identity(cfg.state_dim, cfg.action_dim),
        device,
    )
}

/// The files of a fuzz seed corpus (`fuzz/corpus/<target>`), sorted by name: (name, bytes).
pub fn fuzz_corpus(target: &str) -> Vec<(String, Vec<u8>)> {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../fuzz/corpus")
        .join(target);
    let mut files: Vec<_> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.unwrap().path())
        .collect();
    files.sort();
    files
        .into_iter()
        .map(|p| {
            (
                p.file_name().unwrap().to_string_lossy().into_owned(),
                std::fs::read(&p).unwrap(),
            )
        })
        .collect()
}
