//! The wrist F/T sensor at 400 Hz: the wrench between flange and tool from MuJoCo's site
//! sensors, plus a configurable bias, white noise and quantisation (a small 6-axis sensor; no
//! SensONE datasheet was available, the values are documented on [`FtConfig`]), then the
//! one-euro filter per channel and a tare taken at rest. Windows hold the last 27 samples.
//!
//! Convention: the reported wrench is the one the sensor exerts on the tool, in the sensor
//! frame (z from the sensor towards the tool tip), with the tare removed. Pushing the tip into
//! a surface therefore reads positive `fz`; the tool's own weight is removed by the tare.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use fact_core::{ForceWindow, WINDOW_LEN, WRENCH_DIM};

use super::one_euro::{OneEuro, OneEuroConfig};
use crate::SimError;
use crate::error::{require_non_negative, require_positive};

/// Sensor model parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct FtConfig {
    /// Constant offset of the raw reading `[fx fy fz tx ty tz]` (N, N m); removed by the tare.
    pub bias: [f64; 6],
    /// White-noise standard deviation of the forces (N).
    pub noise_force: f64,
    /// White-noise standard deviation of the torques (N m).
    pub noise_torque: f64,
    /// Force quantisation step (N).
    pub resolution_force: f64,
    /// Torque quantisation step (N m).
    pub resolution_torque: f64,
    /// The one-euro filter applied per channel.
    pub filter: OneEuroConfig,
}

impl Default for FtConfig {
    /// A small 6-axis sensor: 0.05 N / 2 mN m noise, 0.01 N / 0.5 mN m resolution, and an offset
    /// of under a newton, as such sensors show before taring.
    fn default() -> Self {
        Self {
            bias: [0.4, -0.3, 0.8, 0.01, -0.008, 0.004],
            noise_force: 0.05,
            noise_torque: 0.002,
            resolution_force: 0.01,
            resolution_torque: 0.0005,
            filter: OneEuroConfig::default(),
        }
    }
}

impl FtConfig {
    /// Checks every field.
    pub fn validate(&self) -> Result<(), SimError> {
        require_non_negative(&[
            ("ft.noise_force", self.noise_force),
            ("ft.noise_torque", self.noise_torque),
            ("ft.resolution_force", self.resolution_force),
            ("ft.resolution_torque", self.resolution_torque),
        ])?;
        require_positive(&[
            ("ft.filter.min_cutoff", self.filter.min_cutoff),
            ("ft.filter.d_cutoff", self.filter.d_cutoff),
        ])?;
        if self.bias.iter().any(|b| !b.is_finite()) {
            return Err(SimError::Config {
                field: "ft.bias",
                value: format!("{:?}", self.bias),
                reason: "must be finite".into(),
            });
        }
        Ok(())
    }
}

/// The sensor with its filter state, tare and window ring.
#[derive(Debug, Clone)]
pub struct FtSensor {
    cfg: FtConfig,
    rng: ChaCha8Rng,
    filters: [OneEuro; 6],
    tare: [f64; 6],
    ring: [[f32; WRENCH_DIM]; WINDOW_LEN],
    head: usize,
}

impl FtSensor {
    /// A sensor sampled at `freq` Hz, its noise drawn from `seed`.
    pub fn new(cfg: FtConfig, freq: f64, seed: u64) -> Result<Self, SimError> {
        cfg.validate()?;
        Ok(Self {
            cfg,
            rng: ChaCha8Rng::seed_from_u64(seed),
            filters: [OneEuro::new(cfg.filter, freq); 6],
            tare: [0.0; 6],
            ring: [[0.0; WRENCH_DIM]; WINDOW_LEN],
            head: 0,
        })
    }

    /// The raw reading for a true wrench: plus bias and noise, quantised.
    pub fn raw(&mut self, truth: [f64; 6]) -> [f64; 6] {
        let mut out = [0.0; 6];
        for k in 0..6 {
            let (sd, res) = if k < 3 {
                (self.cfg.noise_force, self.cfg.resolution_force)
            } else {
                (self.cfg.noise_torque, self.cfg.resolution_torque)
            };
            let z: f64 = StandardNormal.sample(&mut self.rng);
            let noise = sd * z;
            let v = truth[k] + self.cfg.bias[k] + noise;
            out[k] = if res > 0.0 {
                (v / res).round() * res
            } else {
                v
            };
        }
        out
    }

    /// One 400 Hz sample: raw, filtered, tared; stored in the window ring and returned.
    pub fn sample(&mut self, truth: [f64; 6]) -> [f64; 6] {
        let raw = self.raw(truth);
        let mut out = [0.0; 6];
        for k in 0..6 {
            out[k] = self.filters[k].filter(raw[k]) - self.tare[k];
        }
        self.ring[self.head] = out.map(|v| v as f32);
        self.head = (self.head + 1) % WINDOW_LEN;
        out
    }

    /// Takes the tare from `n` samples of a wrench held still, then fills the window with the
    /// tared readings that follow (all close to zero).
    pub fn tare(&mut self, truth: [f64; 6], n: usize) {
        self.tare = [0.0; 6];
        let mut sum = [0.0; 6];
        for _ in 0..n.max(1) {
            let s = self.sample(truth);
            for k in 0..6 {
                sum[k] += s[k];
            }
        }
        self.tare = sum.map(|v| v / n.max(1) as f64);
        for _ in 0..WINDOW_LEN {
            self.sample(truth);
        }
    }

    /// The newest sample (tared), without copying the window.
    pub fn latest(&self) -> [f32; WRENCH_DIM] {
        self.ring[(self.head + WINDOW_LEN - 1) % WINDOW_LEN]
    }

    /// The current window: the last 27 samples, oldest first, `(27, 6)`.
    pub fn window(&self) -> ForceWindow {
        let mut v = Vec::with_capacity(ForceWindow::LEN);
        for i in 0..WINDOW_LEN {
            v.extend_from_slice(&self.ring[(self.head + i) % WINDOW_LEN]);
        }
        ForceWindow(v)
    }
}
