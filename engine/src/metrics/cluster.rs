//! Clustering agreement scores, defined exactly as scikit-learn (1.9) defines them:
//! `adjusted_rand_score`, `mutual_info_score`, `adjusted_mutual_info_score`,
//! `normalized_mutual_info_score` and the label entropy, including their special cases.
//!
//! The expected mutual information of the AMI uses the hypergeometric model (Vinh et al. 2010).
//! Where scikit-learn evaluates every term as `exp` of a sum of nine log-gamma values, this
//! walks each hypergeometric distribution outwards from its mode with the ratio of neighbouring
//! terms, normalises it by its own sum (so it sums to one up to rounding) and stops where the
//! terms fall below [`EMI_TAIL`] of the mode's; that is exact to rounding and needs no
//! log-gamma at all, and it visits only the few hundred terms that matter instead of all
//! min(a_i, b_j) of them.

use super::Contingency;

/// How AMI and NMI normalise the mutual information by the two entropies.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum AverageMethod {
    /// (H(U) + H(V)) / 2, scikit-learn's default since 0.22.
    #[default]
    Arithmetic,
    /// max(H(U), H(V)), what scikit-learn ≤ 0.21 used for the AMI.
    Max,
    /// min(H(U), H(V)).
    Min,
    /// sqrt(H(U) H(V)).
    Geometric,
}

impl AverageMethod {
    pub fn name(self) -> &'static str {
        match self {
            AverageMethod::Arithmetic => "arithmetic",
            AverageMethod::Max => "max",
            AverageMethod::Min => "min",
            AverageMethod::Geometric => "geometric",
        }
    }

    /// The average of two entropies under this method.
    pub fn average(self, u: f64, v: f64) -> f64 {
        match self {
            AverageMethod::Arithmetic => (u + v) / 2.0,
            AverageMethod::Max => u.max(v),
            AverageMethod::Min => u.min(v),
            AverageMethod::Geometric => (u * v).sqrt(),
        }
    }
}

impl std::str::FromStr for AverageMethod {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "arithmetic" => Ok(Self::Arithmetic),
            "max" => Ok(Self::Max),
            "min" => Ok(Self::Min),
            "geometric" => Ok(Self::Geometric),
            _ => Err(format!(
                "unknown average method {s:?}: expected arithmetic, max, min or geometric"
            )),
        }
    }
}

/// Hypergeometric terms below this fraction of the mode's are dropped from the expected
/// mutual information: their sum is below 1e-19 of the pair's total, far below the 1e-9 to
/// which the reference values are checked.
pub const EMI_TAIL: f64 = 1e-21;

/// Adjusted Rand index (pair counting over ordered pairs, exact 128-bit integer arithmetic).
/// Identical partitions, including no samples or one cluster on both sides, give 1.
pub fn adjusted_rand_index(c: &Contingency) -> f64 {
    let n = c.n() as i128;
    let rows = c.row_sums();
    let cols = c.col_sums();
    let mut sum_sq: i128 = 0;
    let mut by_col: i128 = 0;
    let mut by_row: i128 = 0;
    for &(i, j, nij) in c.cells() {
        let nij = nij as i128;
        sum_sq += nij * nij;
        by_col += nij * cols[j as usize] as i128;
        by_row += nij * rows[i as usize] as i128;
    }
    let tp = sum_sq - n;
    let fp = by_col - sum_sq;
    let fn_ = by_row - sum_sq;
    let tn = n * n - fp - fn_ - sum_sq;
    if fn_ == 0 && fp == 0 {
        return 1.0;
    }
    let num = tp * tn - fn_ * fp;
    let den = (tp + fn_) * (fn_ + tn) + (tp + fp) * (fp + tn);
    2.0 * (num as f64) / (den as f64)
}

/// Entropy (natural log) of a labeling given its cluster sizes; no samples give 1 and one
/// cluster 0, as in scikit-learn.
pub fn entropy(sizes: &[u64]) -> f64 {
    let total: u64 = sizes.iter().sum();
    if total == 0 {
        return 1.0;
    }
    let sizes: Vec<f64> = sizes
        .iter()
        .filter(|&&s| s > 0)
        .map(|&s| s as f64)
        .collect();
    if sizes.len() == 1 {
        return 0.0;
    }
    let total = total as f64;
    let ln_total = total.ln();
    -sizes
        .iter()
        .map(|&p| (p / total) * (p.ln() - ln_total))
        .sum::<f64>()
}

/// Mutual information (natural log) between the two labelings of the table.
pub fn mutual_info(c: &Contingency) -> f64 {
    if c.row_sums().len() <= 1 || c.col_sums().len() <= 1 {
        return 0.0;
    }
    let n = c.n() as f64;
    let ln_n = n.ln();
    let (rows, cols) = (c.row_sums(), c.col_sums());
    let mut mi = 0.0;
    for &(i, j, nij) in c.cells() {
        let p = nij as f64 / n;
        let outer = rows[i as usize] as f64 * cols[j as usize] as f64;
        let term = p * ((nij as f64).ln() - ln_n) + p * (-outer.ln() + ln_n + ln_n);
        if term.abs() >= f64::EPSILON {
            mi += term;
        }
    }
    mi.max(0.0)
}

/// Expected mutual information of two random labelings with the table's cluster sizes.
pub fn expected_mutual_info(c: &Contingency) -> f64 {
    let (rows, cols) = (c.row_sums(), c.col_sums());
    if rows.len() <= 1 || cols.len() <= 1 {
        return 0.0;
    }
    let n = c.n();
    let ln_n = (n as f64).ln();
    let mut emi = 0.0;
    for &a in rows {
        for &b in cols {
            emi += emi_pair(a, b, n, ln_n);
        }
    }
    emi
}

/// Σ_k (k/N) ln(N k / (a b)) P(k), P the hypergeometric distribution of the overlap of a
/// class of size a and a cluster of size b among N samples, for k ≥ 1.
fn emi_pair(a: u64, b: u64, n: u64, ln_n: f64) -> f64 {
    let lo = (a + b).saturating_sub(n).max(1);
    let hi = a.min(b);
    if lo > hi {
        return 0.0;
    }
    // Start at the mode of the hypergeometric distribution, which may be k = 0: the
    // normaliser runs over the full support (from max(0, a + b - n)), the weighted sum, like
    // scikit-learn's, from k = 1.
    let floor = (a + b).saturating_sub(n);
    let mode = ((a + 1) as u128 * (b + 1) as u128 / (n + 2) as u128) as u64;
    let start = mode.clamp(floor, hi);
    let ln_ab = (a as f64).ln() + (b as f64).ln();
    let nf = n as f64;
    let weight = |k: u64| (k as f64 / nf) * (ln_n + (k as f64).ln() - ln_ab);
    // Unnormalised terms q(k) = P(k) / P(start).
    let mut total_q = 1.0;
    let mut sum = if start >= 1 { weight(start) } else { 0.0 };
    // Upwards: P(k+1) / P(k) = (a-k)(b-k) / ((k+1)(n-a-b+k+1)).
    let mut q = 1.0;
    let mut k = start;
    while k < hi {
        q *= ((a - k) as f64 * (b - k) as f64) / ((k + 1) as f64 * ((n + k + 1) - a - b) as f64);
        k += 1;
        total_q += q;
        sum += weight(k) * q;
        if q < EMI_TAIL {
            break;
        }
    }
    // Downwards: P(k-1) / P(k) = k (n-a-b+k) / ((a-k+1)(b-k+1)).
    let mut q = 1.0;
    let mut k = start;
    while k > floor {
        q *= (k as f64 * ((n + k) - a - b) as f64) / ((a - k + 1) as f64 * (b - k + 1) as f64);
        k -= 1;
        total_q += q;
        if k >= 1 {
            sum += weight(k) * q;
        }
        if q < EMI_TAIL {
            break;
        }
    }
    sum / total_q
}

/// Adjusted mutual information. Both labelings with one cluster (or none) give 1; exactly one
/// of them with one cluster gives 0; the denominator is kept at least machine epsilon away
/// from 0 with its sign, as in scikit-learn.
pub fn adjusted_mutual_info(c: &Contingency, average: AverageMethod) -> f64 {
    let (r, k) = (c.row_sums().len(), c.col_sums().len());
    if (r == 1 && k == 1) || (r == 0 && k == 0) {
        return 1.0;
    }
    if r == 1 || k == 1 {
        return 0.0;
    }
    let mi = mutual_info(c);
    let emi = expected_mutual_info(c);
    let normalizer = average.average(entropy(c.row_sums()), entropy(c.col_sums()));
    let mut den = normalizer - emi;
    den = if den < 0.0 {
        den.min(-f64::EPSILON)
    } else {
        den.max(f64::EPSILON)
    };
    (mi - emi) / den
}

/// Normalised mutual information. Both labelings with one cluster (or none) give 1; zero
/// mutual information otherwise gives 0.
pub fn normalized_mutual_info(c: &Contingency, average: AverageMethod) -> f64 {
    let (r, k) = (c.row_sums().len(), c.col_sums().len());
    if (r == 1 && k == 1) || (r == 0 && k == 0) {
        return 1.0;
    }
    let mi = mutual_info(c);
    if mi == 0.0 {
        return 0.0;
    }
    mi / average.average(entropy(c.row_sums()), entropy(c.col_sums()))
}
