//! Scene containers, dataset directories, importers and the synthetic dataset generator.
//!
//! - [`container`]: the `.sago` scene file (SPEC §6.1, `FORMAT.md`): [`write_scene`],
//!   [`SceneFile`] (memory-mapped, zero-copy slices).

pub mod container;
pub mod error;
pub mod geom;
pub mod image_io;

pub use container::{
    write_scene, Camera, MaskRef, Masks, Points, PointsRef, ReadOptions, Scene, SceneFile,
    SectionInfo, Supervision, SupervisionRef,
};
pub use error::{Error, Result};
