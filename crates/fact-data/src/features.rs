//! Which features of a LeRobot dataset are a policy's cameras, state, action and F/T (a source
//! config's `features`), and how a wrench recorded at another rate becomes fact's windows.
//!
//! fact's own datasets carry `observation.images.exterior` and `.wrist`, `observation.state`,
//! `action` and `observation.wrench` as `(27, 6)` windows (the 400 Hz samples of one 15 Hz
//! step). A dataset recorded on another robot names its cameras as it likes, has its own state
//! and action widths, and records F/T as one `(6,)` reading per frame, as `(k, 6)` samples per
//! frame, or not at all. [`FeatureMap`] says which keys to read; [`Dataset::open_with`]
//! resolves it against `meta/info.json` into a [`Mapping`], and every frame's F/T becomes one
//! window of [`WINDOW_LEN`] samples by [`resample_window`].
//!
//! [`Dataset::open_with`]: crate::Dataset::open_with

use serde::{Deserialize, Serialize};

use fact_core::{HISTORY_LEN, WINDOW_LEN, WRENCH_DIM, keys};

use crate::format::CAMERAS;

/// The dataset keys a policy reads (`[source.features]` in a training config). Every field
/// has fact's own key as its default.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FeatureMap {
    /// Camera features (`image` or `video`), in the policy's camera order. Empty: fact's
    /// exterior and wrist cameras where the dataset has both, else every image or video
    /// feature of the dataset, sorted by name.
    pub cameras: Vec<String>,
    /// The proprioceptive state, one dimension of any width.
    pub state: String,
    /// The action, one dimension of any width.
    pub action: String,
    /// The F/T feature: `(27, 6)` windows, `(k, 6)` samples or one `(6,)` reading per frame
    /// (fx fy fz tx ty tz). Absent: `observation.wrench` where the dataset has it, else the
    /// dataset has no F/T (force-free methods only). Named here, it must exist.
    pub wrench: Option<String>,
}

impl Default for FeatureMap {
    fn default() -> Self {
        Self {
            cameras: Vec::new(),
            state: keys::STATE.into(),
            action: keys::ACTION.into(),
            wrench: None,
        }
    }
}

impl FeatureMap {
    /// Whether this is fact's own layout (every field at its default).
    pub fn is_default(&self) -> bool {
        *self == Self::default()
    }
}

/// How a dataset's F/T is recorded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WrenchLayout {
    /// `k` samples per frame (`(k, 6)`; `(6,)` is `k = 1`), resampled to windows of 27.
    Samples(usize),
    /// No F/T.
    Absent,
}

impl WrenchLayout {
    /// Whether the dataset has F/T.
    pub fn present(&self) -> bool {
        matches!(self, Self::Samples(_))
    }
}

/// A [`FeatureMap`] resolved against one dataset: the keys read and their shapes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Mapping {
    /// Camera features in the policy's order, with their `[height, width]` and whether they
    /// are stored as video.
    pub cameras: Vec<Camera>,
    /// The state key and width.
    pub state: (String, usize),
    /// The action key and width.
    pub action: (String, usize),
    /// The F/T key (none when absent).
    pub wrench: Option<String>,
    /// How the F/T is recorded.
    pub wrench_layout: WrenchLayout,
    /// The F/T feature's rank: 1 for `(6,)`, 2 for `(k, 6)` (0 without).
    pub wrench_rank: usize,
    /// Frames per second.
    pub fps: f64,
}

/// One camera feature.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Camera {
    /// The feature's key.
    pub key: String,
    /// `[height, width]`.
    pub shape: [usize; 2],
    /// Stored as video (`dtype: "video"`) rather than images in the parquet files.
    pub video: bool,
}

impl Mapping {
    /// What a window and the history span, in words.
    pub fn wrench_words(&self) -> String {
        let history = HISTORY_LEN as f64 / self.fps;
        match self.wrench_layout {
            WrenchLayout::Absent => {
                "none: the dataset has no F/T feature, so only force-free methods train on it"
                    .to_string()
            }
            WrenchLayout::Samples(k) if k == WINDOW_LEN => format!(
                "{} as ({WINDOW_LEN}, {WRENCH_DIM}) windows, read as they are; the history of \
                 {HISTORY_LEN} windows spans {history:.2} s at {} fps",
                self.wrench.as_deref().unwrap_or(""),
                self.fps
            ),
            WrenchLayout::Samples(k) => format!(
                "{} as {} per frame, resampled to windows of {WINDOW_LEN} by \
                 linear interpolation over each frame period (from the previous frame's last \
                 sample); the history of {HISTORY_LEN} windows spans {history:.2} s at {} fps",
                self.wrench.as_deref().unwrap_or(""),
                if self.wrench_rank == 1 {
                    format!("({WRENCH_DIM},)")
                } else {
                    format!("({k}, {WRENCH_DIM})")
                },
                self.fps
            ),
        }
    }

    /// The mapping, one line per role, as `fact dataset inspect` prints it.
    pub fn describe(&self, image_size: Option<usize>) -> String {
        let mut out = String::new();
        for (i, c) in self.cameras.iter().enumerate() {
            let resize = match image_size {
                Some(n) if c.shape != [n, n] => format!(
                    ", resized to {n} x {n} (bilinear, aspect kept, padded with black, as \
                     openpi's resize_with_pad)"
                ),
                _ => String::new(),
            };
            out.push_str(&format!(
                "camera {i}: {} ({} x {}{}){resize}\n",
                c.key,
                c.shape[0],
                c.shape[1],
                if c.video { ", video" } else { "" }
            ));
        }
        out.push_str(&format!(
            "state: {} ({})\naction: {} ({})\nwrench: {}\n",
            self.state.0,
            self.state.1,
            self.action.0,
            self.action.1,
            self.wrench_words()
        ));
        out
    }
}

/// The default cameras among a dataset's image and video features (`visual`, sorted by
/// name): fact's two where both are there, else all of them.
pub fn default_cameras(visual: &[String]) -> Vec<String> {
    if CAMERAS.iter().all(|c| visual.iter().any(|v| v == c)) {
        CAMERAS.iter().map(|c| c.to_string()).collect()
    } else {
        visual.to_vec()
    }
}

/// One frame's F/T as a window of [`WINDOW_LEN`] samples (`out`, `(27, 6)` row-major) from the
/// frame's `k` samples (`samples`, `(k, 6)`, oldest first) and the previous frame's last sample
/// (`prev`; the frame's first sample at an episode's start). The frame's period runs from the
/// previous frame's last sample (time 0) to this frame's last (time 1), the samples evenly
/// spaced in it (sample `j` at `(j + 1) / k`); the window's sample `m` is the linear
/// interpolation at `(m + 1) / 27`. So 27 samples are kept as they are, and a single reading
/// per frame becomes a ramp from the last frame's reading to this one's.
pub fn resample_window(prev: &[f32], samples: &[f32], out: &mut [f32]) {
    let k = samples.len() / WRENCH_DIM;
    debug_assert!(k >= 1 && prev.len() == WRENCH_DIM && out.len() == WINDOW_LEN * WRENCH_DIM);
    if k == WINDOW_LEN {
        out.copy_from_slice(samples);
        return;
    }
    // Knot i (0..=k) at time i / k: knot 0 is `prev`, knot j + 1 is sample j.
    let knot = |i: usize| -> &[f32] {
        if i == 0 {
            prev
        } else {
            &samples[(i - 1) * WRENCH_DIM..i * WRENCH_DIM]
        }
    };
    for m in 0..WINDOW_LEN {
        let t = (m + 1) as f64 / WINDOW_LEN as f64 * k as f64;
        let i = (t.floor() as usize).min(k - 1);
        let w = (t - i as f64) as f32;
        let (a, b) = (knot(i), knot(i + 1));
        for c in 0..WRENCH_DIM {
            out[m * WRENCH_DIM + c] = a[c] + w * (b[c] - a[c]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn reading(v: f32) -> Vec<f32> {
        (0..WRENCH_DIM).map(|c| v + c as f32).collect()
    }

    #[test]
    fn windows_of_27_pass_unchanged() {
        let s: Vec<f32> = (0..WINDOW_LEN * WRENCH_DIM)
            .map(|i| i as f32 * 0.5)
            .collect();
        let mut out = vec![0.0; s.len()];
        resample_window(&reading(-9.0), &s, &mut out);
        assert_eq!(out, s);
    }

    #[test]
    fn one_reading_per_frame_ramps_from_the_last_one() {
        let mut out = vec![0.0; WINDOW_LEN * WRENCH_DIM];
        resample_window(&reading(0.0), &reading(27.0), &mut out);
        for m in 0..WINDOW_LEN {
            for c in 0..WRENCH_DIM {
                let want = (m + 1) as f32 + c as f32;
                assert!((out[m * WRENCH_DIM + c] - want).abs() < 1e-4, "{m} {c}");
            }
        }
    }

    #[test]
    fn a_linear_signal_stays_linear_at_any_rate() {
        // Samples of f(t) = 3 t over a frame period at k per frame: every window sample is
        // f at its own time.
        for k in [1, 2, 5, 10, 26, 40, 100] {
            let samples: Vec<f32> = (0..k)
                .flat_map(|j| reading(3.0 * (j + 1) as f32 / k as f32))
                .collect();
            let mut out = vec![0.0; WINDOW_LEN * WRENCH_DIM];
            resample_window(&reading(0.0), &samples, &mut out);
            for m in 0..WINDOW_LEN {
                let want = 3.0 * (m + 1) as f32 / WINDOW_LEN as f32;
                let got = out[m * WRENCH_DIM];
                assert!(
                    (got - want).abs() < 1e-4,
                    "k {k}, sample {m}: {got} vs {want}"
                );
            }
        }
    }
}
