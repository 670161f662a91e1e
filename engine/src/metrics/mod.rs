//! Evaluation metrics (SPEC §7), pure CPU.
//!
//! - [`cluster`]: ARI, AMI (exact expected mutual information), NMI, MI, entropy over a
//!   [`Contingency`] table, defined exactly as scikit-learn defines them.
//! - [`segmentation`]: scores of one label image pair: [`label_metrics`] gives ARI-A, FG-ARI,
//!   AMI-A, FG-AMI and Hungarian mIoU in one pass over the pixels.
//! - [`image`]: [`psnr`] and [`ssim`] (11×11 Gaussian window, σ = 1.5).
//! - [`identity`]: GOLD's identification accuracy and the cross-scene class × code confusion
//!   with its purity and NMI.
//! - [`assignment`]: the Hungarian maximum-weight assignment behind mIoU and identity.
//! - [`run`]: the run directory layout (`run.json` per scene) and mean ± std aggregation.
//!
//! Conventions: the AMI averages the entropies arithmetically (scikit-learn's default) unless
//! [`AverageMethod`] says otherwise; scores that are undefined (FG scores without foreground,
//! mIoU without objects) are `None`, never 0. `reference_values.json` holds scikit-learn and
//! scipy values for several hundred labelings (`tools/gen_metric_refs.py`); the tests check
//! every score against it to [`REFERENCE_TOLERANCE`].

pub mod assignment;
pub mod cluster;
pub mod contingency;
pub mod identity;
pub mod image;
pub mod run;
pub mod segmentation;

#[cfg(test)]
mod tests;

pub use assignment::{max_weight_assignment, Assignment};
pub use cluster::{
    adjusted_mutual_info, adjusted_rand_index, entropy, expected_mutual_info, mutual_info,
    normalized_mutual_info, AverageMethod,
};
pub use contingency::{Contingency, Label};
pub use identity::{
    identification_accuracy, IdentificationTally, IdentityConfusion, IdentityScores,
};
pub use image::{psnr, ssim, Sample};
pub use run::{mean_std, MeanStd, SceneRecord};
pub use segmentation::{label_metrics, miou, LabelMetrics, LabelOptions};

/// Agreement required with the scikit-learn / scipy reference values: they are computed in
/// f64 by different summation orders, and their expected mutual information sums exp() of
/// differences of log-gamma values near 1e5 (about 1e-11 relative error per term), so 1e-9
/// leaves two orders of magnitude of margin.
pub const REFERENCE_TOLERANCE: f64 = 1e-9;

/// Errors of the metric functions; each names what was wrong with the input.
#[derive(thiserror::Error, Debug, Clone, PartialEq)]
pub enum MetricsError {
    #[error("{what} differ in length: {left} vs {right} values")]
    LengthMismatch {
        what: &'static str,
        left: usize,
        right: usize,
    },
    #[error("{what} must have {expected}, got {got}")]
    Shape {
        what: &'static str,
        expected: String,
        got: String,
    },
    #[error("{0} is empty")]
    Empty(&'static str),
}

pub type Result<T, E = MetricsError> = std::result::Result<T, E>;

/// Convenience: ARI of two labelings.
pub fn ari<A: Label, B: Label>(truth: &[A], pred: &[B]) -> Result<f64> {
    Ok(adjusted_rand_index(&Contingency::from_labels(truth, pred)?))
}

/// Convenience: AMI of two labelings.
pub fn ami<A: Label, B: Label>(truth: &[A], pred: &[B], average: AverageMethod) -> Result<f64> {
    Ok(adjusted_mutual_info(
        &Contingency::from_labels(truth, pred)?,
        average,
    ))
}

/// Convenience: NMI of two labelings.
pub fn nmi<A: Label, B: Label>(truth: &[A], pred: &[B], average: AverageMethod) -> Result<f64> {
    Ok(normalized_mutual_info(
        &Contingency::from_labels(truth, pred)?,
        average,
    ))
}
