//! Object-centric scores of one predicted label image against its ground truth (SPEC §7):
//! ARI-A / FG-ARI, AMI-A / FG-AMI and Hungarian-matched mIoU.
//!
//! In the ground truth, [`LabelOptions::background`] (0) is the background and every other
//! value one object. In the prediction every distinct value, the background value included,
//! is one segment. The FG scores count only ground-truth foreground pixels (the prediction
//! is not restricted), so an image without foreground has no FG score (`None`), not 0.

use serde::{Deserialize, Serialize};

use super::{
    adjusted_mutual_info, adjusted_rand_index, max_weight_assignment, AverageMethod, Contingency,
    Label, MetricsError, Result,
};

/// Options of [`label_metrics`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LabelOptions {
    /// The ground-truth background value.
    pub background: u32,
    /// The AMI's normalisation (scikit-learn's default, arithmetic, unless stated).
    pub average: AverageMethod,
}

impl Default for LabelOptions {
    fn default() -> Self {
        Self {
            background: 0,
            average: AverageMethod::Arithmetic,
        }
    }
}

/// Scores of one label image pair. `None` where a score is undefined: the FG scores without
/// ground-truth foreground, mIoU without ground-truth objects.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct LabelMetrics {
    pub ari_a: f64,
    pub fg_ari: Option<f64>,
    pub ami_a: f64,
    pub fg_ami: Option<f64>,
    pub miou: Option<f64>,
}

/// ARI, AMI (over all pixels and over the ground-truth foreground) and mIoU of `pred`
/// against `gt`, two label images of the same size (one value per pixel).
pub fn label_metrics<A: Label, B: Label>(
    gt: &[A],
    pred: &[B],
    opts: &LabelOptions,
) -> Result<LabelMetrics> {
    if gt.is_empty() {
        return Err(MetricsError::Empty("label image"));
    }
    let all = Contingency::from_labels(gt, pred)?;
    let bg = opts.background;
    let fg = all.restrict_rows(|l| l != bg);
    let has_fg = fg.n() > 0;
    Ok(LabelMetrics {
        ari_a: adjusted_rand_index(&all),
        fg_ari: has_fg.then(|| adjusted_rand_index(&fg)),
        ami_a: adjusted_mutual_info(&all, opts.average),
        fg_ami: has_fg.then(|| adjusted_mutual_info(&fg, opts.average)),
        miou: miou_from_table(&all, bg),
    })
}

/// Mean IoU of the ground-truth objects (every label but `background`) with the predicted
/// segments they are matched to by a maximum-IoU Hungarian assignment; objects left
/// unmatched count 0. `None` when the ground truth has no object.
pub fn miou<A: Label, B: Label>(gt: &[A], pred: &[B], background: u32) -> Result<Option<f64>> {
    Ok(miou_from_table(
        &Contingency::from_labels(gt, pred)?,
        background,
    ))
}

/// The IoU matrix `[objects, segments]` of a table over all pixels, with the object labels.
pub fn iou_matrix(table: &Contingency, background: u32) -> (Vec<u32>, Vec<f64>) {
    let rows = table.row_sums();
    let cols = table.col_sums();
    let objects: Vec<usize> = (0..rows.len())
        .filter(|&i| table.row_labels()[i] != background)
        .collect();
    let mut row_of = vec![usize::MAX; rows.len()];
    for (k, &i) in objects.iter().enumerate() {
        row_of[i] = k;
    }
    let nc = cols.len();
    let mut iou = vec![0.0; objects.len() * nc];
    for &(i, j, nij) in table.cells() {
        let k = row_of[i as usize];
        if k != usize::MAX {
            let union = rows[i as usize] + cols[j as usize] - nij;
            iou[k * nc + j as usize] = nij as f64 / union as f64;
        }
    }
    let labels = objects.iter().map(|&i| table.row_labels()[i]).collect();
    (labels, iou)
}

pub(crate) fn miou_from_table(table: &Contingency, background: u32) -> Option<f64> {
    let (objects, iou) = iou_matrix(table, background);
    if objects.is_empty() {
        return None;
    }
    let a = max_weight_assignment(&iou, objects.len(), table.col_sums().len());
    Some(a.total / objects.len() as f64)
}
