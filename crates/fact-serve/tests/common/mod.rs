//! Shared by the serving tests.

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
