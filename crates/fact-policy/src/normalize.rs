//! Per-feature normalisation with statistics stored in the checkpoint, so inference uses the
//! training statistics.

use crate::PolicyError;
use fact_core::{Sample, WRENCH_DIM};
use serde::{Deserialize, Serialize};

/// How one feature is normalised.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NormMode {
    /// `(x - mean) / std`.
    MeanStd,
    /// `2 (x - q01) / (q99 - q01) - 1` (openpi's quantile normalisation).
    Quantile,
    /// Left as is.
    Identity,
}

/// The mode of each feature.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NormConfig {
    /// Proprioceptive state.
    pub state: NormMode,
    /// Actions.
    pub action: NormMode,
    /// F/T values (per component, over windows and history).
    pub wrench: NormMode,
    /// The smallest scale a state dimension is divided by, in the state's units (m, quaternion
    /// components, rad). The demonstrations hold the tool's orientation nearly still, so its
    /// quaternion components spread over about 1e-4: divided by that, the tilt of a few
    /// milliradians a contact gives becomes an input in the tens, far outside training.
    pub state_min_scale: f32,
}

/// [`NormConfig::state_min_scale`]'s default: 1 cm, 0.01 of a unit quaternion (about 1 degree),
/// 0.01 rad.
pub const STATE_MIN_SCALE: f32 = 0.01;

impl Default for NormConfig {
    fn default() -> Self {
        Self {
            state: NormMode::MeanStd,
            action: NormMode::Quantile,
            wrench: NormMode::MeanStd,
            state_min_scale: STATE_MIN_SCALE,
        }
    }
}

/// Statistics of one feature, per dimension.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FeatureStats {
    /// Mean.
    pub mean: Vec<f32>,
    /// Standard deviation.
    pub std: Vec<f32>,
    /// 1 % quantile.
    pub q01: Vec<f32>,
    /// 99 % quantile.
    pub q99: Vec<f32>,
}

impl FeatureStats {
    /// Statistics of row-major rows of width `dim`.
    pub fn from_rows(values: &[f32], dim: usize) -> Self {
        let n = (values.len() / dim).max(1);
        let mut mean = vec![0.0f64; dim];
        for row in values.chunks_exact(dim) {
            for (m, v) in mean.iter_mut().zip(row) {
                *m += *v as f64;
            }
        }
        mean.iter_mut().for_each(|m| *m /= n as f64);
        let mut var = vec![0.0f64; dim];
        for row in values.chunks_exact(dim) {
            for ((s, v), m) in var.iter_mut().zip(row).zip(&mean) {
                *s += (*v as f64 - m).powi(2);
            }
        }
        let std: Vec<f32> = var.iter().map(|s| (s / n as f64).sqrt() as f32).collect();
        let (mut q01, mut q99) = (Vec::with_capacity(dim), Vec::with_capacity(dim));
        for d in 0..dim {
            let mut col: Vec<f32> = values.iter().skip(d).step_by(dim).copied().collect();
            col.sort_by(f32::total_cmp);
            q01.push(fact_core::quantile_sorted(&col, 0.01) as f32);
            q99.push(fact_core::quantile_sorted(&col, 0.99) as f32);
        }
        Self {
            mean: mean.iter().map(|m| *m as f32).collect(),
            std,
            q01,
            q99,
        }
    }

    /// Identity statistics (mean 0, std 1, quantiles -1 and 1).
    pub fn identity(dim: usize) -> Self {
        Self {
            mean: vec![0.0; dim],
            std: vec![1.0; dim],
            q01: vec![-1.0; dim],
            q99: vec![1.0; dim],
        }
    }

    /// Number of dimensions.
    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    /// Offset and measured scale of dimension `j` (std, or half the 1-99 % range).
    fn measured(&self, mode: NormMode, j: usize) -> (f32, f32) {
        match mode {
            NormMode::MeanStd => (self.mean[j], self.std[j]),
            NormMode::Quantile => {
                let half = (self.q99[j] - self.q01[j]) * 0.5;
                (self.q01[j] + half, half)
            }
            NormMode::Identity => (0.0, 1.0),
        }
    }

    /// Offset and scale of dimension `j`: normalised = (x - offset) / scale, the scale at least
    /// `min_scale`. A dimension that was constant in the statistics (spread under 1e-6) gets
    /// scale 1 (or `min_scale` if larger) rather than a huge gain that would turn any deviation
    /// at inference into an enormous input.
    fn affine(&self, mode: NormMode, j: usize, min_scale: f32) -> (f32, f32) {
        let (o, s) = self.measured(mode, j);
        if mode == NormMode::Identity {
            return (o, s);
        }
        (
            o,
            if s > 1e-6 {
                s.max(min_scale)
            } else {
                1.0f32.max(min_scale)
            },
        )
    }

    /// Normalise rows of width `dim()` in place.
    pub fn normalize(&self, mode: NormMode, values: &mut [f32]) {
        self.normalize_with_floor(mode, 0.0, values)
    }

    /// Normalise rows of width `dim()` in place, no dimension divided by less than `min_scale`.
    pub fn normalize_with_floor(&self, mode: NormMode, min_scale: f32, values: &mut [f32]) {
        let d = self.dim();
        let coef: Vec<(f32, f32)> = (0..d).map(|j| self.affine(mode, j, min_scale)).collect();
        for (i, v) in values.iter_mut().enumerate() {
            let (o, s) = coef[i % d];
            *v = (*v - o) / s;
        }
    }

    /// Undo [`normalize`](Self::normalize) in place, except that a dimension that was constant
    /// in the statistics gives that constant whatever the value: the data never moved it (the
    /// demonstrators never turn the tool, never use the gripper), so the network's residue
    /// there is noise, and at scale 1 it would be a drift of that many radians per step.
    pub fn denormalize(&self, mode: NormMode, values: &mut [f32]) {
        let d = self.dim();
        let coef: Vec<(f32, f32)> = (0..d)
            .map(|j| {
                let (o, s) = self.measured(mode, j);
                (
                    o,
                    if mode == NormMode::Identity || s > 1e-6 {
                        s
                    } else {
                        0.0
                    },
                )
            })
            .collect();
        for (i, v) in values.iter_mut().enumerate() {
            let (o, s) = coef[i % d];
            *v = *v * s + o;
        }
    }
}

/// The statistics a policy was trained with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NormStats {
    /// Modes used.
    pub config: NormConfig,
    /// State statistics.
    pub state: FeatureStats,
    /// Action statistics (valid chunk steps only).
    pub action: FeatureStats,
    /// F/T statistics per component.
    pub wrench: FeatureStats,
}

impl NormStats {
    /// Statistics of a set of samples.
    pub fn from_samples(samples: &[Sample], config: NormConfig) -> Self {
        let state: Vec<f32> = samples
            .iter()
            .flat_map(|s| s.observation.state.iter().copied())
            .collect();
        let state_dim = samples
            .first()
            .map_or(1, |s| s.observation.state.len().max(1));
        let action_dim = samples.first().map_or(1, |s| s.actions.action_dim.max(1));
        let mut action = Vec::new();
        for s in samples {
            for (h, valid) in s.action_valid.iter().enumerate() {
                if *valid {
                    action.extend_from_slice(s.actions.step(h));
                }
            }
        }
        let wrench: Vec<f32> = samples
            .iter()
            .flat_map(|s| s.observation.wrench.0.iter().copied())
            .collect();
        Self {
            config,
            state: FeatureStats::from_rows(&state, state_dim),
            action: FeatureStats::from_rows(&action, action_dim),
            wrench: FeatureStats::from_rows(&wrench, WRENCH_DIM),
        }
    }

    /// Identity statistics of the given widths.
    pub fn identity(state_dim: usize, action_dim: usize) -> Self {
        Self {
            config: NormConfig {
                state: NormMode::Identity,
                action: NormMode::Identity,
                wrench: NormMode::Identity,
                state_min_scale: 0.0,
            },
            state: FeatureStats::identity(state_dim),
            action: FeatureStats::identity(action_dim),
            wrench: FeatureStats::identity(WRENCH_DIM),
        }
    }

    /// Check that every statistic has the policy's widths (state `state_dim`, actions
    /// `action_dim`, F/T 6) and is finite: the normalisers index them by dimension. The error
    /// names the feature and field (`state.std has 3 values, the policy's state has 14`).
    pub fn validate(&self, state_dim: usize, action_dim: usize) -> Result<(), PolicyError> {
        let bad = |field: String, message: String| Err(PolicyError::Stats { field, message });
        for (name, f, dim) in [
            ("state", &self.state, state_dim),
            ("action", &self.action, action_dim),
            ("wrench", &self.wrench, WRENCH_DIM),
        ] {
            for (field, v) in [
                ("mean", &f.mean),
                ("std", &f.std),
                ("q01", &f.q01),
                ("q99", &f.q99),
            ] {
                if v.len() != dim {
                    return bad(
                        format!("{name}.{field}"),
                        format!("has {} values, the policy's {name} has {dim}", v.len()),
                    );
                }
                if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                    return bad(format!("{name}.{field}[{i}]"), format!("is {}", v[i]));
                }
            }
            if let Some(i) = f.std.iter().position(|x| *x < 0.0) {
                return bad(
                    format!("{name}.std[{i}]"),
                    format!("is negative ({})", f.std[i]),
                );
            }
        }
        if !(self.config.state_min_scale.is_finite() && self.config.state_min_scale >= 0.0) {
            return bad(
                "config.state_min_scale".into(),
                format!(
                    "is {}, expected a finite value >= 0",
                    self.config.state_min_scale
                ),
            );
        }
        Ok(())
    }

    /// Normalise a state vector in place.
    pub fn normalize_state(&self, v: &mut [f32]) {
        self.state
            .normalize_with_floor(self.config.state, self.config.state_min_scale, v)
    }
    /// Normalise actions `(.., action_dim)` in place.
    pub fn normalize_actions(&self, v: &mut [f32]) {
        self.action.normalize(self.config.action, v)
    }
    /// Map normalised actions back to physical units in place.
    pub fn denormalize_actions(&self, v: &mut [f32]) {
        self.action.denormalize(self.config.action, v)
    }
    /// Normalise F/T values `(.., 6)` in place.
    pub fn normalize_wrench(&self, v: &mut [f32]) {
        self.wrench.normalize(self.config.wrench, v)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_moments() {
        let rows: Vec<f32> = (0..1000)
            .flat_map(|i| [i as f32, (i % 7) as f32 * 2.0])
            .collect();
        let s = FeatureStats::from_rows(&rows, 2);
        assert!((s.mean[0] - 499.5).abs() < 1e-3);
        assert!((s.q01[0] - 9.99).abs() < 1e-2 && (s.q99[0] - 989.01).abs() < 1e-2);
        for mode in [NormMode::MeanStd, NormMode::Quantile, NormMode::Identity] {
            let mut v = rows.clone();
            s.normalize(mode, &mut v);
            s.denormalize(mode, &mut v);
            for (a, b) in v.iter().zip(&rows) {
                assert!((a - b).abs() < 1e-3 * b.abs().max(1.0), "{mode:?}");
            }
        }
        let mut v = rows.clone();
        s.normalize(NormMode::MeanStd, &mut v);
        let m: f32 = v.iter().step_by(2).sum::<f32>() / 1000.0;
        assert!(m.abs() < 1e-4);
        let mut both = vec![s.q01[0], 0.0, s.q99[0], 0.0];
        s.normalize(NormMode::Quantile, &mut both);
        assert!((both[0] + 1.0).abs() < 1e-5 && (both[2] - 1.0).abs() < 1e-5);
    }

    #[test]
    fn constant_dimensions_are_not_blown_up_and_come_back_constant() {
        // A feature that never varied in the statistics (a gripper always 0).
        let s = FeatureStats::from_rows(&[0.0, 5.0, 0.0, 6.0, 0.0, 7.0], 2);
        for mode in [NormMode::MeanStd, NormMode::Quantile] {
            let mut v = vec![1.0, 6.0];
            s.normalize(mode, &mut v);
            assert!(v[0].abs() <= 2.0, "{mode:?}: {}", v[0]);
            // The varying dimension comes back; the constant one is the constant, whatever
            // the network put there.
            v[0] = 0.37;
            s.denormalize(mode, &mut v);
            assert!(v[0] == 0.0 && (v[1] - 6.0).abs() < 1e-5, "{mode:?}: {v:?}");
        }
    }

    #[test]
    fn the_state_is_never_divided_by_less_than_its_floor() {
        // A quaternion component that spread over 1e-4 in the data: a tilt of 3e-3 at
        // inference must not become an input of 30.
        let rows: Vec<f32> = (0..100).map(|i| 1e-4 * (i % 3) as f32).collect();
        let stats = NormStats {
            config: NormConfig::default(),
            state: FeatureStats::from_rows(&rows, 1),
            action: FeatureStats::identity(1),
            wrench: FeatureStats::identity(WRENCH_DIM),
        };
        let mut v = vec![3e-3];
        stats.normalize_state(&mut v);
        assert!(v[0] > 0.1 && v[0] < 0.4, "{v:?}");
        // Without the floor it would have been about 35.
        let mut raw = vec![3e-3];
        stats.state.normalize(NormMode::MeanStd, &mut raw);
        assert!(raw[0] > 30.0, "{raw:?}");
    }
}
