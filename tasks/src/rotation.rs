//! Small rotation helpers on MuJoCo's row-major 3x3 matrices (`[f64; 9]`).
//!
//! End-effector orientations travel as the 6-D representation of Zhou et al. (2019): the first
//! two columns of the rotation matrix. It is continuous, unlike quaternions or Euler angles, which
//! is why the diffusion policies predict it.

pub type Mat3 = [f64; 9];
pub type Vec3 = [f64; 3];

pub const IDENTITY: Mat3 = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];

pub fn dot(a: Vec3, b: Vec3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

pub fn cross(a: Vec3, b: Vec3) -> Vec3 {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

pub fn norm(a: Vec3) -> f64 {
    dot(a, a).sqrt()
}

pub fn sub(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

pub fn normalize(a: Vec3) -> Vec3 {
    let n = norm(a).max(1e-12);
    [a[0] / n, a[1] / n, a[2] / n]
}

/// Column `j` of a row-major matrix.
pub fn column(m: &Mat3, j: usize) -> Vec3 {
    [m[j], m[3 + j], m[6 + j]]
}

/// The matrix whose columns are `x`, `y`, `z`.
pub fn from_columns(x: Vec3, y: Vec3, z: Vec3) -> Mat3 {
    [x[0], y[0], z[0], x[1], y[1], z[1], x[2], y[2], z[2]]
}

pub fn mul_vec(m: &Mat3, v: Vec3) -> Vec3 {
    std::array::from_fn(|i| m[3 * i] * v[0] + m[3 * i + 1] * v[1] + m[3 * i + 2] * v[2])
}

pub fn transpose(m: &Mat3) -> Mat3 {
    [m[0], m[3], m[6], m[1], m[4], m[7], m[2], m[5], m[8]]
}

pub fn mul(a: &Mat3, b: &Mat3) -> Mat3 {
    let mut out = [0.0; 9];
    for i in 0..3 {
        for j in 0..3 {
            out[3 * i + j] = (0..3).map(|k| a[3 * i + k] * b[3 * k + j]).sum();
        }
    }
    out
}

/// The 6-D representation: first column then second column.
pub fn to_rot6d(m: &Mat3) -> [f64; 6] {
    let (a, b) = (column(m, 0), column(m, 1));
    [a[0], a[1], a[2], b[0], b[1], b[2]]
}

/// Gram-Schmidt back to a proper rotation; any non-degenerate 6-vector gives a valid matrix,
/// so noisy network outputs are always usable as targets.
pub fn from_rot6d(r: &[f64; 6]) -> Mat3 {
    let x = normalize([r[0], r[1], r[2]]);
    let b = [r[3], r[4], r[5]];
    let d = dot(x, b);
    let y = normalize([b[0] - d * x[0], b[1] - d * x[1], b[2] - d * x[2]]);
    from_columns(x, y, cross(x, y))
}

/// Rotation vector (axis * angle) of `target * current^T`: the world-frame rotation that takes
/// `current` to `target`. This is the orientation error the IK drives to zero.
pub fn rotation_error(target: &Mat3, current: &Mat3) -> Vec3 {
    let r = mul(target, &transpose(current));
    let cos = ((r[0] + r[4] + r[8] - 1.0) / 2.0).clamp(-1.0, 1.0);
    let angle = cos.acos();
    let axis_scaled = [r[7] - r[5], r[2] - r[6], r[3] - r[1]];
    if angle < 1e-9 {
        return [axis_scaled[0] / 2.0, axis_scaled[1] / 2.0, axis_scaled[2] / 2.0];
    }
    let s = angle.sin();
    if s.abs() < 1e-6 {
        // Near pi: recover the axis from the symmetric part.
        let axis = normalize([
            ((r[0] + 1.0) / 2.0).max(0.0).sqrt(),
            ((r[4] + 1.0) / 2.0).max(0.0).sqrt().copysign(r[1] + r[3]),
            ((r[8] + 1.0) / 2.0).max(0.0).sqrt().copysign(r[2] + r[6]),
        ]);
        return [axis[0] * angle, axis[1] * angle, axis[2] * angle];
    }
    let k = angle / (2.0 * s);
    [axis_scaled[0] * k, axis_scaled[1] * k, axis_scaled[2] * k]
}

/// Angle in radians between two rotations.
pub fn angle_between(a: &Mat3, b: &Mat3) -> f64 {
    norm(rotation_error(a, b))
}

/// Rotation about a unit axis by `angle` (Rodrigues).
pub fn axis_angle(axis: Vec3, angle: f64) -> Mat3 {
    let [x, y, z] = normalize(axis);
    let (s, c) = angle.sin_cos();
    let t = 1.0 - c;
    [
        t * x * x + c,
        t * x * y - s * z,
        t * x * z + s * y,
        t * x * y + s * z,
        t * y * y + c,
        t * y * z - s * x,
        t * x * z - s * y,
        t * y * z + s * x,
        t * z * z + c,
    ]
}

/// MuJoCo quaternion (w, x, y, z) of a rotation matrix.
pub fn to_quat(m: &Mat3) -> [f64; 4] {
    let tr = m[0] + m[4] + m[8];
    let q = if tr > 0.0 {
        let s = (tr + 1.0).sqrt() * 2.0;
        [0.25 * s, (m[7] - m[5]) / s, (m[2] - m[6]) / s, (m[3] - m[1]) / s]
    } else if m[0] > m[4] && m[0] > m[8] {
        let s = (1.0 + m[0] - m[4] - m[8]).sqrt() * 2.0;
        [(m[7] - m[5]) / s, 0.25 * s, (m[1] + m[3]) / s, (m[2] + m[6]) / s]
    } else if m[4] > m[8] {
        let s = (1.0 + m[4] - m[0] - m[8]).sqrt() * 2.0;
        [(m[2] - m[6]) / s, (m[1] + m[3]) / s, 0.25 * s, (m[5] + m[7]) / s]
    } else {
        let s = (1.0 + m[8] - m[0] - m[4]).sqrt() * 2.0;
        [(m[3] - m[1]) / s, (m[2] + m[6]) / s, (m[5] + m[7]) / s, 0.25 * s]
    };
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    [q[0] / n, q[1] / n, q[2] / n, q[3] / n]
}

/// Camera orientation for MJCF `xyaxes`: a camera at `pos` looking at `target`, with image-up as
/// close to `up` as possible. MuJoCo cameras look along their local -z with +y up.
pub fn look_at_xyaxes(pos: Vec3, target: Vec3, up: Vec3) -> [f64; 6] {
    let forward = normalize(sub(target, pos));
    let x = normalize(cross(forward, up));
    let y = cross(x, forward);
    [x[0], x[1], x[2], y[0], y[1], y[2]]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn random_rotation(seed: u64) -> Mat3 {
        let f = |k: u64| ((seed * 7919 + k * 104729) % 1000) as f64 / 1000.0 - 0.5;
        axis_angle([f(1), f(2), f(3) + 0.01], 3.0 * f(4))
    }

    #[test]
    fn rot6d_round_trip_is_exact() {
        for seed in 0..20 {
            let m = random_rotation(seed);
            let back = from_rot6d(&to_rot6d(&m));
            for (a, b) in m.iter().zip(back.iter()) {
                assert!((a - b).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn rotation_error_recovers_axis_angle() {
        let base = random_rotation(3);
        for &angle in &[1e-4, 0.3, 1.5, 3.0] {
            let axis = normalize([0.2, -0.5, 0.8]);
            let target = mul(&axis_angle(axis, angle), &base);
            let err = rotation_error(&target, &base);
            for i in 0..3 {
                assert!((err[i] - axis[i] * angle).abs() < 1e-6, "angle {angle}: {err:?}");
            }
        }
    }

    #[test]
    fn quaternion_matches_axis_angle() {
        let q = to_quat(&axis_angle([0.0, 0.0, 1.0], std::f64::consts::FRAC_PI_2));
        let h = std::f64::consts::FRAC_1_SQRT_2;
        for (a, b) in q.iter().zip([h, 0.0, 0.0, h]) {
            assert!((a - b).abs() < 1e-12);
        }
    }

    #[test]
    fn look_at_points_minus_z_at_target() {
        let pos = [-0.5, 0.2, 1.5];
        let target = [0.1, 0.0, 0.75];
        let xy = look_at_xyaxes(pos, target, [0.0, 0.0, 1.0]);
        let z = cross([xy[0], xy[1], xy[2]], [xy[3], xy[4], xy[5]]);
        let f = normalize(sub(target, pos));
        assert!((dot(z, f) + 1.0).abs() < 1e-12);
    }
}
