//! The contingency table of two labelings: counts n_ij of samples with label i in the first
//! (ground truth) and label j in the second (prediction), with exact 64-bit integer counts.
//!
//! Rows and columns are the labels that occur, in ascending order (as `np.unique` orders them);
//! labels that never occur have no row or column, so a table built from explicit counts drops
//! empty rows and columns first.

use std::collections::HashMap;

use super::{MetricsError, Result};

/// A value usable as a label: an unsigned integer of at most 32 bits.
pub trait Label: Copy {
    fn value(self) -> u32;
}

impl Label for u8 {
    fn value(self) -> u32 {
        self as u32
    }
}

impl Label for u16 {
    fn value(self) -> u32 {
        self as u32
    }
}

impl Label for u32 {
    fn value(self) -> u32 {
        self
    }
}

/// Labels up to this value are mapped to dense indices with a lookup table; larger ones by
/// binary search in the sorted distinct values.
const TABLE_LIMIT: u32 = 1 << 20;
/// Tables with at most this many cells are counted in a dense array; larger ones in a hash map
/// (e.g. thousands of singleton clusters on both sides).
const DENSE_LIMIT: usize = 1 << 22;

/// Maps label values to dense indices 0..len in ascending order of value.
enum Index {
    Table(Vec<u32>),
    Sorted(Vec<u32>),
}

impl Index {
    fn build(values: impl Iterator<Item = u32> + Clone) -> (Index, Vec<u32>) {
        let max = values.clone().max().unwrap_or(0);
        if max < TABLE_LIMIT {
            let mut table = vec![u32::MAX; max as usize + 1];
            for v in values {
                table[v as usize] = 0;
            }
            let mut labels = Vec::new();
            for (v, slot) in table.iter_mut().enumerate() {
                if *slot == 0 {
                    *slot = labels.len() as u32;
                    labels.push(v as u32);
                }
            }
            (Index::Table(table), labels)
        } else {
            let mut labels: Vec<u32> = values.collect();
            labels.sort_unstable();
            labels.dedup();
            (Index::Sorted(labels.clone()), labels)
        }
    }

    #[inline]
    fn get(&self, v: u32) -> usize {
        match self {
            Index::Table(t) => t[v as usize] as usize,
            Index::Sorted(s) => s.binary_search(&v).unwrap_or(0),
        }
    }
}

/// Contingency table between a ground-truth labeling (rows) and a predicted one (columns).
#[derive(Clone, Debug, PartialEq)]
pub struct Contingency {
    row_labels: Vec<u32>,
    col_labels: Vec<u32>,
    row_sums: Vec<u64>,
    col_sums: Vec<u64>,
    /// Non-zero cells (row, column, count), sorted by row then column.
    cells: Vec<(u32, u32, u64)>,
    n: u64,
}

impl Contingency {
    /// Counts every sample. `truth` and `pred` must have the same length.
    pub fn from_labels<A: Label, B: Label>(truth: &[A], pred: &[B]) -> Result<Self> {
        Self::from_labels_where(truth, pred, |_| true)
    }

    /// Counts the samples whose ground-truth label passes `keep` (e.g. the foreground).
    pub fn from_labels_where<A: Label, B: Label>(
        truth: &[A],
        pred: &[B],
        keep: impl Fn(u32) -> bool + Copy,
    ) -> Result<Self> {
        if truth.len() != pred.len() {
            return Err(MetricsError::LengthMismatch {
                what: "labelings",
                left: truth.len(),
                right: pred.len(),
            });
        }
        let kept = || {
            truth
                .iter()
                .zip(pred)
                .map(|(a, b)| (a.value(), b.value()))
                .filter(move |(a, _)| keep(*a))
        };
        let (ri, row_labels) = Index::build(kept().map(|(a, _)| a));
        let (ci, col_labels) = Index::build(kept().map(|(_, b)| b));
        let (rows, cols) = (row_labels.len(), col_labels.len());
        let mut cells = Vec::new();
        if rows * cols <= DENSE_LIMIT {
            let mut dense = vec![0u64; rows * cols];
            for (a, b) in kept() {
                dense[ri.get(a) * cols + ci.get(b)] += 1;
            }
            for (k, &c) in dense.iter().enumerate() {
                if c > 0 {
                    cells.push(((k / cols) as u32, (k % cols) as u32, c));
                }
            }
        } else {
            let mut map: HashMap<(u32, u32), u64> = HashMap::new();
            for (a, b) in kept() {
                *map.entry((ri.get(a) as u32, ci.get(b) as u32)).or_default() += 1;
            }
            cells = map.into_iter().map(|((i, j), c)| (i, j, c)).collect();
            cells.sort_unstable();
        }
        Ok(Self::from_cells(row_labels, col_labels, cells))
    }

    /// A table from a dense row-major count matrix `[rows, cols]`; empty rows and columns are
    /// dropped, the remaining ones keep their indices as labels.
    pub fn from_counts(rows: usize, cols: usize, counts: &[u64]) -> Result<Self> {
        if counts.len() != rows * cols {
            return Err(MetricsError::LengthMismatch {
                what: "count matrix (rows * cols vs values)",
                left: rows * cols,
                right: counts.len(),
            });
        }
        let mut row_used = vec![false; rows];
        let mut col_used = vec![false; cols];
        for (k, &c) in counts.iter().enumerate() {
            if c > 0 {
                row_used[k / cols] = true;
                col_used[k % cols] = true;
            }
        }
        let dense = |used: &[bool]| {
            let mut map = vec![u32::MAX; used.len()];
            let mut labels = Vec::new();
            for (i, &u) in used.iter().enumerate() {
                if u {
                    map[i] = labels.len() as u32;
                    labels.push(i as u32);
                }
            }
            (map, labels)
        };
        let (rmap, row_labels) = dense(&row_used);
        let (cmap, col_labels) = dense(&col_used);
        let cells = counts
            .iter()
            .enumerate()
            .filter(|(_, &c)| c > 0)
            .map(|(k, &c)| (rmap[k / cols], cmap[k % cols], c))
            .collect();
        Ok(Self::from_cells(row_labels, col_labels, cells))
    }

    fn from_cells(row_labels: Vec<u32>, col_labels: Vec<u32>, cells: Vec<(u32, u32, u64)>) -> Self {
        let mut row_sums = vec![0u64; row_labels.len()];
        let mut col_sums = vec![0u64; col_labels.len()];
        for &(i, j, c) in &cells {
            row_sums[i as usize] += c;
            col_sums[j as usize] += c;
        }
        let n = row_sums.iter().sum();
        Self {
            row_labels,
            col_labels,
            row_sums,
            col_sums,
            cells,
            n,
        }
    }

    /// The same table without the rows whose label fails `keep`; columns left empty are dropped.
    /// Restricting the ground truth to its foreground this way equals counting only the
    /// foreground samples.
    pub fn restrict_rows(&self, keep: impl Fn(u32) -> bool) -> Self {
        let row_keep: Vec<bool> = self.row_labels.iter().map(|&l| keep(l)).collect();
        let mut col_used = vec![false; self.col_labels.len()];
        for &(i, j, _) in &self.cells {
            if row_keep[i as usize] {
                col_used[j as usize] = true;
            }
        }
        let remap = |used: &[bool], labels: &[u32]| {
            let mut map = vec![u32::MAX; used.len()];
            let mut out = Vec::new();
            for (k, &u) in used.iter().enumerate() {
                if u {
                    map[k] = out.len() as u32;
                    out.push(labels[k]);
                }
            }
            (map, out)
        };
        let (rmap, row_labels) = remap(&row_keep, &self.row_labels);
        let (cmap, col_labels) = remap(&col_used, &self.col_labels);
        let cells = self
            .cells
            .iter()
            .filter(|(i, _, _)| row_keep[*i as usize])
            .map(|&(i, j, c)| (rmap[i as usize], cmap[j as usize], c))
            .collect();
        Self::from_cells(row_labels, col_labels, cells)
    }

    /// Number of samples counted.
    pub fn n(&self) -> u64 {
        self.n
    }

    /// Ground-truth labels (one per row), ascending.
    pub fn row_labels(&self) -> &[u32] {
        &self.row_labels
    }

    /// Predicted labels (one per column), ascending.
    pub fn col_labels(&self) -> &[u32] {
        &self.col_labels
    }

    /// a_i: samples per ground-truth label.
    pub fn row_sums(&self) -> &[u64] {
        &self.row_sums
    }

    /// b_j: samples per predicted label.
    pub fn col_sums(&self) -> &[u64] {
        &self.col_sums
    }

    /// Non-zero cells (row, column, count), sorted by row then column.
    pub fn cells(&self) -> &[(u32, u32, u64)] {
        &self.cells
    }

    /// The table as a dense row-major matrix `[rows, cols]`.
    pub fn dense(&self) -> Vec<u64> {
        let cols = self.col_labels.len();
        let mut out = vec![0u64; self.row_labels.len() * cols];
        for &(i, j, c) in &self.cells {
            out[i as usize * cols + j as usize] = c;
        }
        out
    }
}
