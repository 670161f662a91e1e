//! Camera-convention helpers.

use sago_datasets::geom::*;

#[test]
fn quaternion_round_trip_and_look_at() {
    for q in [
        [1.0, 0.0, 0.0, 0.0],
        [0.5, 0.5, 0.5, 0.5],
        [0.1, -0.7, 0.2, 0.67],
        [0.0, 0.0, 1.0, 0.0],
    ] {
        let n = (q.iter().map(|x: &f64| x * x).sum::<f64>()).sqrt();
        let q = q.map(|x| x / n);
        let back = mat_to_quat(&quat_to_mat(q));
        let same = (0..4).all(|i| (back[i] - q[i]).abs() < 1e-9)
            || (0..4).all(|i| (back[i] + q[i]).abs() < 1e-9);
        assert!(same, "{q:?} → {back:?}");
    }
    // A camera at (0, -3, 0) looking at the origin with +z up: the origin is 3 ahead,
    // world +x is image right, world +z is image up (−y in OpenCV).
    let m = look_at([0.0, -3.0, 0.0], [0.0; 3], [0.0, 0.0, 1.0]);
    let apply = |p: [f32; 3]| -> Vec<f32> {
        (0..3)
            .map(|i| m[i][0] * p[0] + m[i][1] * p[1] + m[i][2] * p[2] + m[i][3])
            .collect()
    };
    assert_eq!(apply([0.0, 0.0, 0.0]), [0.0, 0.0, 3.0]);
    assert_eq!(apply([1.0, 0.0, 1.0]), [1.0, -1.0, 3.0]);
    // OpenGL camera-to-world with identity rotation looks along −z.
    let r = gl_to_cv_c2w(&[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]);
    let w2c = w2c_from_c2w_cv(&r, [0.0, 0.0, 2.0]);
    assert_eq!((w2c[2][2], w2c[2][3]), (-1.0, 2.0));
    assert!(orthonormalize(&[[2.0, 0.0, 0.0], [0.0, 3.0, 0.0], [0.0, 0.0, 1.0]]).is_some());
    assert!(orthonormalize(&[[0.0; 3]; 3]).is_none());
}
