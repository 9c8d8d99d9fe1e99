//! The request decoder on the fuzz corpus (`fuzz/corpus/decode_request`, bytes packed by the
//! real openpi client's msgpack-numpy) and on seeded mutations of it: every input gives a
//! request that fits the model or a named error, never a panic. `cargo fuzz run
//! decode_request` searches further.

use fact_core::{ForceWindow, HISTORY_LEN};
use fact_serve::protocol::{ModelSpec, ObservationKeys, Session};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

mod common;

fn corpus() -> Vec<(String, Vec<u8>)> {
    common::fuzz_corpus("decode_request")
}

fn check(bytes: &[u8], session: &mut Session) -> Result<(), String> {
    let spec = ModelSpec::fuzz();
    match session.decode_bytes(bytes, &ObservationKeys::default(), &spec, Some("default")) {
        Ok(r) => {
            assert_eq!(r.obs.images.len(), spec.cameras);
            assert_eq!(r.obs.state.len(), spec.state_dim);
            assert_eq!(r.obs.history.len(), HISTORY_LEN);
            assert_eq!(r.obs.wrench.0.len(), ForceWindow::LEN);
            assert!(r.obs.state.iter().all(|v| v.is_finite()));
            Ok(())
        }
        Err(e) => Err(e.to_string()),
    }
}

#[test]
fn the_corpus_decodes_as_expected() {
    let mut outcomes = Vec::new();
    for (name, bytes) in corpus() {
        let r = check(&bytes, &mut Session::new(0));
        outcomes.push((name, r));
    }
    let ok: Vec<&str> = outcomes
        .iter()
        .filter(|(_, r)| r.is_ok())
        .map(|(n, _)| n.as_str())
        .collect();
    assert_eq!(
        ok,
        [
            "big_endian_ints",
            "history",
            "numpy_scalars_no_prompt",
            "three_windows_f64",
            "valid"
        ],
        "{outcomes:?}"
    );
    let bad = outcomes.iter().find(|(n, _)| n == "not_a_map").unwrap();
    assert!(
        bad.1.as_ref().unwrap_err().contains("must be a map"),
        "{bad:?}"
    );
}

#[test]
fn mutated_requests_never_panic() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let corpus = corpus();
    let mut errors = 0;
    for round in 0..3000 {
        let (_, base) = &corpus[round % corpus.len()];
        let mut b = base.clone();
        match rng.random_range(0..4) {
            0 => {
                let n = rng.random_range(1..8);
                for _ in 0..n {
                    let i = rng.random_range(0..b.len());
                    b[i] = rng.random();
                }
            }
            1 => b.truncate(rng.random_range(0..b.len())),
            2 => {
                let i = rng.random_range(0..b.len());
                let junk: Vec<u8> = (0..rng.random_range(1..16)).map(|_| rng.random()).collect();
                b.splice(i..i, junk);
            }
            _ => {
                // A length or count byte set to its maximum.
                let i = rng.random_range(0..b.len());
                b[i] = 0xff;
            }
        }
        let mut s = Session::new(0);
        if check(&b, &mut s).is_err() {
            errors += 1;
        }
        // A valid request after a failed one still decodes in the same session.
        assert!(check(base, &mut s).is_ok() || base.len() < 8);
    }
    assert!(
        errors > 1000,
        "only {errors} of 3000 mutations were refused"
    );
}
