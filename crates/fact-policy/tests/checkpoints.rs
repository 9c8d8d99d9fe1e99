//! Checkpoints written by earlier versions of fact still load and sample the actions they
//! sampled then. `tests/fixtures/format2-*.safetensors` were written at commit 4a0fc53 (format
//! 2) by `write_checkpoint`, from `tiny` models built with `PolicyModel::new(cfg, 1)` (LoRA of
//! rank 2 and alpha 4 added with seed 2 where the name says so, the adapters left unmerged) and
//! every weight then drawn by `common::randomized(model, 3)`, with identity normalisation;
//! `format2-actions.json` holds the chunk each one's `load_policy(..).predict(observation(cfg,
//! 4.0, 21), 5)` gave then. A change to the parameter names, the stored config or the model's
//! arithmetic that old files do not survive fails here.

use std::collections::BTreeMap;
use std::path::PathBuf;

use burn::tensor::Device;
use fact_policy::checkpoint::{Checkpoint, META_FORMAT};
use fact_policy::load_policy;

mod common;
use common::observation;

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

#[test]
fn format_2_checkpoints_load_and_sample_as_they_did() {
    let text = std::fs::read_to_string(fixtures().join("format2-actions.json")).unwrap();
    let recorded: BTreeMap<String, Vec<f32>> = serde_json::from_str(&text).unwrap();
    assert_eq!(recorded.len(), 3);
    let device = Device::flex();
    for (name, want) in &recorded {
        let path = fixtures().join(format!("format2-{name}.safetensors"));
        let ck = Checkpoint::read(&path).unwrap();
        assert_eq!(
            ck.meta.get(META_FORMAT).map(String::as_str),
            Some("2"),
            "{name}"
        );
        let policy = load_policy(&path, &device).unwrap_or_else(|e| panic!("{name}: {e}"));
        let got = policy
            .predict(&observation(policy.config(), 4.0, 21), 5)
            .unwrap()
            .data;
        assert_eq!(got.len(), want.len(), "{name}");
        for (i, (a, b)) in got.iter().zip(want).enumerate() {
            assert!(
                (a - b).abs() <= 3e-5 * b.abs().max(1.0),
                "{name}: action value {i} is {a}, recorded {b}"
            );
        }
    }
}
