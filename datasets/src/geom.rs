//! Small f64 geometry helpers for camera conventions (no linear-algebra dependency needed).

/// 3-vector.
pub type V3 = [f64; 3];
/// Row-major 3×3 matrix.
pub type M3 = [[f64; 3]; 3];

pub fn add(a: V3, b: V3) -> V3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
pub fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
pub fn scale(a: V3, s: f64) -> V3 {
    [a[0] * s, a[1] * s, a[2] * s]
}
pub fn dot(a: V3, b: V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
pub fn cross(a: V3, b: V3) -> V3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}
pub fn norm(a: V3) -> f64 {
    dot(a, a).sqrt()
}
pub fn normalize(a: V3) -> V3 {
    let n = norm(a);
    if n > 0.0 {
        scale(a, 1.0 / n)
    } else {
        a
    }
}
pub fn transpose(m: &M3) -> M3 {
    let mut t = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            t[i][j] = m[j][i];
        }
    }
    t
}
pub fn mat_vec(m: &M3, v: V3) -> V3 {
    [dot(m[0], v), dot(m[1], v), dot(m[2], v)]
}

/// Rotation matrix of a unit quaternion (w, x, y, z); the quaternion is normalised first.
pub fn quat_to_mat(q: [f64; 4]) -> M3 {
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    let (w, x, y, z) = (q[0] / n, q[1] / n, q[2] / n, q[3] / n);
    [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - w * z),
            2.0 * (x * z + w * y),
        ],
        [
            2.0 * (x * y + w * z),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - w * x),
        ],
        [
            2.0 * (x * z - w * y),
            2.0 * (y * z + w * x),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ]
}

/// Quaternion (w, x, y, z) of a rotation matrix.
pub fn mat_to_quat(m: &M3) -> [f64; 4] {
    let tr = m[0][0] + m[1][1] + m[2][2];
    let q = if tr > 0.0 {
        let s = (tr + 1.0).sqrt() * 2.0;
        [
            0.25 * s,
            (m[2][1] - m[1][2]) / s,
            (m[0][2] - m[2][0]) / s,
            (m[1][0] - m[0][1]) / s,
        ]
    } else if m[0][0] > m[1][1] && m[0][0] > m[2][2] {
        let s = (1.0 + m[0][0] - m[1][1] - m[2][2]).sqrt() * 2.0;
        [
            (m[2][1] - m[1][2]) / s,
            0.25 * s,
            (m[0][1] + m[1][0]) / s,
            (m[0][2] + m[2][0]) / s,
        ]
    } else if m[1][1] > m[2][2] {
        let s = (1.0 + m[1][1] - m[0][0] - m[2][2]).sqrt() * 2.0;
        [
            (m[0][2] - m[2][0]) / s,
            (m[0][1] + m[1][0]) / s,
            0.25 * s,
            (m[1][2] + m[2][1]) / s,
        ]
    } else {
        let s = (1.0 + m[2][2] - m[0][0] - m[1][1]).sqrt() * 2.0;
        [
            (m[1][0] - m[0][1]) / s,
            (m[0][2] + m[2][0]) / s,
            (m[1][2] + m[2][1]) / s,
            0.25 * s,
        ]
    };
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    [q[0] / n, q[1] / n, q[2] / n, q[3] / n]
}

/// World-to-camera 4×4 (f32, row-major) from rotation R (world → camera) and translation t.
pub fn w2c_from_rt(r: &M3, t: V3) -> [[f32; 4]; 4] {
    let mut m = [[0.0f32; 4]; 4];
    for i in 0..3 {
        for j in 0..3 {
            m[i][j] = r[i][j] as f32;
        }
        m[i][3] = t[i] as f32;
    }
    m[3][3] = 1.0;
    m
}

/// World-to-camera (OpenCV axes) from a camera-to-world rotation and centre given in OpenCV
/// axes.
pub fn w2c_from_c2w_cv(r_c2w: &M3, center: V3) -> [[f32; 4]; 4] {
    let r = transpose(r_c2w);
    let t = scale(mat_vec(&r, center), -1.0);
    w2c_from_rt(&r, t)
}

/// Converts a camera-to-world rotation in OpenGL / Blender camera axes (x right, y up, looking
/// along −z) into OpenCV camera axes (x right, y down, z forward): flip the y and z columns.
pub fn gl_to_cv_c2w(r: &M3) -> M3 {
    let mut o = *r;
    for row in o.iter_mut() {
        row[1] = -row[1];
        row[2] = -row[2];
    }
    o
}

/// Re-orthonormalises a rotation (Gram–Schmidt on rows, third row = cross product), removing
/// the scale that some exporters leave in camera matrices. Returns `None` if degenerate.
pub fn orthonormalize(m: &M3) -> Option<M3> {
    let a = m[0];
    let na = norm(a);
    if na.is_nan() || na <= 1e-12 {
        return None;
    }
    let a = scale(a, 1.0 / na);
    let b = sub(m[1], scale(a, dot(a, m[1])));
    let nb = norm(b);
    if nb.is_nan() || nb <= 1e-12 {
        return None;
    }
    let b = scale(b, 1.0 / nb);
    let c = cross(a, b);
    if dot(c, m[2]) < 0.0 {
        return None;
    }
    Some([a, b, c])
}

/// World-to-camera (OpenCV axes) of a camera at `eye` looking at `target`, with `up` the world
/// direction that appears upward in the image.
pub fn look_at(eye: V3, target: V3, up: V3) -> [[f32; 4]; 4] {
    let z = normalize(sub(target, eye));
    let x = normalize(cross(z, up)); // image right
    let y = cross(z, x); // image down
    let r_c2w = [[x[0], y[0], z[0]], [x[1], y[1], z[1]], [x[2], y[2], z[2]]];
    w2c_from_c2w_cv(&r_c2w, eye)
}
