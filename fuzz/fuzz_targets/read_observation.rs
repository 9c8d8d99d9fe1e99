//! Any bytes as a JSON observation (`fact sample --observation FILE.json`): parsed and sampled
//! by a small FACT policy, or refused with an error, never a panic or an allocation the input
//! does not back.
#![no_main]

use std::sync::OnceLock;

use fact_policy::Policy;
use libfuzzer_sys::fuzz_target;

fn policy() -> &'static Policy {
    static POLICY: OnceLock<Policy> = OnceLock::new();
    POLICY.get_or_init(fact_fuzz::tiny_policy)
}

fuzz_target!(|data: &[u8]| {
    if let Ok(obs) = serde_json::from_slice::<fact_core::Observation>(data)
        && let Ok(chunk) = policy().predict(&obs, 1)
    {
        assert_eq!(chunk.horizon, policy().config().horizon);
    }
});
