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

    /// This image in a `size x size` square, as openpi's `resize_with_pad` makes a policy's
    /// input: scaled to fit with its aspect ratio kept (PIL's bilinear filter: a triangle
    /// widened by the scale factor when shrinking, so every source pixel counts), then centred
    /// on black. A square image of that size is returned as it is.
    pub fn resized_with_pad(&self, size: usize) -> Image {
        if self.height == size && self.width == size {
            return self.clone();
        }
        let ratio = (self.width as f64 / size as f64).max(self.height as f64 / size as f64);
        let rw = ((self.width as f64 / ratio) as usize).clamp(1, size);
        let rh = ((self.height as f64 / ratio) as usize).clamp(1, size);
        let (cols, rows) = (filter_taps(self.width, rw), filter_taps(self.height, rh));
        // Horizontal pass into (height, rw, 3) floats, then vertical into the padded square.
        let mut mid = vec![0.0f32; self.height * rw * 3];
        for y in 0..self.height {
            for (x, (start, w)) in cols.iter().enumerate() {
                for ch in 0..3 {
                    let mut acc = 0.0;
                    for (k, wk) in w.iter().enumerate() {
                        acc += wk * self.rgb[(y * self.width + start + k) * 3 + ch] as f32;
                    }
                    mid[(y * rw + x) * 3 + ch] = acc;
                }
            }
        }
        let (top, left) = ((size - rh) / 2, (size - rw) / 2);
        let mut out = Image::black(size, size);
        for (y, (start, w)) in rows.iter().enumerate() {
            for x in 0..rw {
                for ch in 0..3 {
                    let mut acc = 0.0;
                    for (k, wk) in w.iter().enumerate() {
                        acc += wk * mid[((start + k) * rw + x) * 3 + ch];
                    }
                    out.rgb[((top + y) * size + left + x) * 3 + ch] =
                        acc.round().clamp(0.0, 255.0) as u8;
                }
            }
        }
        out
    }
}

/// The bilinear filter's taps from `n_in` to `n_out` pixels along one axis, as PIL computes
/// them: per output pixel the first input pixel and the normalised weights from it on.
fn filter_taps(n_in: usize, n_out: usize) -> Vec<(usize, Vec<f32>)> {
    let scale = n_in as f64 / n_out as f64;
    let support = scale.max(1.0);
    (0..n_out)
        .map(|x| {
            let centre = (x as f64 + 0.5) * scale;
            let lo = ((centre - support).floor().max(0.0)) as usize;
            let hi = ((centre + support).ceil() as usize).min(n_in);
            let mut w: Vec<f64> = (lo..hi)
                .map(|i| (1.0 - ((i as f64 + 0.5 - centre) / support).abs()).max(0.0))
                .collect();
            let total: f64 = w.iter().sum();
            w.iter_mut().for_each(|v| *v /= total);
            (lo, w.into_iter().map(|v| v as f32).collect())
        })
        .collect()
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

/// The largest fall of component `axis` within a window given as rows of `WRENCH_DIM` values:
/// how far a sample lies below the highest sample before it (0 for a steady or rising window).
/// A seat's click, a slip or a let-go makes one in `fz`. [`ForceWindow::largest_fall`] is the
/// same in f64, from a given starting peak.
pub fn window_largest_fall(values: &[f32], axis: usize) -> f32 {
    let mut peak = f32::NEG_INFINITY;
    let mut fall = 0.0f32;
    for row in values.chunks_exact(WRENCH_DIM) {
        peak = peak.max(row[axis]);
        fall = fall.max(peak - row[axis]);
    }
    fall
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

    fn pattern(h: usize, w: usize, a: usize, b: usize, c: usize) -> Image {
        let rgb = (0..h)
            .flat_map(|y| {
                (0..w)
                    .flat_map(move |x| (0..3).map(move |ch| ((x * a + y * b + ch * c) % 256) as u8))
            })
            .collect();
        Image::new(h, w, rgb).unwrap()
    }

    /// Against PIL 12's `Image.resize(BILINEAR)` into openpi's `resize_with_pad` layout (the
    /// values printed by the script in the test's comment, within 1 for PIL's fixed-point
    /// arithmetic): `np.array(Image.fromarray(a).resize((rw, rh), Image.BILINEAR))` centred on
    /// zeros, `a[y, x, c] = (x * 37 + y * 11 + c * 50) % 256` of 6 x 10 into 4 x 4, and
    /// `(x * 53 + y * 29 + c * 70) % 256` of 3 x 5 into 8 x 8.
    #[test]
    fn resizing_with_pad_matches_pil_bilinear_in_openpis_layout() {
        let down: [u8; 48] = [
            0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 51, 101, 151, 134, 172, 149, 166, 97, 79, 66, 104,
            154, 78, 128, 175, 161, 180, 135, 136, 79, 98, 86, 131, 181, 0, 0, 0, 0, 0, 0, 0, 0, 0,
            0, 0, 0,
        ];
        let up_rows: [u8; 96] = [
            0, 70, 140, 23, 93, 163, 56, 126, 196, 89, 159, 229, 123, 193, 183, 156, 226, 56, 189,
            115, 73, 212, 26, 96, 18, 88, 158, 41, 111, 181, 74, 144, 204, 107, 177, 137, 141, 161,
            91, 174, 94, 64, 207, 63, 91, 230, 44, 114, 40, 110, 180, 63, 133, 203, 96, 166, 220,
            129, 199, 93, 163, 153, 47, 196, 26, 80, 175, 43, 113, 156, 66, 136, 58, 128, 198, 81,
            151, 221, 114, 184, 238, 147, 217, 111, 181, 171, 65, 214, 44, 98, 103, 61, 131, 14,
            84, 154,
        ];
        let mut up = vec![0u8; 8 * 8 * 3];
        // Rows 2-5 of 8 hold the 8 x 4 resized image.
        up[2 * 8 * 3..6 * 8 * 3].copy_from_slice(&up_rows);
        for (img, size, want) in [
            (pattern(6, 10, 37, 11, 50), 4, down.to_vec()),
            (pattern(3, 5, 53, 29, 70), 8, up),
        ] {
            let got = img.resized_with_pad(size);
            assert_eq!((got.height, got.width), (size, size));
            for (i, (g, w)) in got.rgb.iter().zip(&want).enumerate() {
                assert!(g.abs_diff(*w) <= 1, "{size}: byte {i}: {g} vs PIL {w}");
            }
        }
        let same = pattern(4, 4, 3, 5, 7);
        assert_eq!(same.resized_with_pad(4), same);
    }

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
