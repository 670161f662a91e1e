//! Scene containers, dataset directories, importers and the synthetic dataset generator.
//!
//! - [`container`]: the `.sago` scene file (SPEC §6.1, `FORMAT.md`): [`write_scene`],
//!   [`SceneFile`] (memory-mapped, validated, zero-copy slices).
//! - [`dataset`]: `DATASET/{train,test}/*.sago` + `dataset.json`.
//! - [`synth`]: the synthetic multi-object generator behind `sago-gen`.
//! - [`stream`]: [`stream::SceneStream`], scenes mapped and prepared one ahead of use.
//! - [`import`]: NeRF / instant-ngp, COLMAP, Kubric and OCTScenes importers behind `sago-import`.
//! - [`image_io`], [`geom`], [`rng`]: helpers (decoding, resampling, undistortion, camera
//!   conventions, a seedable generator).

// Index loops over pixels and channels read more clearly than iterator chains here.
#![allow(clippy::needless_range_loop)]

pub mod container;
pub mod dataset;
pub mod error;
pub mod geom;
pub mod image_io;
pub mod import;
pub mod npz;
pub mod rng;
pub mod stream;
pub mod synth;

pub use container::{
    update_scene, write_scene, Camera, Features, FeaturesRef, MaskRef, Masks, Points, PointsRef,
    ReadOptions, Scene, SceneFile, SectionInfo, Supervision, SupervisionRef,
};
pub use dataset::{Dataset, DatasetMeta, Split};
pub use error::{Error, Result};
