//! What the fuzz targets share.

use fact_policy::force::{FactConfig, ForceMethod};
use fact_policy::{NormStats, Policy, PolicyConfig, PolicyModel};

/// A tiny FACT policy (every force path active), fresh from its initialisation.
pub fn tiny_policy() -> Policy {
    let device = burn::tensor::Device::flex();
    let cfg = PolicyConfig::tiny().with_force(ForceMethod::Fact(FactConfig::default()), false);
    let norm = NormStats::identity(cfg.state_dim, cfg.action_dim);
    Policy::new(PolicyModel::new(&cfg, 1, &device), norm, device)
}
