//! Image augmentation for training.

use fact_core::Image;

/// `img` moved by `dx` pixels right and `dy` pixels down: pixel `(x, y)` of the result is
/// pixel `(x - dx, y - dy)` of `img`, clamped to the image, so the edge pixels repeat into
/// the gap (the replicate padding and crop of DrQ).
pub fn shift_image(img: &Image, dx: i64, dy: i64) -> Image {
    let (w, h) = (img.width as i64, img.height as i64);
    let mut rgb = Vec::with_capacity(img.rgb.len());
    for y in 0..h {
        let sy = (y - dy).clamp(0, h - 1);
        for x in 0..w {
            let sx = (x - dx).clamp(0, w - 1);
            let k = 3 * (sy * w + sx) as usize;
            rgb.extend_from_slice(&img.rgb[k..k + 3]);
        }
    }
    Image {
        height: img.height,
        width: img.width,
        rgb,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 4 x 3 image whose pixel (x, y) is (x, y, 7).
    fn ramp() -> Image {
        let (w, h) = (4, 3);
        let mut rgb = Vec::new();
        for y in 0..h {
            for x in 0..w {
                rgb.extend_from_slice(&[x as u8, y as u8, 7]);
            }
        }
        Image {
            height: h,
            width: w,
            rgb,
        }
    }

    fn at(img: &Image, x: usize, y: usize) -> [u8; 3] {
        let k = 3 * (y * img.width + x);
        [img.rgb[k], img.rgb[k + 1], img.rgb[k + 2]]
    }

    #[test]
    fn a_shift_moves_the_content_and_repeats_the_edge() {
        let img = ramp();
        assert_eq!(shift_image(&img, 0, 0), img);
        let s = shift_image(&img, 1, -1);
        // Content moved one right and one up.
        assert_eq!(at(&s, 2, 0), [1, 1, 7]);
        assert_eq!(at(&s, 3, 1), [2, 2, 7]);
        // The gap on the left repeats column 0, the one at the bottom row 2.
        assert_eq!(at(&s, 0, 0), [0, 1, 7]);
        assert_eq!(at(&s, 1, 2), [0, 2, 7]);
        // Shifts beyond the image repeat the far edge everywhere.
        let far = shift_image(&img, 10, 0);
        assert!((0..4).all(|x| at(&far, x, 1) == [0, 1, 7]));
    }
}
