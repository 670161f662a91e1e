//! The run directory that `sago-fit` writes and `sago-eval run` reads, and the mean ± std
//! aggregate of per-scene scores.
//!
//! # Run directory layout
//!
//! ```text
//! RUN_DIR/                      a batch: one sub-directory per scene
//!   SCENE/run.json              required: a SceneRecord (below)
//!   SCENE/labels/VIEW.gt.png    optional: ground-truth instance mask of view VIEW
//!                               (8- or 16-bit grey, 0 = background, v > 0 = instance v)
//!   SCENE/labels/VIEW.pred.png  optional: predicted ID map of the same view
//!                               (0 = background, i.e. accumulated opacity < 0.5;
//!                               c + 1 = identity code c)
//!   SCENE/images/VIEW.gt.png    optional: ground-truth RGB(A) view (8-bit)
//!   SCENE/images/VIEW.render.png  optional: the fitted scene's render of that view
//! ```
//!
//! RUN_DIR may also be a single scene directory (it then holds `run.json` itself).
//!
//! `run.json` (every field but `scene` may be missing or `null`):
//!
//! ```json
//! {"scene": "scene_0001", "supervision": "gold", "iterations": 30000,
//!  "num_gaussians": 412345, "seconds": 612.5,
//!  "psnr": 31.2, "ssim": 0.95, "fg_ari": 0.91, "ari_a": 0.88,
//!  "fg_ami": 0.87, "ami_a": 0.85, "miou": 0.79, "fps": null,
//!  "instance_classes": {"1": 4, "2": 0}}
//! ```
//!
//! `instance_classes` maps a ground-truth instance value of this scene to its object class
//! (0-based, shared by the dataset); cross-scene identity needs it. When a scene has label
//! pairs, `sago-eval run` recomputes FG-ARI, ARI-A, FG-AMI, AMI-A and mIoU from them (mean
//! over the views that define each score) and uses those instead of the recorded ones; with
//! image pairs it does the same for PSNR (mean of per-view PSNRs) and SSIM.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

/// Name of the per-scene record inside a scene directory.
pub const RUN_FILE: &str = "run.json";
/// Sub-directory of a scene directory with the per-view label images.
pub const LABELS_DIR: &str = "labels";
/// Suffix of ground-truth files: instance masks in [`LABELS_DIR`], views in [`IMAGES_DIR`].
pub const GT_SUFFIX: &str = ".gt.png";
/// Suffix of a predicted ID map in [`LABELS_DIR`].
pub const PRED_SUFFIX: &str = ".pred.png";
/// Sub-directory of a scene directory with ground-truth views ([`GT_SUFFIX`]) and renders.
pub const IMAGES_DIR: &str = "images";
/// Suffix of a render in [`IMAGES_DIR`].
pub const RENDER_SUFFIX: &str = ".render.png";

/// One scene's `run.json`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct SceneRecord {
    pub scene: String,
    #[serde(default)]
    pub supervision: Option<String>,
    #[serde(default)]
    pub iterations: Option<u64>,
    #[serde(default)]
    pub num_gaussians: Option<u64>,
    #[serde(default)]
    pub seconds: Option<f64>,
    #[serde(default)]
    pub psnr: Option<f64>,
    #[serde(default)]
    pub ssim: Option<f64>,
    #[serde(default)]
    pub fg_ari: Option<f64>,
    #[serde(default)]
    pub ari_a: Option<f64>,
    #[serde(default)]
    pub fg_ami: Option<f64>,
    #[serde(default)]
    pub ami_a: Option<f64>,
    #[serde(default)]
    pub miou: Option<f64>,
    /// Frames per second of RGB + features + IDs, measured on the device by whoever wrote the
    /// record, or by `sago-eval run --measure-fps`.
    #[serde(default)]
    pub fps: Option<f64>,
    /// Ground-truth instance value (as a decimal string) → object class.
    #[serde(default)]
    pub instance_classes: Option<BTreeMap<String, u32>>,
}

impl SceneRecord {
    /// The class of a ground-truth instance value, if the record maps it.
    pub fn class_of(&self, instance: u32) -> Option<u32> {
        self.instance_classes
            .as_ref()?
            .get(&instance.to_string())
            .copied()
    }
}

/// Mean and population standard deviation (numpy's default, ddof = 0) of the defined values.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct MeanStd {
    pub mean: f64,
    pub std: f64,
    /// Number of values that were defined (not `None`, finite).
    pub count: usize,
}

/// Mean ± std over the values that are `Some` and finite; `None` when there are none.
pub fn mean_std(values: impl IntoIterator<Item = Option<f64>>) -> Option<MeanStd> {
    let v: Vec<f64> = values
        .into_iter()
        .flatten()
        .filter(|x| x.is_finite())
        .collect();
    if v.is_empty() {
        return None;
    }
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    let var = v.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / n;
    Some(MeanStd {
        mean,
        std: var.sqrt(),
        count: v.len(),
    })
}
