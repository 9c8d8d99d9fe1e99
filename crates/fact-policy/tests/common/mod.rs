//! Helpers shared by the policy's test files: seeded observations and randomised weights.
// Each test file compiles this module on its own and uses part of it.
#![allow(dead_code)]

use fact_core::{ForceWindow, HISTORY_LEN, Observation, WINDOW_LEN, WRENCH_DIM};
use fact_nn::params::{param_values, set_param_values};
use fact_policy::{PolicyConfig, PolicyModel};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// An observation whose F/T reads `fz` newtons (plus a ramp in the history).
pub fn observation(c: &PolicyConfig, fz: f32, seed: u64) -> Observation {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut o = Observation::blank(
        c.vision.cameras,
        c.vision.image_size,
        c.state_dim,
        "push the button",
    );
    o.state = (0..c.state_dim)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    for img in &mut o.images {
        img.rgb
            .iter_mut()
            .for_each(|p| *p = rng.random_range(0..=255));
    }
    let window = |level: f32, rng: &mut ChaCha8Rng| {
        ForceWindow(
            (0..WINDOW_LEN * WRENCH_DIM)
                .map(|i| if i % WRENCH_DIM == 2 { fz * level } else { 0.0 } + rng.random_range(-0.02..0.02))
                .collect(),
        )
    };
    o.history = (0..HISTORY_LEN)
        .map(|h| window(h as f32 / HISTORY_LEN as f32, &mut rng))
        .collect();
    o.wrench = window(1.0, &mut rng);
    o
}

/// Every weight replaced by U(-0.3, 0.3), so that zero-initialised paths are live.
pub fn randomized(m: PolicyModel, seed: u64) -> PolicyModel {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let v: Vec<Vec<f32>> = param_values(&m)
        .into_iter()
        .map(|v| v.iter().map(|_| rng.random_range(-0.3f32..0.3)).collect())
        .collect();
    set_param_values(m, &v)
}
