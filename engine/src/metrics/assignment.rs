//! Maximum-weight assignment on a rectangular matrix (the job of scipy's
//! `linear_sum_assignment(W, maximize=True)`): the Hungarian method with row and column
//! potentials and shortest augmenting paths, O(r² c) for r ≤ c (the matrix is transposed
//! otherwise). Weights are f64, so IoUs need no scaling to integers.

/// The result of [`max_weight_assignment`].
#[derive(Clone, Debug, PartialEq)]
pub struct Assignment {
    /// For each row, the column assigned to it (every row gets one when rows ≤ columns).
    pub row_to_col: Vec<Option<usize>>,
    /// Sum of the weights of the assigned cells.
    pub total: f64,
}

/// Assigns each row to a distinct column (or each column to a distinct row, whichever side
/// is smaller) so that the sum of the chosen weights `w[row * cols + col]` is largest.
/// Non-finite weights are treated as 0.
pub fn max_weight_assignment(weights: &[f64], rows: usize, cols: usize) -> Assignment {
    assert_eq!(
        weights.len(),
        rows * cols,
        "assignment weights must have rows * cols = {} values, got {}",
        rows * cols,
        weights.len()
    );
    let w = |r: usize, c: usize| {
        let v = weights[r * cols + c];
        if v.is_finite() {
            v
        } else {
            0.0
        }
    };
    if rows == 0 || cols == 0 {
        return Assignment {
            row_to_col: vec![None; rows],
            total: 0.0,
        };
    }
    let transposed = rows > cols;
    let (n, m) = if transposed {
        (cols, rows)
    } else {
        (rows, cols)
    };
    // cost[i][j] (1-based in the algorithm below) = -weight, to minimise.
    let cost = |i: usize, j: usize| {
        if transposed {
            -w(j, i)
        } else {
            -w(i, j)
        }
    };
    let inf = f64::INFINITY;
    let mut u = vec![0.0; n + 1];
    let mut v = vec![0.0; m + 1];
    // p[j]: the row (1-based) matched to column j; p[0] is the row being inserted.
    let mut p = vec![0usize; m + 1];
    let mut way = vec![0usize; m + 1];
    for i in 1..=n {
        p[0] = i;
        let mut j0 = 0usize;
        let mut minv = vec![inf; m + 1];
        let mut used = vec![false; m + 1];
        loop {
            used[j0] = true;
            let i0 = p[j0];
            let mut delta = inf;
            let mut j1 = 0usize;
            for j in 1..=m {
                if !used[j] {
                    let cur = cost(i0 - 1, j - 1) - u[i0] - v[j];
                    if cur < minv[j] {
                        minv[j] = cur;
                        way[j] = j0;
                    }
                    if minv[j] < delta {
                        delta = minv[j];
                        j1 = j;
                    }
                }
            }
            for j in 0..=m {
                if used[j] {
                    u[p[j]] += delta;
                    v[j] -= delta;
                } else {
                    minv[j] -= delta;
                }
            }
            j0 = j1;
            if p[j0] == 0 {
                break;
            }
        }
        loop {
            let j1 = way[j0];
            p[j0] = p[j1];
            j0 = j1;
            if j0 == 0 {
                break;
            }
        }
    }
    let mut row_to_col = vec![None; rows];
    let mut total = 0.0;
    for (j, &pj) in p.iter().enumerate().skip(1) {
        if pj != 0 {
            let (r, c) = if transposed {
                (j - 1, pj - 1)
            } else {
                (pj - 1, j - 1)
            };
            row_to_col[r] = Some(c);
            total += w(r, c);
        }
    }
    Assignment { row_to_col, total }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// Best total by trying every injection of the smaller side into the larger.
    fn brute_force(w: &[f64], rows: usize, cols: usize) -> f64 {
        fn rec(
            w: &[f64],
            rows: usize,
            cols: usize,
            r: usize,
            used: &mut Vec<bool>,
            transposed: bool,
        ) -> f64 {
            let (n, m) = if transposed {
                (cols, rows)
            } else {
                (rows, cols)
            };
            if r == n {
                return 0.0;
            }
            let mut best = f64::NEG_INFINITY;
            for c in 0..m {
                if !used[c] {
                    used[c] = true;
                    let x = if transposed {
                        w[c * cols + r]
                    } else {
                        w[r * cols + c]
                    };
                    best = best.max(x + rec(w, rows, cols, r + 1, used, transposed));
                    used[c] = false;
                }
            }
            best
        }
        let transposed = rows > cols;
        let m = rows.max(cols);
        rec(w, rows, cols, 0, &mut vec![false; m], transposed)
    }

    #[test]
    fn matches_brute_force_on_small_matrices() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(7);
        for trial in 0..400 {
            let rows = rng.gen_range(1..=6);
            let cols = rng.gen_range(1..=6);
            let w: Vec<f64> = (0..rows * cols)
                .map(|_| {
                    if trial % 3 == 0 {
                        rng.gen_range(0..3) as f64
                    } else {
                        rng.gen_range(-1.0..1.0)
                    }
                })
                .collect();
            let a = max_weight_assignment(&w, rows, cols);
            let best = brute_force(&w, rows, cols);
            assert!(
                (a.total - best).abs() < 1e-12,
                "{rows}x{cols}: {} vs {best}",
                a.total
            );
            // The assignment is injective, covers the smaller side, and sums to `total`.
            let chosen: Vec<usize> = a.row_to_col.iter().flatten().copied().collect();
            assert_eq!(chosen.len(), rows.min(cols));
            let mut seen = chosen.clone();
            seen.sort_unstable();
            seen.dedup();
            assert_eq!(seen.len(), chosen.len());
            let sum: f64 = a
                .row_to_col
                .iter()
                .enumerate()
                .filter_map(|(r, c)| c.map(|c| w[r * cols + c]))
                .sum();
            assert!((sum - a.total).abs() < 1e-12);
        }
    }

    #[test]
    fn empty_and_degenerate() {
        assert_eq!(max_weight_assignment(&[], 0, 3).total, 0.0);
        assert_eq!(
            max_weight_assignment(&[], 2, 0).row_to_col,
            vec![None, None]
        );
        let a = max_weight_assignment(&[5.0], 1, 1);
        assert_eq!(a.row_to_col, vec![Some(0)]);
        assert_eq!(a.total, 5.0);
        let a = max_weight_assignment(&[1.0, f64::NAN, 0.5, 2.0], 2, 2);
        assert_eq!(a.total, 3.0);
    }
}
