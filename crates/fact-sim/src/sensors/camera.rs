//! CPU cameras by ray casting (`mj_multiRay`): one ray per pixel through a pinhole, coloured by
//! the hit geom's RGBA (or the task's own shading, e.g. the ink of a mark) with a directional
//! light plus ambient, and a depth image. No OpenGL needed.

use fact_core::Image;
use fact_mujoco::Data;

use crate::math::{M3, V3, mat_vec, norm};

/// Background colour where a ray hits nothing.
const SKY: [f32; 3] = [0.78, 0.8, 0.84];
/// Direction towards the light (world).
const LIGHT: V3 = [-0.35, 0.25, 0.9];
/// Ambient share of the lighting.
const AMBIENT: f32 = 0.35;

/// One rendered view.
#[derive(Debug, Clone)]
pub struct Frame {
    /// RGB image.
    pub image: Image,
    /// Depth along each ray (m), `(height, width)`; `f32::INFINITY` where nothing was hit.
    pub depth: Vec<f32>,
}

/// A pinhole camera that renders by casting one ray per pixel.
#[derive(Debug, Clone)]
pub struct RayCamera {
    width: usize,
    height: usize,
    dirs_cam: Vec<V3>,
    dirs_world: Vec<f64>,
    geom: Vec<i32>,
    dist: Vec<f64>,
    normal: Vec<f64>,
}

impl RayCamera {
    /// A camera of `width x height` pixels with vertical field of view `fov_y` (rad). Camera
    /// frame: x right, y down, z forward.
    pub fn new(width: usize, height: usize, fov_y: f64) -> Self {
        let f = 0.5 * height as f64 / (0.5 * fov_y).tan();
        let mut dirs_cam = Vec::with_capacity(width * height);
        for r in 0..height {
            for c in 0..width {
                let x = (c as f64 + 0.5 - 0.5 * width as f64) / f;
                let y = (r as f64 + 0.5 - 0.5 * height as f64) / f;
                let n = norm([x, y, 1.0]);
                dirs_cam.push([x / n, y / n, 1.0 / n]);
            }
        }
        let n = width * height;
        Self {
            width,
            height,
            dirs_cam,
            dirs_world: vec![0.0; 3 * n],
            geom: vec![0; n],
            dist: vec![0.0; n],
            normal: vec![0.0; 3 * n],
        }
    }

    /// Renders from `origin` with orientation `rot` (columns: the camera's x, y, z in world),
    /// not seeing the geoms of `exclude_body` (the camera's own mount). `shade(geom, point)` may
    /// override a geom's colour at a hit point.
    pub fn render(
        &mut self,
        data: &mut Data,
        origin: V3,
        rot: &M3,
        exclude_body: Option<usize>,
        shade: &dyn Fn(usize, V3) -> Option<[f32; 3]>,
    ) -> Frame {
        for (i, d) in self.dirs_cam.iter().enumerate() {
            let w = mat_vec(rot, *d);
            self.dirs_world[3 * i..3 * i + 3].copy_from_slice(&w);
        }
        data.multi_ray(
            origin,
            &self.dirs_world,
            exclude_body,
            10.0,
            &mut self.geom,
            &mut self.dist,
            Some(&mut self.normal),
        )
        .expect("buffers sized for the image");
        let ln = norm(LIGHT);
        let light = [LIGHT[0] / ln, LIGHT[1] / ln, LIGHT[2] / ln];
        let model = data.model().clone();
        let n = self.width * self.height;
        let mut rgb = Vec::with_capacity(3 * n);
        let mut depth = Vec::with_capacity(n);
        for i in 0..n {
            let g = self.geom[i];
            let d = self.dist[i];
            if g < 0 || d < 0.0 {
                rgb.extend(SKY.map(|v| (v * 255.0) as u8));
                depth.push(f32::INFINITY);
                continue;
            }
            let g = g as usize;
            let dir = &self.dirs_world[3 * i..3 * i + 3];
            let p = [
                origin[0] + d * dir[0],
                origin[1] + d * dir[1],
                origin[2] + d * dir[2],
            ];
            let base = shade(g, p).unwrap_or_else(|| {
                let c = model.geom_rgba(g);
                [c[0], c[1], c[2]]
            });
            let nrm = &self.normal[3 * i..3 * i + 3];
            let lambert = (nrm[0] * light[0] + nrm[1] * light[1] + nrm[2] * light[2]).abs() as f32;
            let k = AMBIENT + (1.0 - AMBIENT) * lambert;
            rgb.extend(base.map(|v| ((v * k).clamp(0.0, 1.0) * 255.0).round() as u8));
            depth.push(d as f32);
        }
        Frame {
            image: Image {
                height: self.height,
                width: self.width,
                rgb,
            },
            depth,
        }
    }
}

/// A Gaussian blur of standard deviation `sigma` pixels (separable, edges clamped), as the paper
/// applies to the key task's images (sigma = 2).
pub fn gaussian_blur(img: Image, sigma: f64) -> Image {
    if sigma <= 0.0 {
        return img;
    }
    let radius = (3.0 * sigma).ceil() as isize;
    let kernel: Vec<f32> = (-radius..=radius)
        .map(|i| (-(i * i) as f64 / (2.0 * sigma * sigma)).exp() as f32)
        .collect();
    let sum: f32 = kernel.iter().sum();
    let kernel: Vec<f32> = kernel.iter().map(|k| k / sum).collect();
    let (h, w) = (img.height, img.width);
    let src: Vec<f32> = img.rgb.iter().map(|&v| v as f32).collect();
    let mut tmp = vec![0.0f32; src.len()];
    blur_pass(&src, &mut tmp, h, w, &kernel, radius, true);
    let mut out = vec![0.0f32; src.len()];
    blur_pass(&tmp, &mut out, h, w, &kernel, radius, false);
    let out: Vec<u8> = out
        .iter()
        .map(|v| v.round().clamp(0.0, 255.0) as u8)
        .collect();
    Image {
        height: img.height,
        width: img.width,
        rgb: out,
    }
}

/// One 1-D pass of a separable blur over an `(h, w, 3)` image, along rows (`horizontal`) or
/// columns, edges clamped.
fn blur_pass(
    src: &[f32],
    dst: &mut [f32],
    h: usize,
    w: usize,
    kernel: &[f32],
    radius: isize,
    horizontal: bool,
) {
    let (h, w) = (h as isize, w as isize);
    for r in 0..h {
        for c in 0..w {
            for ch in 0..3 {
                let mut acc = 0.0;
                for (ki, k) in kernel.iter().enumerate() {
                    let o = ki as isize - radius;
                    let (rr, cc) = if horizontal {
                        (r, (c + o).clamp(0, w - 1))
                    } else {
                        ((r + o).clamp(0, h - 1), c)
                    };
                    acc += k * src[((rr * w + cc) * 3 + ch) as usize];
                }
                dst[((r * w + c) * 3 + ch) as usize] = acc;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn blur_keeps_flat_images_and_spreads_a_dot() {
        let flat = Image {
            height: 8,
            width: 8,
            rgb: vec![100; 192],
        };
        assert_eq!(gaussian_blur(flat.clone(), 2.0).rgb, flat.rgb);
        let mut dot = Image::black(9, 9);
        dot.rgb[(4 * 9 + 4) * 3] = 255;
        let b = gaussian_blur(dot, 2.0);
        assert!(b.rgb[(4 * 9 + 4) * 3] < 30);
        assert!(b.rgb[(4 * 9 + 6) * 3] > 0);
    }
}
