//! Any bytes as a checkpoint file: a model (weights, config and normalisation statistics that
//! fit each other) or an error, never a panic or an allocation the file does not back.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let device = burn::tensor::Device::flex();
    if let Ok(mut ck) = fact_policy::Checkpoint::from_bytes(data, "fuzz") {
        let prefix = if ck.has_ema() { "ema." } else { "model." };
        if let Ok(model) = ck.model(prefix, &device, std::path::Path::new("fuzz")) {
            assert_eq!(model.config, ck.policy);
        }
    }
});
