use serde::{Deserialize, Serialize};

use crate::{CoreError, HISTORY_LEN, WINDOW_LEN, WRENCH_DIM};

/// An RGB image, row-major `(height, width, 3)` bytes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Image {
    /// Height in pixels.
    pub height: usize,
    /// Width in pixels.
    pub width: usize,
    /// `(height, width, 3)` bytes.
    pub rgb: Vec<u8>,
}

impl Image {
    /// The byte count of a `height x width` RGB image, None when it overflows.
    pub fn bytes_for(height: usize, width: usize) -> Option<usize> {
        height.checked_mul(width)?.checked_mul(3)
    }

    /// An image from raw bytes; errors when the length does not match the shape (or the shape
    /// overflows).
    pub fn new(height: usize, width: usize, rgb: Vec<u8>) -> Result<Self, CoreError> {
        let expected = Self::bytes_for(height, width).unwrap_or(usize::MAX);
        if rgb.len() != expected {
            return Err(CoreError::Shape {
                field: "image".into(),
                shape: vec![height, width, 3],
                expected,
                got: rgb.len(),
            });
        }
        Ok(Self { height, width, rgb })
    }

    /// A black image.
    pub fn black(height: usize, width: usize) -> Self {
        Self {
            height,
            width,
            rgb: vec![0; height * width * 3],
        }
    }
}

/// One F/T window: [`WINDOW_LEN`] samples of `[fx, fy, fz, tx, ty, tz]`, row-major `(27, 6)`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ForceWindow(pub Vec<f32>);

impl ForceWindow {
    /// Number of values in a window.
    pub const LEN: usize = WINDOW_LEN * WRENCH_DIM;

    /// A window of zeros (free space, bias removed).
    pub fn zeros() -> Self {
        Self(vec![0.0; Self::LEN])
    }

    /// A window from `(27, 6)` row-major values.
    pub fn new(values: Vec<f32>) -> Result<Self, CoreError> {
        if values.len() != Self::LEN {
            return Err(CoreError::Shape {
                field: "wrench".into(),
                shape: vec![WINDOW_LEN, WRENCH_DIM],
                expected: Self::LEN,
                got: values.len(),
            });
        }
        Ok(Self(values))
    }

    /// Mean over the window's samples: `[fx, fy, fz, tx, ty, tz]`.
    pub fn mean(&self) -> [f32; WRENCH_DIM] {
        window_mean(&self.0)
    }

    /// The largest fall of component `axis` within the window: the highest value so far minus
    /// a later sample, the highest starting at `peak` (`f64::NEG_INFINITY` for the window
    /// alone, or the highest of what came before it). A click shows as a fall; a steady or
    /// rising push as none.
    pub fn largest_fall(&self, axis: usize, peak: f64) -> f64 {
        let mut peak = peak;
        let mut fall = 0.0f64;
        for row in self.0.chunks_exact(WRENCH_DIM) {
            let v = row[axis] as f64;
            peak = peak.max(v);
            fall = fall.max(peak - v);
        }
        fall
    }
}

/// The mean wrench of a window given as rows of `WRENCH_DIM` values (a `ForceWindow`'s data,
/// or a dataset's `observation.wrench` row).
pub fn window_mean(values: &[f32]) -> [f32; WRENCH_DIM] {
    let mut m = [0.0f32; WRENCH_DIM];
    let rows = (values.len() / WRENCH_DIM).max(1);
    for row in values.chunks_exact(WRENCH_DIM) {
        for (a, b) in m.iter_mut().zip(row) {
            *a += b;
        }
    }
    m.map(|v| v / rows as f32)
}

/// What the policy sees at one 15 Hz step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Observation {
    /// Camera images, exterior first then wrist.
    pub images: Vec<Image>,
    /// Proprioceptive state (end-effector pose and joints).
    pub state: Vec<f32>,
    /// The current F/T window.
    pub wrench: ForceWindow,
    /// The [`HISTORY_LEN`] previous windows, oldest first.
    pub history: Vec<ForceWindow>,
    /// The language instruction.
    pub instruction: String,
}

impl Observation {
    /// Advance the F/T stream by one policy step: the current window joins the history (the
    /// oldest window leaves) and `window` becomes the current one.
    pub fn push_window(&mut self, window: ForceWindow) {
        let current = std::mem::replace(&mut self.wrench, window);
        if !self.history.is_empty() {
            self.history.remove(0);
        }
        self.history.push(current);
    }

    /// An observation with black images, zero force and the given state, for tests and
    /// shape checks.
    pub fn blank(cameras: usize, image_size: usize, state_dim: usize, instruction: &str) -> Self {
        Self {
            images: vec![Image::black(image_size, image_size); cameras],
            state: vec![0.0; state_dim],
            wrench: ForceWindow::zeros(),
            history: vec![ForceWindow::zeros(); HISTORY_LEN],
            instruction: instruction.to_string(),
        }
    }
}

/// An action chunk, row-major `(horizon, action_dim)`, in physical units.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActionChunk {
    /// Steps in the chunk.
    pub horizon: usize,
    /// Values per step.
    pub action_dim: usize,
    /// `(horizon, action_dim)` values.
    pub data: Vec<f32>,
}

impl ActionChunk {
    /// A chunk from row-major values; errors when the length does not match.
    pub fn new(horizon: usize, action_dim: usize, data: Vec<f32>) -> Result<Self, CoreError> {
        if data.len() != horizon * action_dim {
            return Err(CoreError::Shape {
                field: "actions".into(),
                shape: vec![horizon, action_dim],
                expected: horizon * action_dim,
                got: data.len(),
            });
        }
        Ok(Self {
            horizon,
            action_dim,
            data,
        })
    }

    /// Step `i` of the chunk.
    pub fn step(&self, i: usize) -> &[f32] {
        &self.data[i * self.action_dim..(i + 1) * self.action_dim]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn push_window_shifts_the_history_by_one() {
        let mut o = Observation::blank(2, 4, 3, "x");
        for i in 0..3 {
            o.push_window(ForceWindow(vec![i as f32 + 1.0; ForceWindow::LEN]));
        }
        assert_eq!(o.history.len(), HISTORY_LEN);
        assert_eq!(o.wrench.0[0], 3.0);
        assert_eq!(o.history[HISTORY_LEN - 1].0[0], 2.0);
        assert_eq!(o.history[HISTORY_LEN - 2].0[0], 1.0);
        assert_eq!(o.history[HISTORY_LEN - 3].0[0], 0.0);
        assert_eq!(o.wrench.mean()[0], 3.0);
    }
}
