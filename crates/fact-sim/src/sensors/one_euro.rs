//! The one-euro filter (Casiez, Roussel and Vogel, CHI 2012): a low-pass whose cutoff rises
//! with the signal's speed, so it smooths jitter at rest and follows fast changes with little lag.

use serde::{Deserialize, Serialize};

/// One-euro parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct OneEuroConfig {
    /// Cutoff at zero speed (Hz).
    pub min_cutoff: f64,
    /// How fast the cutoff rises with speed (1/units).
    pub beta: f64,
    /// Cutoff of the derivative's low-pass (Hz).
    pub d_cutoff: f64,
}

impl Default for OneEuroConfig {
    /// The paper's defaults (min cutoff 1 Hz, beta 0, derivative cutoff 1 Hz) lag a 400 Hz F/T
    /// stream by about 0.16 s; these follow a contact onset within a few samples while still
    /// averaging the sensor's white noise: 10 Hz at rest, rising by 0.5 Hz per N/s.
    fn default() -> Self {
        Self {
            min_cutoff: 10.0,
            beta: 0.5,
            d_cutoff: 10.0,
        }
    }
}

/// A one-euro filter for one channel.
#[derive(Debug, Clone, Copy)]
pub struct OneEuro {
    cfg: OneEuroConfig,
    freq: f64,
    x_prev: Option<f64>,
    dx_prev: f64,
}

fn alpha(cutoff: f64, freq: f64) -> f64 {
    let tau = 1.0 / (2.0 * std::f64::consts::PI * cutoff);
    1.0 / (1.0 + tau * freq)
}

impl OneEuro {
    /// A filter at sampling rate `freq` (Hz).
    pub fn new(cfg: OneEuroConfig, freq: f64) -> Self {
        Self {
            cfg,
            freq,
            x_prev: None,
            dx_prev: 0.0,
        }
    }

    /// Filters one sample. The first sample passes through.
    pub fn filter(&mut self, x: f64) -> f64 {
        let Some(prev) = self.x_prev else {
            self.x_prev = Some(x);
            return x;
        };
        let dx = (x - prev) * self.freq;
        let a_d = alpha(self.cfg.d_cutoff, self.freq);
        let edx = a_d * dx + (1.0 - a_d) * self.dx_prev;
        self.dx_prev = edx;
        let fc = self.cfg.min_cutoff + self.cfg.beta * edx.abs();
        let a = alpha(fc, self.freq);
        let out = a * x + (1.0 - a) * prev;
        self.x_prev = Some(out);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_sample_passes_and_constants_stay() {
        let mut f = OneEuro::new(OneEuroConfig::default(), 400.0);
        assert_eq!(f.filter(3.0), 3.0);
        for _ in 0..100 {
            assert!((f.filter(3.0) - 3.0).abs() < 1e-12);
        }
    }

    #[test]
    fn matches_the_formula_by_hand() {
        let cfg = OneEuroConfig {
            min_cutoff: 1.0,
            beta: 0.0,
            d_cutoff: 1.0,
        };
        let mut f = OneEuro::new(cfg, 100.0);
        f.filter(0.0);
        let a = 1.0 / (1.0 + 100.0 / (2.0 * std::f64::consts::PI));
        assert!((f.filter(1.0) - a).abs() < 1e-12);
    }

    #[test]
    fn smooths_noise_and_follows_steps() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let mut f = OneEuro::new(OneEuroConfig::default(), 400.0);
        let mut var_in = 0.0;
        let mut var_out = 0.0;
        for _ in 0..4000 {
            let n: f64 = rng.random::<f64>() - 0.5;
            let y = f.filter(n);
            var_in += n * n;
            var_out += y * y;
        }
        assert!(var_out < 0.3 * var_in, "{var_out} vs {var_in}");
        let mut last = 0.0;
        for _ in 0..40 {
            last = f.filter(10.0);
        }
        assert!(last > 9.0, "a 10 N step reached only {last} after 0.1 s");
    }
}
