//! The scene container: one file per scene, little-endian, memory-mapped by readers.
//!
//! Layout (FORMAT.md has the full description):
//!
//! ```text
//! [0, 4096)            header page: 64-byte header, zero padding
//! [4096·k, …)          sections, each starting on a 4096-byte boundary, zero padding between
//! [4096·m, end)        manifest (UTF-8 JSON); the file ends where the manifest ends
//! ```
//!
//! The header gives the manifest's offset, length and CRC-32 and carries its own CRC-32. The
//! manifest lists every section with its dtype, shape, offset, length and CRC-32.

mod inspect;
mod read;
mod validate;
mod write;

pub use inspect::{inspect, Inspection};
pub use read::{
    FeaturesRef, MaskRef, PointsRef, ReadOptions, SceneFile, SectionInfo, SupervisionRef,
};
pub use write::{encode_scene, update_scene, write_scene};

use serde::{Deserialize, Serialize};

/// First eight bytes of every container.
pub const MAGIC: [u8; 8] = *b"SAGOSCN\0";
/// The newest container version this crate reads and writes. Version 2 is version 1 plus the
/// optional `features` manifest field and section; writers emit version 2 only for scenes with
/// features and [`MIN_VERSION`] otherwise, so files without features stay version 1.
pub const VERSION: u32 = 2;
/// The oldest container version this crate reads (and the one it writes for scenes without
/// features).
pub const MIN_VERSION: u32 = 1;
/// The first version that may hold the `features` field and section.
pub const FEATURES_VERSION: u32 = 2;
/// Bytes of the fixed header (the rest of the first page is zero).
pub const HEADER_LEN: usize = 64;
/// Alignment of every section and of the manifest.
pub const ALIGN: u64 = 4096;
/// Number of f32 values per camera record: fx, fy, cx, cy, then the 4×4 world-to-camera matrix
/// row-major.
pub const CAMERA_F32S: usize = 20;

/// Largest image side accepted.
pub const MAX_SIDE: u32 = 16384;
/// Largest number of views in one scene.
pub const MAX_VIEWS: u32 = 65536;
/// Largest number of initial points.
pub const MAX_POINTS: u64 = 1 << 28;
/// Largest number of supervision masks per view (K).
pub const MAX_SUP_K: u32 = 64;
/// Largest number of codebook entries (C).
pub const MAX_SUP_C: u32 = 65536;
/// Largest codebook width (D).
pub const MAX_SUP_D: u32 = 4096;
/// Largest side of a feature grid (grid_h, grid_w).
pub const MAX_FEATURE_GRID: u32 = 1024;
/// Largest number of feature channels.
pub const MAX_FEATURE_CHANNELS: u32 = 4096;
/// Longest backbone id of cached features, in bytes.
pub const MAX_BACKBONE_ID: usize = 256;
/// Largest manifest, in bytes.
pub const MAX_MANIFEST: u64 = 16 << 20;

/// Tolerance on ‖R Rᵀ − I‖ (largest entry) and on |det R − 1| for world-to-camera rotations.
/// f32 rotations produced from f64 ones by COLMAP / instant-ngp are orthonormal to ~1e-7;
/// 1e-3 also accepts poses that went through a text round trip with 6 digits.
pub const ROTATION_TOLERANCE: f32 = 1e-3;

/// Class id stored for an instance whose object class is unknown (e.g. imported data without
/// class labels).
pub const UNKNOWN_CLASS: u32 = u32::MAX;

/// A pinhole camera with world-to-camera extrinsics in OpenCV axes (x right, y down,
/// z forward). Pixel (column j, row i) has its centre at (j + 0.5, i + 0.5) in the image
/// coordinates of `cx`, `cy`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Camera {
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
    /// Row-major 4×4 world-to-camera matrix; the last row is (0, 0, 0, 1).
    pub world_to_camera: [[f32; 4]; 4],
}

impl Camera {
    /// The record as stored in the `cameras` section.
    pub fn to_record(&self) -> [f32; CAMERA_F32S] {
        let mut r = [0.0; CAMERA_F32S];
        r[0] = self.fx;
        r[1] = self.fy;
        r[2] = self.cx;
        r[3] = self.cy;
        for i in 0..4 {
            for j in 0..4 {
                r[4 + 4 * i + j] = self.world_to_camera[i][j];
            }
        }
        r
    }

    /// Inverse of [`Camera::to_record`].
    pub fn from_record(r: &[f32]) -> Camera {
        let mut m = [[0.0; 4]; 4];
        for (i, row) in m.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v = r[4 + 4 * i + j];
            }
        }
        Camera {
            fx: r[0],
            fy: r[1],
            cx: r[2],
            cy: r[3],
            world_to_camera: m,
        }
    }

    /// Camera centre in world coordinates (−Rᵀ t).
    pub fn center(&self) -> [f32; 3] {
        let m = &self.world_to_camera;
        let mut c = [0.0; 3];
        for (k, ck) in c.iter_mut().enumerate() {
            *ck = -(m[0][k] * m[0][3] + m[1][k] * m[1][3] + m[2][k] * m[2][3]);
        }
        c
    }
}

/// Ground-truth instance masks, one value per pixel (0 = background, i = instance i − 1).
#[derive(Clone, Debug, PartialEq)]
pub enum Masks {
    U8(Vec<u8>),
    U16(Vec<u16>),
}

impl Masks {
    pub fn len(&self) -> usize {
        match self {
            Masks::U8(v) => v.len(),
            Masks::U16(v) => v.len(),
        }
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    pub fn get(&self, i: usize) -> u16 {
        match self {
            Masks::U8(v) => v[i] as u16,
            Masks::U16(v) => v[i],
        }
    }
}

/// Initial points (SfM points, or points sampled on synthetic surfaces).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Points {
    pub xyz: Vec<[f32; 3]>,
    pub rgb: Vec<[u8; 3]>,
}

/// Supervision produced by an object-centric model (GOLD): per view K masks, identity logits
/// γ (K×C) and the global codebook (C×D).
#[derive(Clone, Debug, PartialEq)]
pub struct Supervision {
    pub k: u32,
    pub c: u32,
    pub d: u32,
    /// Which model / checkpoint produced it.
    pub producer: String,
    /// [V, K, H, W] soft masks, value / 255.
    pub masks: Vec<u8>,
    /// [V, K, C] identity logits γ.
    pub logits: Vec<f32>,
    /// [C, D] global codebook.
    pub codebook: Vec<f32>,
}

/// Frozen backbone features of every view, cached so that GOLD training and labelling never
/// recompute them.
#[derive(Clone, Debug, PartialEq)]
pub struct Features {
    /// Which backbone, layer, input size and weights produced them (an id string; a writer
    /// given the same id skips the scene).
    pub backbone: String,
    pub grid_h: u32,
    pub grid_w: u32,
    pub channels: u32,
    /// [V, grid_h, grid_w, channels] IEEE f16 bits.
    pub data: Vec<u16>,
}

/// One scene held in memory (what writers take; [`SceneFile::to_scene`] gives it back).
#[derive(Clone, Debug, PartialEq)]
pub struct Scene {
    pub name: String,
    pub width: u32,
    pub height: u32,
    /// One camera per view.
    pub cameras: Vec<Camera>,
    /// [V, H, W, 3] RGB8, row-major, top row first.
    pub images: Vec<u8>,
    /// [V, H, W] instance masks.
    pub masks: Option<Masks>,
    /// Object class of each instance (mask value i + 1 ↔ entry i); [`UNKNOWN_CLASS`] if unknown.
    /// Required when `masks` is present.
    pub instance_classes: Vec<u32>,
    /// Optional human-readable name per instance (e.g. Kubric asset ids).
    pub instance_names: Vec<String>,
    /// Number of object classes of the dataset the class ids index into, when known.
    pub num_classes: Option<u32>,
    /// [V, H, W] z-depth along the camera axis, 0 where unknown.
    pub depth: Option<Vec<f32>>,
    pub points: Option<Points>,
    pub supervision: Option<Supervision>,
    /// Cached backbone features (needs container version 2).
    pub features: Option<Features>,
}

impl Scene {
    /// An empty scene of the given size, to be filled in.
    pub fn new(name: impl Into<String>, width: u32, height: u32) -> Scene {
        Scene {
            name: name.into(),
            width,
            height,
            cameras: Vec::new(),
            images: Vec::new(),
            masks: None,
            instance_classes: Vec::new(),
            instance_names: Vec::new(),
            num_classes: None,
            depth: None,
            points: None,
            supervision: None,
            features: None,
        }
    }

    pub fn num_views(&self) -> usize {
        self.cameras.len()
    }

    /// Pixels per view.
    pub fn pixels(&self) -> usize {
        self.width as usize * self.height as usize
    }

    /// The RGB8 bytes of view `v`.
    pub fn image(&self, v: usize) -> &[u8] {
        let n = self.pixels() * 3;
        &self.images[v * n..(v + 1) * n]
    }
}

/// Element types of sections.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Dtype {
    U8,
    U16,
    U32,
    F32,
    /// IEEE 754 half precision, stored as its 16 bits.
    F16,
}

impl Dtype {
    pub fn size(self) -> u64 {
        match self {
            Dtype::U8 => 1,
            Dtype::U16 | Dtype::F16 => 2,
            Dtype::U32 | Dtype::F32 => 4,
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            Dtype::U8 => "u8",
            Dtype::U16 => "u16",
            Dtype::U32 => "u32",
            Dtype::F32 => "f32",
            Dtype::F16 => "f16",
        }
    }
}

/// Section names (all of version 1, plus `features` of version 2), in the order writers emit
/// them.
pub mod section {
    pub const CAMERAS: &str = "cameras";
    pub const IMAGES: &str = "images";
    pub const MASKS: &str = "masks";
    pub const INSTANCE_CLASSES: &str = "instance_classes";
    pub const DEPTH: &str = "depth";
    pub const POINTS_XYZ: &str = "points_xyz";
    pub const POINTS_RGB: &str = "points_rgb";
    pub const SUP_MASKS: &str = "sup_masks";
    pub const SUP_LOGITS: &str = "sup_logits";
    pub const SUP_CODEBOOK: &str = "sup_codebook";
    pub const FEATURES: &str = "features";
    pub const ALL: [&str; 11] = [
        CAMERAS,
        IMAGES,
        MASKS,
        INSTANCE_CLASSES,
        DEPTH,
        POINTS_XYZ,
        POINTS_RGB,
        SUP_MASKS,
        SUP_LOGITS,
        SUP_CODEBOOK,
        FEATURES,
    ];
}

/// The manifest, stored as JSON.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct Manifest {
    pub scene: SceneMeta,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub supervision: Option<SupervisionMeta>,
    /// Version 2 and later.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub features: Option<FeaturesMeta>,
    pub sections: Vec<SectionEntry>,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct SceneMeta {
    pub name: String,
    pub views: u32,
    pub width: u32,
    pub height: u32,
    #[serde(default)]
    pub instances: u32,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub instance_names: Vec<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub num_classes: Option<u32>,
    #[serde(default)]
    pub points: u64,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct SupervisionMeta {
    pub k: u32,
    pub c: u32,
    pub d: u32,
    pub producer: String,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct FeaturesMeta {
    pub backbone: String,
    /// [grid_h, grid_w].
    pub grid: [u32; 2],
    pub channels: u32,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct SectionEntry {
    pub name: String,
    pub dtype: Dtype,
    pub shape: Vec<u64>,
    pub offset: u64,
    pub length: u64,
    pub crc32: u32,
}

/// Rounds `x` up to the next multiple of [`ALIGN`].
pub(crate) fn align_up(x: u64) -> u64 {
    x.div_ceil(ALIGN) * ALIGN
}

/// The fixed header at offset 0.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Header {
    pub version: u32,
    pub manifest_offset: u64,
    pub manifest_len: u64,
    pub manifest_crc32: u32,
}

impl Header {
    /// Bytes 0..8 magic, 8..12 version, 12..16 header length (64), 16..24 manifest offset,
    /// 24..32 manifest length, 32..36 manifest CRC-32, 36..60 zero, 60..64 CRC-32 of bytes 0..60.
    pub fn encode(&self) -> [u8; HEADER_LEN] {
        let mut b = [0u8; HEADER_LEN];
        b[0..8].copy_from_slice(&MAGIC);
        b[8..12].copy_from_slice(&self.version.to_le_bytes());
        b[12..16].copy_from_slice(&(HEADER_LEN as u32).to_le_bytes());
        b[16..24].copy_from_slice(&self.manifest_offset.to_le_bytes());
        b[24..32].copy_from_slice(&self.manifest_len.to_le_bytes());
        b[32..36].copy_from_slice(&self.manifest_crc32.to_le_bytes());
        let crc = crc32fast::hash(&b[0..60]);
        b[60..64].copy_from_slice(&crc.to_le_bytes());
        b
    }
}

#[cfg(not(target_endian = "little"))]
compile_error!(
    "sago-datasets maps little-endian containers in place and needs a little-endian target"
);
