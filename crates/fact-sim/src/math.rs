//! Small fixed-size linear algebra for the controller and the scene: 3-vectors, row-major 3x3
//! rotations, axis-angle maps, and a Cholesky solve for the 6x6 operational-space matrix.

/// A 3-vector.
pub type V3 = [f64; 3];
/// A row-major 3x3 matrix.
pub type M3 = [f64; 9];

/// a + b
pub fn add(a: V3, b: V3) -> V3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
/// a - b
pub fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
/// s a
pub fn scale(a: V3, s: f64) -> V3 {
    [a[0] * s, a[1] * s, a[2] * s]
}
/// a . b
pub fn dot(a: V3, b: V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
/// a x b
pub fn cross(a: V3, b: V3) -> V3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}
/// |a|
pub fn norm(a: V3) -> f64 {
    dot(a, a).sqrt()
}

/// M v
pub fn mat_vec(m: &M3, v: V3) -> V3 {
    [
        m[0] * v[0] + m[1] * v[1] + m[2] * v[2],
        m[3] * v[0] + m[4] * v[1] + m[5] * v[2],
        m[6] * v[0] + m[7] * v[1] + m[8] * v[2],
    ]
}
/// M^T v
pub fn mat_t_vec(m: &M3, v: V3) -> V3 {
    [
        m[0] * v[0] + m[3] * v[1] + m[6] * v[2],
        m[1] * v[0] + m[4] * v[1] + m[7] * v[2],
        m[2] * v[0] + m[5] * v[1] + m[8] * v[2],
    ]
}
/// A B
pub fn mat_mul(a: &M3, b: &M3) -> M3 {
    let mut out = [0.0; 9];
    for r in 0..3 {
        for c in 0..3 {
            out[3 * r + c] = (0..3).map(|k| a[3 * r + k] * b[3 * k + c]).sum();
        }
    }
    out
}
/// A^T
pub fn transpose(a: &M3) -> M3 {
    [a[0], a[3], a[6], a[1], a[4], a[7], a[2], a[5], a[8]]
}

/// The rotation `exp([w]x)` for a rotation vector w (axis * angle, rad).
pub fn exp_so3(w: V3) -> M3 {
    let th = norm(w);
    if th < 1e-12 {
        return [1.0, -w[2], w[1], w[2], 1.0, -w[0], -w[1], w[0], 1.0];
    }
    let k = scale(w, 1.0 / th);
    let (s, c) = th.sin_cos();
    let v = 1.0 - c;
    [
        c + k[0] * k[0] * v,
        k[0] * k[1] * v - k[2] * s,
        k[0] * k[2] * v + k[1] * s,
        k[1] * k[0] * v + k[2] * s,
        c + k[1] * k[1] * v,
        k[1] * k[2] * v - k[0] * s,
        k[2] * k[0] * v - k[1] * s,
        k[2] * k[1] * v + k[0] * s,
        c + k[2] * k[2] * v,
    ]
}

/// The rotation vector of a rotation matrix (inverse of [`exp_so3`], angle in [0, pi]).
pub fn log_so3(r: &M3) -> V3 {
    let cos = ((r[0] + r[4] + r[8] - 1.0) * 0.5).clamp(-1.0, 1.0);
    let th = cos.acos();
    let vee = [r[7] - r[5], r[2] - r[6], r[3] - r[1]];
    if th < 1e-9 {
        return scale(vee, 0.5);
    }
    if th > std::f64::consts::PI - 1e-6 {
        // Near pi: the axis from the diagonal.
        let x = ((r[0] + 1.0) * 0.5).max(0.0).sqrt();
        let y = ((r[4] + 1.0) * 0.5).max(0.0).sqrt().copysign(r[1] + r[3]);
        let z = ((r[8] + 1.0) * 0.5).max(0.0).sqrt().copysign(r[2] + r[6]);
        return scale([x, y, z], th / norm([x, y, z]).max(1e-12));
    }
    scale(vee, th / (2.0 * th.sin()))
}

/// Unit quaternion `[w, x, y, z]` of a rotation matrix (w >= 0). Near a half turn w is near 0
/// and its sign, so the whole quaternion's, flips with noise: use [`quat_near`] for anything
/// that must vary continuously (a policy's state).
pub fn mat_to_quat(r: &M3) -> [f64; 4] {
    let t = r[0] + r[4] + r[8];
    let q = if t > 0.0 {
        let s = (t + 1.0).sqrt() * 2.0;
        [
            0.25 * s,
            (r[7] - r[5]) / s,
            (r[2] - r[6]) / s,
            (r[3] - r[1]) / s,
        ]
    } else if r[0] > r[4] && r[0] > r[8] {
        let s = (1.0 + r[0] - r[4] - r[8]).sqrt() * 2.0;
        [
            (r[7] - r[5]) / s,
            0.25 * s,
            (r[1] + r[3]) / s,
            (r[2] + r[6]) / s,
        ]
    } else if r[4] > r[8] {
        let s = (1.0 + r[4] - r[0] - r[8]).sqrt() * 2.0;
        [
            (r[2] - r[6]) / s,
            (r[1] + r[3]) / s,
            0.25 * s,
            (r[5] + r[7]) / s,
        ]
    } else {
        let s = (1.0 + r[8] - r[0] - r[4]).sqrt() * 2.0;
        [
            (r[3] - r[1]) / s,
            (r[2] + r[6]) / s,
            (r[5] + r[7]) / s,
            0.25 * s,
        ]
    };
    let n = (q.iter().map(|v| v * v).sum::<f64>()).sqrt();
    let q = q.map(|v| v / n);
    if q[0] < 0.0 { q.map(|v| -v) } else { q }
}

/// The quaternion of `r` on the side of `reference`'s hemisphere (`q . reference >= 0`).
/// `q` and `-q` are the same rotation; picking the one nearer a fixed reference makes the
/// representation continuous for every rotation within a half turn of it, where "w >= 0" jumps
/// between `q` and `-q` at every half turn (the tool pointing down is one: w = 0).
pub fn quat_near(r: &M3, reference: &[f64; 4]) -> [f64; 4] {
    let q = mat_to_quat(r);
    let dot: f64 = q.iter().zip(reference).map(|(a, b)| a * b).sum();
    if dot < 0.0 { q.map(|v| -v) } else { q }
}

/// Solves `A x = b` in place for a symmetric positive definite `n x n` row-major A (Cholesky,
/// with `damping` added to the diagonal). `a` is overwritten with the factor. Returns false when
/// A is not positive definite.
pub fn cholesky_solve<const N: usize>(
    a: &mut [[f64; N]; N],
    b: &mut [f64; N],
    damping: f64,
) -> bool {
    if !cholesky_factor(a, damping) {
        return false;
    }
    cholesky_apply(a, b);
    true
}

/// Factors `A + damping I = L L^T` in place (lower triangle). False when not positive definite.
pub fn cholesky_factor<const N: usize>(a: &mut [[f64; N]; N], damping: f64) -> bool {
    for (i, row) in a.iter_mut().enumerate() {
        row[i] += damping;
    }
    for j in 0..N {
        let mut d = a[j][j];
        for k in 0..j {
            d -= a[j][k] * a[j][k];
        }
        if d <= 0.0 {
            return false;
        }
        let d = d.sqrt();
        a[j][j] = d;
        for i in j + 1..N {
            let mut s = a[i][j];
            for k in 0..j {
                s -= a[i][k] * a[j][k];
            }
            a[i][j] = s / d;
        }
    }
    true
}

/// Solves `L L^T x = b` in place with a factor from [`cholesky_factor`].
pub fn cholesky_apply<const N: usize>(a: &[[f64; N]; N], b: &mut [f64; N]) {
    for i in 0..N {
        let mut s = b[i];
        for k in 0..i {
            s -= a[i][k] * b[k];
        }
        b[i] = s / a[i][i];
    }
    for i in (0..N).rev() {
        let mut s = b[i];
        for k in i + 1..N {
            s -= a[k][i] * b[k];
        }
        b[i] = s / a[i][i];
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_and_log_are_inverse() {
        for w in [
            [0.1, -0.2, 0.3],
            [1e-8, 0.0, 0.0],
            [0.0, 3.0, 0.0],
            [2.0, 1.0, -0.5],
        ] {
            let back = log_so3(&exp_so3(w));
            for k in 0..3 {
                assert!((back[k] - w[k]).abs() < 1e-7, "{w:?} -> {back:?}");
            }
        }
    }

    #[test]
    fn quaternion_of_a_quarter_turn() {
        let q = mat_to_quat(&exp_so3([0.0, 0.0, std::f64::consts::FRAC_PI_2]));
        let h = std::f64::consts::FRAC_1_SQRT_2;
        for (a, b) in q.iter().zip([h, 0.0, 0.0, h]) {
            assert!((a - b).abs() < 1e-12, "{q:?}");
        }
    }

    #[test]
    fn quaternion_near_a_reference_is_continuous_through_a_half_turn() {
        // The tool pointing down is a half turn about x: w = 0, where "w >= 0" flips the sign
        // of the whole quaternion with the smallest tilt. Tilts of a thousandth of a radian
        // either way must give nearby quaternions.
        let down = exp_so3([std::f64::consts::PI, 0.0, 0.0]);
        let reference = [0.0, 1.0, 0.0, 0.0];
        let mut seen = Vec::new();
        for tilt in [-1e-3, -1e-9, 0.0, 1e-9, 1e-3] {
            let r = mat_mul(&down, &exp_so3([tilt, 0.0, 0.0]));
            let q = quat_near(&r, &reference);
            assert!(q[1] > 0.99, "tilt {tilt}: {q:?}");
            seen.push(q);
        }
        for w in seen.windows(2) {
            let d: f64 = w[0].iter().zip(&w[1]).map(|(a, b)| (a - b).abs()).sum();
            assert!(d < 2e-3, "{:?} -> {:?}", w[0], w[1]);
        }
        // The plain conversion does jump there: this is the case the reference exists for.
        let a = mat_to_quat(&mat_mul(&down, &exp_so3([-1e-3, 0.0, 0.0])));
        let b = mat_to_quat(&mat_mul(&down, &exp_so3([1e-3, 0.0, 0.0])));
        assert!((a[1] - b[1]).abs() > 1.9, "{a:?} {b:?}");
    }

    #[test]
    fn cholesky_solves_a_known_system() {
        let mut a = [[4.0, 2.0, 0.0], [2.0, 3.0, 1.0], [0.0, 1.0, 2.0]];
        let x = [1.0, -2.0, 0.5];
        let mut b = [4.0 * 1.0 - 4.0, 2.0 - 6.0 + 0.5, -2.0 + 1.0];
        assert!(cholesky_solve(&mut a, &mut b, 0.0));
        for k in 0..3 {
            assert!((b[k] - x[k]).abs() < 1e-12, "{b:?}");
        }
        let mut bad = [[-1.0, 0.0], [0.0, 1.0]];
        assert!(!cholesky_solve(&mut bad, &mut [1.0, 1.0], 0.0));
    }
}
