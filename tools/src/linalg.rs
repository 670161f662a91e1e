//! Small dense linear algebra on the host (f64): what set-up steps need once per run, far
//! from any kernel's hot path.

/// Eigen-decomposition of the symmetric n×n matrix `a` (row-major, destroyed) by cyclic
/// Jacobi rotations. Returns the eigenvalues in decreasing order and the eigenvectors as
/// rows of an n×n matrix in the same order, each signed so its largest-magnitude entry is
/// positive (a deterministic choice, as an eigenvector's sign is arbitrary).
pub fn sym_eigen(a: &mut [f64], n: usize) -> (Vec<f64>, Vec<f64>) {
    assert_eq!(a.len(), n * n, "sym_eigen: a is not n×n");
    // v holds the accumulated rotations, as columns.
    let mut v = vec![0.0f64; n * n];
    for i in 0..n {
        v[i * n + i] = 1.0;
    }
    let scale: f64 = a.iter().map(|x| x * x).sum::<f64>().sqrt().max(1e-300);
    // Cyclic Jacobi converges quadratically; 50 sweeps is far more than any matrix needs.
    for _sweep in 0..50 {
        let off: f64 = (0..n)
            .flat_map(|i| (0..n).filter(move |&j| j != i).map(move |j| (i, j)))
            .map(|(i, j)| a[i * n + j] * a[i * n + j])
            .sum::<f64>()
            .sqrt();
        if off <= 1e-14 * scale {
            break;
        }
        for p in 0..n {
            for q in p + 1..n {
                let apq = a[p * n + q];
                if apq.abs() <= 1e-300 {
                    continue;
                }
                let (app, aqq) = (a[p * n + p], a[q * n + q]);
                let theta = (aqq - app) / (2.0 * apq);
                let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
                let t = if theta == 0.0 { 1.0 } else { t };
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                // A ← Jᵀ A J on rows and columns p, q.
                for k in 0..n {
                    let (akp, akq) = (a[k * n + p], a[k * n + q]);
                    a[k * n + p] = c * akp - s * akq;
                    a[k * n + q] = s * akp + c * akq;
                }
                for k in 0..n {
                    let (apk, aqk) = (a[p * n + k], a[q * n + k]);
                    a[p * n + k] = c * apk - s * aqk;
                    a[q * n + k] = s * apk + c * aqk;
                }
                for k in 0..n {
                    let (vkp, vkq) = (v[k * n + p], v[k * n + q]);
                    v[k * n + p] = c * vkp - s * vkq;
                    v[k * n + q] = s * vkp + c * vkq;
                }
            }
        }
    }
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&i, &j| a[j * n + j].total_cmp(&a[i * n + i]));
    let values = order.iter().map(|&i| a[i * n + i]).collect();
    let mut vectors = Vec::with_capacity(n * n);
    for &i in &order {
        let col: Vec<f64> = (0..n).map(|k| v[k * n + i]).collect();
        let big = col
            .iter()
            .fold(0.0f64, |m, &x| if x.abs() > m.abs() { x } else { m });
        let sign = if big < 0.0 { -1.0 } else { 1.0 };
        vectors.extend(col.iter().map(|x| x * sign));
    }
    (values, vectors)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Jacobi's result is exact to rounding: the products below are a few dozen
    /// roundings of O(1) numbers.
    const EIGEN_TOL: f64 = 1e-10;

    fn lcg(seed: &mut u64) -> f64 {
        *seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((*seed >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
    }

    #[test]
    fn reconstructs_random_symmetric_matrices() {
        let mut seed = 5;
        for n in [0usize, 1, 2, 3, 17, 40] {
            let mut a = vec![0.0; n * n];
            for i in 0..n {
                for j in i..n {
                    let x = lcg(&mut seed);
                    a[i * n + j] = x;
                    a[j * n + i] = x;
                }
            }
            let orig = a.clone();
            let (vals, vecs) = sym_eigen(&mut a, n);
            assert!(vals.windows(2).all(|w| w[0] >= w[1]), "n {n}: not sorted");
            // A v_i = λ_i v_i and the rows are orthonormal.
            for i in 0..n {
                let vi = &vecs[i * n..(i + 1) * n];
                for r in 0..n {
                    let av: f64 = (0..n).map(|k| orig[r * n + k] * vi[k]).sum();
                    assert!((av - vals[i] * vi[r]).abs() < EIGEN_TOL, "n {n} i {i}");
                }
                for j in 0..n {
                    let d: f64 = (0..n).map(|k| vi[k] * vecs[j * n + k]).sum();
                    let want = if i == j { 1.0 } else { 0.0 };
                    assert!((d - want).abs() < EIGEN_TOL, "n {n}: rows {i}, {j}");
                }
            }
        }
    }

    #[test]
    fn diagonal_and_repeated_eigenvalues() {
        let mut a = vec![2.0, 0.0, 0.0, 0.0, 5.0, 0.0, 0.0, 0.0, 2.0];
        let (vals, vecs) = sym_eigen(&mut a, 3);
        assert_eq!(vals, vec![5.0, 2.0, 2.0]);
        assert_eq!(&vecs[..3], &[0.0, 1.0, 0.0]);
    }
}
