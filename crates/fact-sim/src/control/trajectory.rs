//! The trajectory generator: each 15 Hz command becomes a quintic segment of position, velocity
//! and acceleration, sampled at 1 kHz, continuous in position, velocity and acceleration at
//! segment joints (orientation: continuous in attitude, the angular rate eased in and out).

use crate::math::{M3, V3, exp_so3, mat_mul, scale};

/// Quintic coefficients per axis for `p(s) = sum c_k s^k`, s in [0, T].
#[derive(Debug, Clone, Copy)]
struct Quintic {
    c: [[f64; 6]; 3],
    duration: f64,
}

impl Quintic {
    fn new(p0: V3, v0: V3, a0: V3, p1: V3, v1: V3, duration: f64) -> Self {
        let t = duration;
        let mut c = [[0.0; 6]; 3];
        for k in 0..3 {
            let (dp, a1) = (p1[k] - p0[k], 0.0);
            c[k] = [
                p0[k],
                v0[k],
                a0[k] * 0.5,
                (20.0 * dp - (8.0 * v1[k] + 12.0 * v0[k]) * t - (3.0 * a0[k] - a1) * t * t)
                    / (2.0 * t.powi(3)),
                (-30.0 * dp + (14.0 * v1[k] + 16.0 * v0[k]) * t + (3.0 * a0[k] - 2.0 * a1) * t * t)
                    / (2.0 * t.powi(4)),
                (12.0 * dp - (6.0 * v1[k] + 6.0 * v0[k]) * t - (a0[k] - a1) * t * t)
                    / (2.0 * t.powi(5)),
            ];
        }
        Self { c, duration }
    }

    /// Position, velocity, acceleration at time `s` after the segment start (held after the end).
    fn eval(&self, s: f64) -> (V3, V3, V3) {
        let s = s.clamp(0.0, self.duration);
        let mut p = [0.0; 3];
        let mut v = [0.0; 3];
        let mut a = [0.0; 3];
        for k in 0..3 {
            let c = &self.c[k];
            p[k] = c[0] + s * (c[1] + s * (c[2] + s * (c[3] + s * (c[4] + s * c[5]))));
            v[k] = c[1] + s * (2.0 * c[2] + s * (3.0 * c[3] + s * (4.0 * c[4] + s * 5.0 * c[5])));
            a[k] = 2.0 * c[2] + s * (6.0 * c[3] + s * (12.0 * c[4] + s * 20.0 * c[5]));
        }
        (p, v, a)
    }
}

/// A desired end-effector state.
#[derive(Debug, Clone, Copy)]
pub struct Reference {
    /// Position (m).
    pub p: V3,
    /// Linear velocity (m/s).
    pub v: V3,
    /// Linear acceleration (m/s^2).
    pub a: V3,
    /// Orientation, row-major rotation.
    pub r: M3,
    /// Angular velocity (rad/s, world).
    pub w: V3,
    /// Angular acceleration (rad/s^2, world).
    pub alpha: V3,
}

/// One segment from the reference at the previous command to the new goal.
#[derive(Debug, Clone)]
pub struct Segment {
    start: f64,
    pos: Quintic,
    r0: M3,
    rotvec: V3,
}

impl Segment {
    /// Holds a pose.
    pub fn hold(t: f64, p: V3, r: M3) -> Self {
        Self {
            start: t,
            pos: Quintic::new(p, [0.0; 3], [0.0; 3], p, [0.0; 3], 1.0),
            r0: r,
            rotvec: [0.0; 3],
        }
    }

    /// From the reference `from` at time `t` to position `p1` (arriving with velocity `v1`) and
    /// orientation `r1 = exp(rotvec) from.r`, over `duration` seconds.
    pub fn new(t: f64, from: &Reference, p1: V3, v1: V3, rotvec: V3, duration: f64) -> Self {
        Self {
            start: t,
            pos: Quintic::new(from.p, from.v, from.a, p1, v1, duration),
            r0: from.r,
            rotvec,
        }
    }

    /// The reference at time `t`. After the segment's end it keeps the end point (the last
    /// commanded velocity is not extrapolated: a missing command means stop there). At the end
    /// itself (to a microsecond) it still reports the arrival velocity, so the next segment
    /// chains on smoothly.
    pub fn at(&self, t: f64) -> Reference {
        let s = t - self.start;
        let d = self.pos.duration;
        let (p, mut v, mut a) = self.pos.eval(s);
        if s > d + 1e-6 {
            v = [0.0; 3];
            a = [0.0; 3];
        }
        // Orientation: a quintic easing u(s) from 0 to 1 with zero end rates.
        let x = (s / d).clamp(0.0, 1.0);
        let u = x * x * x * (10.0 - 15.0 * x + 6.0 * x * x);
        let du = 30.0 * x * x * (1.0 - x) * (1.0 - x) / d;
        let ddu = 60.0 * x * (1.0 - x) * (1.0 - 2.0 * x) / (d * d);
        let r = mat_mul(&exp_so3(scale(self.rotvec, u)), &self.r0);
        Reference {
            p,
            v,
            a,
            r,
            w: scale(self.rotvec, du),
            alpha: scale(self.rotvec, ddu),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quintic_meets_its_boundary_conditions() {
        let q = Quintic::new(
            [0.0, 1.0, 2.0],
            [0.1, 0.0, -0.2],
            [1.0, 0.0, 0.0],
            [0.5, 1.0, 1.0],
            [0.3, 0.0, 0.0],
            0.0667,
        );
        let (p, v, a) = q.eval(0.0);
        assert_eq!(p, [0.0, 1.0, 2.0]);
        assert_eq!(v, [0.1, 0.0, -0.2]);
        assert!((a[0] - 1.0).abs() < 1e-12);
        let (p, v, a) = q.eval(0.0667);
        for k in 0..3 {
            assert!((p[k] - [0.5, 1.0, 1.0][k]).abs() < 1e-9, "{p:?}");
            assert!((v[k] - [0.3, 0.0, 0.0][k]).abs() < 1e-7, "{v:?}");
            assert!(a[k].abs() < 1e-5, "{a:?}");
        }
    }
}
