//! Any bytes a client may send: the decoder returns a request or an error, never panics, and
//! a valid request always fits the model's shapes.
#![no_main]

use fact_serve::protocol::{ModelSpec, ObservationKeys, Session};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let keys = ObservationKeys::default();
    let spec = ModelSpec::fuzz();
    let mut session = Session::new(0);
    // Twice: the second request runs against the history the first one left.
    for _ in 0..2 {
        if let Ok(r) = session.decode_bytes(data, &keys, &spec, Some("default")) {
            assert_eq!(r.obs.images.len(), spec.cameras);
            assert_eq!(r.obs.state.len(), spec.state_dim);
            assert_eq!(r.obs.history.len(), 30);
            assert_eq!(r.obs.wrench.0.len(), 27 * 6);
        }
    }
});
