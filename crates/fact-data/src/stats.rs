//! Feature statistics as LeRobot writes them: mean, std (population), min, max, count and the
//! quantiles q01, q10, q50, q90, q99, per dimension (the last axis of a feature).

use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

/// The quantiles LeRobot records.
pub const QUANTILES: [(&str, f64); 5] = [
    ("q01", 0.01),
    ("q10", 0.10),
    ("q50", 0.50),
    ("q90", 0.90),
    ("q99", 0.99),
];

/// Values of a float feature per dimension, kept whole for exact quantiles.
#[derive(Debug, Clone, Default)]
pub struct FloatStats {
    dims: Vec<Vec<f32>>,
}

impl FloatStats {
    /// Statistics over `dim` dimensions.
    pub fn new(dim: usize) -> Self {
        Self {
            dims: vec![Vec::new(); dim],
        }
    }

    /// Adds rows of `dim` values (row-major).
    pub fn add(&mut self, values: &[f32]) {
        let d = self.dims.len();
        for row in values.chunks_exact(d) {
            for (k, v) in row.iter().enumerate() {
                self.dims[k].push(*v);
            }
        }
    }

    /// Number of rows.
    pub fn count(&self) -> usize {
        self.dims.first().map_or(0, Vec::len)
    }

    /// Per dimension `(mean, std, min, max)`.
    pub fn moments(&self) -> Vec<[f64; 4]> {
        self.dims
            .iter()
            .map(|v| {
                let n = v.len().max(1) as f64;
                let mean = v.iter().map(|&x| x as f64).sum::<f64>() / n;
                let var = v.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / n;
                let min = v.iter().copied().fold(f32::INFINITY, f32::min) as f64;
                let max = v.iter().copied().fold(f32::NEG_INFINITY, f32::max) as f64;
                [mean, var.sqrt(), min, max]
            })
            .collect()
    }

    /// The `stats.json` entry with `count` given: a feature of several rows per frame (a
    /// (27, 6) F/T window) is counted in frames, as LeRobot counts it.
    pub fn to_json_counted(&self, count: usize) -> Value {
        let mut obj = self.to_json();
        obj["count"] = json!([count]);
        obj
    }

    /// Per dimension, each statistic LeRobot records but the count, by its name: mean, std,
    /// min, max, then the quantiles of [`QUANTILES`].
    pub fn named(&self) -> Vec<(&'static str, Vec<f64>)> {
        let m = self.moments();
        let col = |k: usize| -> Vec<f64> { m.iter().map(|r| r[k]).collect() };
        let mut out = vec![
            ("mean", col(0)),
            ("std", col(1)),
            ("min", col(2)),
            ("max", col(3)),
        ];
        let sorted: Vec<Vec<f32>> = self
            .dims
            .iter()
            .map(|v| {
                let mut s = v.clone();
                s.sort_by(f32::total_cmp);
                s
            })
            .collect();
        for (name, q) in QUANTILES {
            out.push((
                name,
                sorted
                    .iter()
                    .map(|s| fact_core::quantile_sorted(s, q))
                    .collect(),
            ));
        }
        out
    }

    /// The `stats.json` entry.
    pub fn to_json(&self) -> Value {
        let mut obj = json!({ "count": [self.count()] });
        for (name, v) in self.named() {
            obj[name] = json!(v);
        }
        obj
    }
}

/// Image statistics from a 256-bin histogram per channel, exact over every pixel, in [0, 1]
/// (the scale LeRobot normalises images to), shaped `(3, 1, 1)`. Histograms of parts (episodes)
/// merge exactly.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ImageStats {
    /// 256 bins per channel (serde has no arrays this long).
    hist: Vec<Vec<u64>>,
    frames: usize,
}

impl Default for ImageStats {
    fn default() -> Self {
        Self {
            hist: vec![vec![0; 256]; 3],
            frames: 0,
        }
    }
}

impl ImageStats {
    /// Adds one image's `(h, w, 3)` bytes.
    pub fn add(&mut self, rgb: &[u8]) {
        for px in rgb.chunks_exact(3) {
            for (h, &v) in self.hist.iter_mut().zip(px) {
                h[v as usize] += 1;
            }
        }
        self.frames += 1;
    }

    /// Adds another histogram (e.g. one episode's).
    pub fn merge(&mut self, other: &ImageStats) {
        for (a, b) in self.hist.iter_mut().zip(&other.hist) {
            for (x, y) in a.iter_mut().zip(b) {
                *x += y;
            }
        }
        self.frames += other.frames;
    }

    /// The `stats.json` entry.
    pub fn to_json(&self) -> Value {
        let per = |f: &dyn Fn(&[u64]) -> f64| -> Value {
            json!(
                (0..3)
                    .map(|c| vec![vec![f(&self.hist[c])]])
                    .collect::<Vec<_>>()
            )
        };
        let n = |h: &[u64]| h.iter().sum::<u64>().max(1) as f64;
        let mean = |h: &[u64]| {
            h.iter()
                .enumerate()
                .map(|(v, &k)| v as f64 * k as f64)
                .sum::<f64>()
                / n(h)
                / 255.0
        };
        let std = |h: &[u64]| {
            let m = mean(h) * 255.0;
            (h.iter()
                .enumerate()
                .map(|(v, &k)| (v as f64 - m).powi(2) * k as f64)
                .sum::<f64>()
                / n(h))
            .sqrt()
                / 255.0
        };
        let min = |h: &[u64]| h.iter().position(|&k| k > 0).unwrap_or(0) as f64 / 255.0;
        let max = |h: &[u64]| h.iter().rposition(|&k| k > 0).unwrap_or(0) as f64 / 255.0;
        let mut obj = json!({
            "mean": per(&mean),
            "std": per(&std),
            "min": per(&min),
            "max": per(&max),
            "count": [self.frames],
        });
        for (name, q) in QUANTILES {
            let quant = move |h: &[u64]| {
                let target = q * (n(h) - 1.0);
                let mut acc = 0u64;
                for (v, &k) in h.iter().enumerate() {
                    acc += k;
                    if acc as f64 > target {
                        return v as f64 / 255.0;
                    }
                }
                1.0
            };
            obj[name] = per(&quant);
        }
        obj
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn float_stats_by_hand() {
        let mut s = FloatStats::new(2);
        s.add(&[1.0, 10.0, 2.0, 20.0, 3.0, 30.0, 4.0, 40.0]);
        let m = s.moments();
        assert_eq!(m[0][0], 2.5);
        assert!((m[0][1] - 1.118033988749895).abs() < 1e-12);
        assert_eq!((m[1][2], m[1][3]), (10.0, 40.0));
        let j = s.to_json();
        assert_eq!(j["q50"][0], 2.5);
        assert_eq!(j["count"][0], 4);
    }

    #[test]
    fn image_stats_by_hand() {
        let mut s = ImageStats::default();
        s.add(&[0, 255, 51, 255, 255, 51]);
        let j = s.to_json();
        assert_eq!(j["mean"][0][0][0], 0.5);
        assert_eq!(j["std"][1][0][0], 0.0);
        assert_eq!(j["max"][2][0][0], 0.2);
    }
}
