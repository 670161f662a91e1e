//! Object identity across views and scenes.
//!
//! - [`IdentificationTally`]: GOLD's identification accuracy (SPEC §5). Per view, the ground-truth
//!   objects are matched to predicted slots by a maximum-IoU Hungarian assignment; each matched
//!   object votes (its class, its slot's code) into a class × code confusion; at the end classes
//!   are matched to codes by a second Hungarian assignment over that confusion, and the accuracy
//!   is the matched votes over all ground-truth objects (objects without a slot count as wrong).
//! - [`IdentityConfusion`]: cross-scene identity (SPEC §7). Pixel counts of ground-truth object
//!   class × predicted code over every scene and view, with its purity, inverse purity, NMI and
//!   the class → code matching used to colour figures.

use std::collections::BTreeMap;

use super::{
    max_weight_assignment, normalized_mutual_info, segmentation::iou_matrix, AverageMethod,
    Contingency, Label, Result,
};

/// Identification accuracy of a class × code count matrix `[classes, codes]`: the largest sum
/// of counts under a one-to-one matching of classes to codes, over all counts. `None` when
/// the matrix is all zeros.
pub fn identification_accuracy(counts: &[u64], classes: usize, codes: usize) -> Option<f64> {
    let total: u64 = counts.iter().sum();
    if total == 0 {
        return None;
    }
    let w: Vec<f64> = counts.iter().map(|&c| c as f64).collect();
    Some(max_weight_assignment(&w, classes, codes).total / total as f64)
}

/// A sparse count matrix keyed by (row label, column label).
#[derive(Clone, Debug, Default, PartialEq)]
struct Counts(BTreeMap<(u32, u32), u64>);

impl Counts {
    fn add(&mut self, r: u32, c: u32, n: u64) {
        if n > 0 {
            *self.0.entry((r, c)).or_default() += n;
        }
    }

    /// Dense `[rows, cols]` matrix with the sorted row and column labels.
    fn dense(&self) -> (Vec<u32>, Vec<u32>, Vec<u64>) {
        let mut rows: Vec<u32> = self.0.keys().map(|k| k.0).collect();
        rows.dedup();
        let mut cols: Vec<u32> = self.0.keys().map(|k| k.1).collect();
        cols.sort_unstable();
        cols.dedup();
        let mut m = vec![0u64; rows.len() * cols.len()];
        for (&(r, c), &n) in &self.0 {
            let i = rows.binary_search(&r).unwrap_or(0);
            let j = cols.binary_search(&c).unwrap_or(0);
            m[i * cols.len() + j] = n;
        }
        (rows, cols, m)
    }
}

/// Accumulates GOLD's identification accuracy over views.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct IdentificationTally {
    votes: Counts,
    objects: u64,
}

impl IdentificationTally {
    pub fn new() -> Self {
        Self::default()
    }

    /// One view: `gt` instance ids (`background` excluded), `slots` the predicted slot of every
    /// pixel; `class_of` gives an instance's class and `code_of` a slot's code. Instances
    /// without a class are skipped; matched slots without a code count as wrong.
    pub fn add_view<A: Label, B: Label>(
        &mut self,
        gt: &[A],
        slots: &[B],
        background: u32,
        class_of: impl Fn(u32) -> Option<u32>,
        code_of: impl Fn(u32) -> Option<u32>,
    ) -> Result<()> {
        let table = Contingency::from_labels(gt, slots)?;
        let (objects, iou) = iou_matrix(&table, background);
        let nc = table.col_sums().len();
        let a = max_weight_assignment(&iou, objects.len(), nc);
        for (k, &obj) in objects.iter().enumerate() {
            let Some(class) = class_of(obj) else { continue };
            self.objects += 1;
            if let Some(j) = a.row_to_col[k] {
                if iou[k * nc + j] > 0.0 {
                    if let Some(code) = code_of(table.col_labels()[j]) {
                        self.votes.add(class, code, 1);
                    }
                }
            }
        }
        Ok(())
    }

    /// Ground-truth objects seen.
    pub fn objects(&self) -> u64 {
        self.objects
    }

    /// The class × code vote matrix: (classes, codes, counts `[classes, codes]`).
    pub fn confusion(&self) -> (Vec<u32>, Vec<u32>, Vec<u64>) {
        self.votes.dense()
    }

    /// Matched votes over all ground-truth objects; `None` before any object was seen.
    pub fn accuracy(&self) -> Option<f64> {
        if self.objects == 0 {
            return None;
        }
        let (r, c, m) = self.votes.dense();
        let w: Vec<f64> = m.iter().map(|&x| x as f64).collect();
        Some(max_weight_assignment(&w, r.len(), c.len()).total / self.objects as f64)
    }
}

/// Pixel counts of ground-truth object class × predicted code over many views and scenes.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct IdentityConfusion {
    counts: Counts,
}

/// Summary scores of an [`IdentityConfusion`].
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct IdentityScores {
    /// Pixels counted.
    pub pixels: u64,
    /// Σ over codes of the largest class count, over all pixels: how pure each code is.
    pub purity: f64,
    /// Σ over classes of the largest code count, over all pixels: how concentrated each class is.
    pub inverse_purity: f64,
    /// NMI (scikit-learn's, arithmetic mean) between class and code.
    pub nmi: f64,
    /// Pixels on the class ↔ code matching of largest total, over all pixels.
    pub matched_accuracy: f64,
}

impl IdentityConfusion {
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds `n` pixels of ground-truth class `class` predicted as `code`.
    pub fn add(&mut self, class: u32, code: u32, n: u64) {
        self.counts.add(class, code, n);
    }

    /// Adds one view: `class_of_pixel` gives each pixel's ground-truth class (`None` for the
    /// background or unknown objects, which are not counted) and `codes` its predicted code.
    pub fn add_view<B: Label>(
        &mut self,
        class_of_pixel: impl Iterator<Item = Option<u32>>,
        codes: &[B],
    ) {
        let mut local: BTreeMap<(u32, u32), u64> = BTreeMap::new();
        for (class, code) in class_of_pixel.zip(codes) {
            if let Some(class) = class {
                *local.entry((class, code.value())).or_default() += 1;
            }
        }
        for ((r, c), n) in local {
            self.counts.add(r, c, n);
        }
    }

    /// (classes, codes, counts `[classes, codes]`), labels ascending.
    pub fn matrix(&self) -> (Vec<u32>, Vec<u32>, Vec<u64>) {
        self.counts.dense()
    }

    /// The class → code matching of largest total pixel count (one code per class at most).
    pub fn class_to_code(&self) -> BTreeMap<u32, u32> {
        let (r, c, m) = self.counts.dense();
        let w: Vec<f64> = m.iter().map(|&x| x as f64).collect();
        let a = max_weight_assignment(&w, r.len(), c.len());
        a.row_to_col
            .iter()
            .enumerate()
            .filter_map(|(i, j)| j.filter(|&j| m[i * c.len() + j] > 0).map(|j| (r[i], c[j])))
            .collect()
    }

    /// Purity, inverse purity, NMI and matched accuracy; `None` when nothing was counted.
    pub fn scores(&self) -> Option<IdentityScores> {
        let (r, c, m) = self.counts.dense();
        let total: u64 = m.iter().sum();
        if total == 0 {
            return None;
        }
        let (nr, nc) = (r.len(), c.len());
        let purity: u64 = (0..nc)
            .map(|j| (0..nr).map(|i| m[i * nc + j]).max().unwrap_or(0))
            .sum();
        let inverse: u64 = (0..nr)
            .map(|i| m[i * nc..(i + 1) * nc].iter().copied().max().unwrap_or(0))
            .sum();
        let table = Contingency::from_counts(nr, nc, &m).ok()?;
        Some(IdentityScores {
            pixels: total,
            purity: purity as f64 / total as f64,
            inverse_purity: inverse as f64 / total as f64,
            nmi: normalized_mutual_info(&table, AverageMethod::Arithmetic),
            matched_accuracy: identification_accuracy(&m, nr, nc).unwrap_or(0.0),
        })
    }
}
