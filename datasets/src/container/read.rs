//! Reading containers: map the file, validate header, manifest and sections, hand out zero-copy
//! slices. Every malformed input becomes an [`Error`]; nothing here panics on bad bytes.

use std::fs::File;
use std::path::{Path, PathBuf};

use super::validate::{byte_len, check_camera, check_classes, check_finite, check_mask_values};
use super::validate::{check_finite_f16, check_meta, expected};
use super::{section, Camera, Dtype, Features, Manifest, Masks, Points, Scene, Supervision};
use super::{ALIGN, CAMERA_F32S, FEATURES_VERSION, HEADER_LEN, MAGIC, MAX_MANIFEST};
use super::{MIN_VERSION, VERSION};
use crate::error::{Error, Result};

/// How much [`SceneFile::open_with`] checks.
#[derive(Clone, Copy, Debug)]
pub struct ReadOptions {
    /// Verify every section's CRC-32, that padding is zero, and the contents (finite values,
    /// mask values within the instance count, class ids within the class count). Structure,
    /// header, manifest and cameras are always checked. Default: true.
    pub verify: bool,
}

impl Default for ReadOptions {
    fn default() -> Self {
        ReadOptions { verify: true }
    }
}

/// One section as listed in the manifest.
#[derive(Clone, Debug, PartialEq)]
pub struct SectionInfo {
    pub name: String,
    pub dtype: Dtype,
    pub shape: Vec<u64>,
    pub offset: u64,
    pub length: u64,
    pub crc32: u32,
}

enum Backing {
    Map(memmap2::Mmap),
    /// Owned bytes, kept in u64 words so that f32 / u16 / u32 sections are aligned.
    Owned(Vec<u64>, usize),
}

impl Backing {
    fn bytes(&self) -> &[u8] {
        match self {
            Backing::Map(m) => m,
            Backing::Owned(words, len) => &bytemuck::cast_slice(words)[..*len],
        }
    }
}

/// A validated scene container, mapped in memory.
pub struct SceneFile {
    path: PathBuf,
    data: Backing,
    version: u32,
    manifest: Manifest,
    sections: Vec<SectionInfo>,
    /// Index into `sections` per name of [`section::ALL`].
    by_name: [Option<usize>; section::ALL.len()],
}

impl std::fmt::Debug for SceneFile {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SceneFile")
            .field("path", &self.path)
            .field("name", &self.name())
            .field("views", &self.num_views())
            .field("width", &self.width())
            .field("height", &self.height())
            .field("sections", &self.sections.len())
            .finish()
    }
}

/// A view's instance mask, borrowed from the file.
#[derive(Clone, Copy, Debug)]
pub enum MaskRef<'a> {
    U8(&'a [u8]),
    U16(&'a [u16]),
}

impl MaskRef<'_> {
    pub fn len(&self) -> usize {
        match self {
            MaskRef::U8(d) => d.len(),
            MaskRef::U16(d) => d.len(),
        }
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// The instance value of pixel `i` (0 = background); panics if `i` is out of range.
    pub fn get(&self, i: usize) -> u16 {
        match self {
            MaskRef::U8(d) => d[i] as u16,
            MaskRef::U16(d) => d[i],
        }
    }
    /// The raw bytes (for uploads).
    pub fn bytes(&self) -> &[u8] {
        match self {
            MaskRef::U8(d) => d,
            MaskRef::U16(d) => bytemuck::cast_slice(d),
        }
    }
}

/// Initial points borrowed from the file.
#[derive(Clone, Copy, Debug)]
pub struct PointsRef<'a> {
    pub xyz: &'a [[f32; 3]],
    pub rgb: &'a [[u8; 3]],
}

/// Supervision borrowed from the file.
#[derive(Clone, Copy, Debug)]
pub struct SupervisionRef<'a> {
    pub k: u32,
    pub c: u32,
    pub d: u32,
    pub producer: &'a str,
    /// [V, K, H, W], value / 255.
    pub masks: &'a [u8],
    /// [V, K, C].
    pub logits: &'a [f32],
    /// [C, D].
    pub codebook: &'a [f32],
}

/// Cached backbone features borrowed from the file.
#[derive(Clone, Copy, Debug)]
pub struct FeaturesRef<'a> {
    pub backbone: &'a str,
    pub grid_h: u32,
    pub grid_w: u32,
    pub channels: u32,
    /// [V, grid_h, grid_w, channels] IEEE f16 bits.
    pub data: &'a [u16],
}

fn idx(name: &str) -> Option<usize> {
    section::ALL.iter().position(|&n| n == name)
}

impl SceneFile {
    /// Maps and fully validates the container at `path`.
    pub fn open(path: impl AsRef<Path>) -> Result<SceneFile> {
        Self::open_with(path, ReadOptions::default())
    }

    /// Maps the container at `path` and validates it as `opts` says.
    pub fn open_with(path: impl AsRef<Path>, opts: ReadOptions) -> Result<SceneFile> {
        let path = path.as_ref();
        let file = File::open(path).map_err(|e| Error::io(path, "open", e))?;
        let len = file
            .metadata()
            .map_err(|e| Error::io(path, "stat", e))?
            .len();
        if len < HEADER_LEN as u64 {
            // Report what the few bytes there are say before calling it truncated.
            // Read at most the header's worth (a special file may report length 0 and never end).
            let mut bytes = Vec::new();
            std::io::Read::read_to_end(
                &mut std::io::Read::take(&file, HEADER_LEN as u64),
                &mut bytes,
            )
            .map_err(|e| Error::io(path, "read", e))?;
            check_magic(path, &bytes)?;
            return Err(truncated(path, "header", 0, HEADER_LEN as u64, len));
        }
        // SAFETY: the map is read-only; the format requires that files are not modified while
        // mapped (writers replace files by rename, which leaves existing maps intact).
        let map = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| Error::io(path, "mmap", e))?;
        Self::from_backing(path, Backing::Map(map), opts)
    }

    /// Validates a container held in memory; `label` names it in errors.
    pub fn from_bytes(
        label: impl AsRef<Path>,
        bytes: &[u8],
        opts: ReadOptions,
    ) -> Result<SceneFile> {
        let mut words = vec![0u64; bytes.len().div_ceil(8)];
        bytemuck::cast_slice_mut::<u64, u8>(&mut words)[..bytes.len()].copy_from_slice(bytes);
        Self::from_backing(label.as_ref(), Backing::Owned(words, bytes.len()), opts)
    }

    fn from_backing(path: &Path, data: Backing, opts: ReadOptions) -> Result<SceneFile> {
        let (version, manifest, sections) = parse(path, data.bytes())?;
        let mut by_name = [None; section::ALL.len()];
        for (i, s) in sections.iter().enumerate() {
            if let Some(k) = idx(&s.name) {
                by_name[k] = Some(i);
            }
        }
        let f = SceneFile {
            path: path.to_path_buf(),
            data,
            version,
            manifest,
            sections,
            by_name,
        };
        for v in 0..f.num_views() {
            check_camera(path, v, &f.camera(v))?;
        }
        if opts.verify {
            if let Some(e) = f.check_all().into_iter().next() {
                return Err(e);
            }
        }
        Ok(f)
    }

    /// Runs every check that [`ReadOptions::verify`] enables and returns all problems found
    /// (empty when the file is sound): checksums of every section, zero padding, contents.
    pub fn check_all(&self) -> Vec<Error> {
        let mut errors = Vec::new();
        let bytes = self.data.bytes();
        let path = &self.path;
        for s in &self.sections {
            let data = &bytes[s.offset as usize..(s.offset + s.length) as usize];
            let computed = crc32fast::hash(data);
            if computed != s.crc32 {
                errors.push(Error::Checksum {
                    path: path.clone(),
                    section: s.name.clone(),
                    stored: s.crc32,
                    computed,
                });
            }
        }
        // Every byte outside the header, sections and manifest must be zero.
        let mut covered: Vec<(u64, u64, &str)> = self
            .sections
            .iter()
            .map(|s| (s.offset, s.offset + s.length, s.name.as_str()))
            .collect();
        covered.push((0, HEADER_LEN as u64, "header"));
        covered.sort_unstable();
        let manifest_start = manifest_offset(bytes);
        let mut pos = 0u64;
        let mut after = "header";
        for (start, end, name) in
            covered
                .iter()
                .copied()
                .chain([(manifest_start, manifest_start, "manifest")])
        {
            if start > pos {
                if let Some(k) = bytes[pos as usize..start as usize]
                    .iter()
                    .position(|&b| b != 0)
                {
                    errors.push(Error::invalid(
                        path,
                        format!("padding after {after}"),
                        format!("byte {}", pos + k as u64),
                        "0",
                        bytes[pos as usize + k],
                    ));
                }
            }
            pos = pos.max(end);
            after = name;
        }
        if errors.is_empty() {
            if let Err(e) = self.check_contents() {
                errors.push(e);
            }
        }
        errors
    }

    fn check_contents(&self) -> Result<()> {
        let path = &self.path;
        let px = self.width() as usize * self.height() as usize;
        match self.masks_all() {
            Some(MaskRef::U8(d)) => check_mask_values(path, d, px, self.num_instances())?,
            Some(MaskRef::U16(d)) => check_mask_values(path, d, px, self.num_instances())?,
            None => {}
        }
        if let Some(c) = self.instance_classes() {
            check_classes(path, c, self.num_classes())?;
        }
        if let Some(d) = self.depth_all() {
            check_finite(path, section::DEPTH, d, true)?;
        }
        if let Some(p) = self.points() {
            check_finite(
                path,
                section::POINTS_XYZ,
                bytemuck::cast_slice(p.xyz),
                false,
            )?;
        }
        if let Some(s) = self.supervision() {
            check_finite(path, section::SUP_LOGITS, s.logits, false)?;
            check_finite(path, section::SUP_CODEBOOK, s.codebook, false)?;
        }
        if let Some(x) = self.features() {
            let per_view = x.grid_h as usize * x.grid_w as usize * x.channels as usize;
            check_finite_f16(path, section::FEATURES, x.data, per_view)?;
        }
        Ok(())
    }

    fn raw(&self, name: &str) -> Option<&[u8]> {
        let i = self.by_name[idx(name)?]?;
        let s = &self.sections[i];
        Some(&self.data.bytes()[s.offset as usize..(s.offset + s.length) as usize])
    }

    /// Asks the kernel to read the whole mapped file ahead (no-op for in-memory scenes).
    pub fn prefetch(&self) {
        #[cfg(unix)]
        if let Backing::Map(m) = &self.data {
            let _ = m.advise(memmap2::Advice::WillNeed);
        }
    }

    /// The file this scene was read from.
    pub fn path(&self) -> &Path {
        &self.path
    }
    /// The container version in the header ([`MIN_VERSION`]..=[`VERSION`]).
    pub fn version(&self) -> u32 {
        self.version
    }
    pub fn name(&self) -> &str {
        &self.manifest.scene.name
    }
    pub fn num_views(&self) -> usize {
        self.manifest.scene.views as usize
    }
    pub fn width(&self) -> u32 {
        self.manifest.scene.width
    }
    pub fn height(&self) -> u32 {
        self.manifest.scene.height
    }
    pub fn num_instances(&self) -> u32 {
        self.manifest.scene.instances
    }
    pub fn num_classes(&self) -> Option<u32> {
        self.manifest.scene.num_classes
    }
    pub fn instance_names(&self) -> &[String] {
        &self.manifest.scene.instance_names
    }
    /// The sections in manifest order.
    pub fn sections(&self) -> &[SectionInfo] {
        &self.sections
    }
    /// Total file size in bytes.
    pub fn file_len(&self) -> u64 {
        self.data.bytes().len() as u64
    }

    /// Camera of view `v` (panics if `v >= num_views()`).
    pub fn camera(&self, v: usize) -> Camera {
        let all = self.cameras_raw();
        Camera::from_record(&all[v * CAMERA_F32S..(v + 1) * CAMERA_F32S])
    }
    pub fn cameras(&self) -> Vec<Camera> {
        (0..self.num_views()).map(|v| self.camera(v)).collect()
    }
    /// The `cameras` section as stored: [V, 20] f32.
    pub fn cameras_raw(&self) -> &[f32] {
        self.raw(section::CAMERAS).map_or(&[], bytemuck::cast_slice)
    }
    /// All images, [V, H, W, 3] RGB8.
    pub fn images(&self) -> &[u8] {
        self.raw(section::IMAGES).unwrap_or(&[])
    }
    /// RGB8 bytes of view `v`, [H, W, 3] (panics if `v >= num_views()`).
    pub fn image(&self, v: usize) -> &[u8] {
        let n = self.width() as usize * self.height() as usize * 3;
        &self.images()[v * n..(v + 1) * n]
    }
    pub fn masks_all(&self) -> Option<MaskRef<'_>> {
        let i = self.by_name[idx(section::MASKS)?]?;
        let raw = self.raw(section::MASKS)?;
        Some(match self.sections[i].dtype {
            Dtype::U16 => MaskRef::U16(bytemuck::cast_slice(raw)),
            _ => MaskRef::U8(raw),
        })
    }
    /// Instance mask of view `v`.
    pub fn mask(&self, v: usize) -> Option<MaskRef<'_>> {
        let n = self.width() as usize * self.height() as usize;
        Some(match self.masks_all()? {
            MaskRef::U8(d) => MaskRef::U8(&d[v * n..(v + 1) * n]),
            MaskRef::U16(d) => MaskRef::U16(&d[v * n..(v + 1) * n]),
        })
    }
    pub fn instance_classes(&self) -> Option<&[u32]> {
        self.raw(section::INSTANCE_CLASSES)
            .map(bytemuck::cast_slice)
    }
    pub fn depth_all(&self) -> Option<&[f32]> {
        self.raw(section::DEPTH).map(bytemuck::cast_slice)
    }
    /// Depth of view `v`, [H, W], 0 where unknown.
    pub fn depth(&self, v: usize) -> Option<&[f32]> {
        let n = self.width() as usize * self.height() as usize;
        self.depth_all().map(|d| &d[v * n..(v + 1) * n])
    }
    pub fn points(&self) -> Option<PointsRef<'_>> {
        Some(PointsRef {
            xyz: bytemuck::cast_slice(self.raw(section::POINTS_XYZ)?),
            rgb: bytemuck::cast_slice(self.raw(section::POINTS_RGB)?),
        })
    }
    pub fn supervision(&self) -> Option<SupervisionRef<'_>> {
        let m = self.manifest.supervision.as_ref()?;
        Some(SupervisionRef {
            k: m.k,
            c: m.c,
            d: m.d,
            producer: &m.producer,
            masks: self.raw(section::SUP_MASKS)?,
            logits: bytemuck::cast_slice(self.raw(section::SUP_LOGITS)?),
            codebook: bytemuck::cast_slice(self.raw(section::SUP_CODEBOOK)?),
        })
    }

    /// Supervision of view `v`: its K masks [K, H, W] (value / 255) and logits [K, C]
    /// (panics if `v >= num_views()`).
    pub fn supervision_view(&self, v: usize) -> Option<(&[u8], &[f32])> {
        let s = self.supervision()?;
        let m = s.k as usize * self.width() as usize * self.height() as usize;
        let l = s.k as usize * s.c as usize;
        Some((&s.masks[v * m..(v + 1) * m], &s.logits[v * l..(v + 1) * l]))
    }

    /// Cached backbone features, when the file has them (version 2).
    pub fn features(&self) -> Option<FeaturesRef<'_>> {
        let m = self.manifest.features.as_ref()?;
        Some(FeaturesRef {
            backbone: &m.backbone,
            grid_h: m.grid[0],
            grid_w: m.grid[1],
            channels: m.channels,
            data: bytemuck::cast_slice(self.raw(section::FEATURES)?),
        })
    }

    /// Features of view `v`, [grid_h, grid_w, channels] IEEE f16 bits (panics if
    /// `v >= num_views()`).
    pub fn features_view(&self, v: usize) -> Option<&[u16]> {
        let x = self.features()?;
        let n = x.grid_h as usize * x.grid_w as usize * x.channels as usize;
        Some(&x.data[v * n..(v + 1) * n])
    }

    /// Copies everything into an owned [`Scene`].
    pub fn to_scene(&self) -> Scene {
        let mut s = Scene::new(self.name(), self.width(), self.height());
        s.cameras = self.cameras();
        s.images = self.images().to_vec();
        s.masks = self.masks_all().map(|m| match m {
            MaskRef::U8(d) => Masks::U8(d.to_vec()),
            MaskRef::U16(d) => Masks::U16(d.to_vec()),
        });
        s.instance_classes = self
            .instance_classes()
            .map(|c| c.to_vec())
            .unwrap_or_default();
        s.instance_names = self.instance_names().to_vec();
        s.num_classes = self.num_classes();
        s.depth = self.depth_all().map(|d| d.to_vec());
        s.points = self.points().map(|p| Points {
            xyz: p.xyz.to_vec(),
            rgb: p.rgb.to_vec(),
        });
        s.supervision = self.supervision().map(|x| Supervision {
            k: x.k,
            c: x.c,
            d: x.d,
            producer: x.producer.to_string(),
            masks: x.masks.to_vec(),
            logits: x.logits.to_vec(),
            codebook: x.codebook.to_vec(),
        });
        s.features = self.features().map(|x| Features {
            backbone: x.backbone.to_string(),
            grid_h: x.grid_h,
            grid_w: x.grid_w,
            channels: x.channels,
            data: x.data.to_vec(),
        });
        s
    }
}

fn truncated(path: &Path, what: &str, start: u64, end: u64, len: u64) -> Error {
    Error::Truncated {
        path: path.to_path_buf(),
        what: what.to_string(),
        start,
        end,
        len,
    }
}

fn check_magic(path: &Path, bytes: &[u8]) -> Result<()> {
    let n = bytes.len().min(MAGIC.len());
    if bytes[..n] != MAGIC[..n] {
        return Err(Error::BadMagic {
            path: path.to_path_buf(),
            expected: MAGIC,
            found: bytes[..n].to_vec(),
        });
    }
    Ok(())
}

fn u32_at(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]])
}

fn u64_at(b: &[u8], at: usize) -> u64 {
    let mut x = [0u8; 8];
    x.copy_from_slice(&b[at..at + 8]);
    u64::from_le_bytes(x)
}

/// Manifest offset of an already validated file.
fn manifest_offset(bytes: &[u8]) -> u64 {
    u64_at(bytes, 16)
}

fn parse(path: &Path, bytes: &[u8]) -> Result<(u32, Manifest, Vec<SectionInfo>)> {
    let len = bytes.len() as u64;
    check_magic(path, bytes)?;
    if bytes.len() < HEADER_LEN {
        return Err(truncated(path, "header", 0, HEADER_LEN as u64, len));
    }
    let version = u32_at(bytes, 8);
    if !(MIN_VERSION..=VERSION).contains(&version) {
        return Err(Error::UnknownVersion {
            path: path.to_path_buf(),
            found: version,
            min: MIN_VERSION,
            max: VERSION,
        });
    }
    let stored = u32_at(bytes, 60);
    let computed = crc32fast::hash(&bytes[..60]);
    if stored != computed {
        return Err(Error::Checksum {
            path: path.to_path_buf(),
            section: "header".into(),
            stored,
            computed,
        });
    }
    let header_len = u32_at(bytes, 12);
    if header_len != HEADER_LEN as u32 {
        return Err(Error::invalid(
            path,
            "header",
            "header_len",
            HEADER_LEN.to_string(),
            header_len,
        ));
    }
    if bytes[36..60].iter().any(|&b| b != 0) {
        return Err(Error::invalid(
            path,
            "header",
            "reserved bytes 36..60",
            "zero",
            "non-zero",
        ));
    }
    let (m_off, m_len, m_crc) = (u64_at(bytes, 16), u64_at(bytes, 24), u32_at(bytes, 32));
    if m_off < ALIGN || m_off % ALIGN != 0 {
        return Err(Error::invalid(
            path,
            "header",
            "manifest_offset",
            format!("a multiple of {ALIGN} past the header page"),
            m_off,
        ));
    }
    if m_len == 0 || m_len > MAX_MANIFEST {
        return Err(Error::invalid(
            path,
            "header",
            "manifest_len",
            format!("1..={MAX_MANIFEST}"),
            m_len,
        ));
    }
    let m_end = m_off.saturating_add(m_len);
    if m_end > len {
        return Err(truncated(path, "manifest", m_off, m_end, len));
    }
    if m_end != len {
        return Err(Error::invalid(
            path,
            "file",
            "length",
            format!("{m_end} bytes (the file ends where the manifest ends)"),
            len,
        ));
    }
    let json = &bytes[m_off as usize..m_end as usize];
    let computed = crc32fast::hash(json);
    if computed != m_crc {
        return Err(Error::Checksum {
            path: path.to_path_buf(),
            section: "manifest".into(),
            stored: m_crc,
            computed,
        });
    }
    let manifest: Manifest = serde_json::from_slice(json).map_err(|e| Error::Manifest {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    let meta = &manifest.scene;
    let sup = manifest.supervision.as_ref();
    let feat = manifest.features.as_ref();
    if feat.is_some() && version < FEATURES_VERSION {
        return Err(Error::invalid(
            path,
            "manifest",
            "features",
            format!("no features in a version {version} file (features need version {FEATURES_VERSION})"),
            "a features field",
        ));
    }
    check_meta(path, meta, sup, feat)?;
    // Checked before the section table so that a features section without metadata is named as
    // such rather than as a shape mismatch.
    let has_features = manifest
        .sections
        .iter()
        .any(|e| e.name == section::FEATURES);
    if feat.is_some() != has_features {
        return Err(Error::invalid(
            path,
            "manifest",
            "features",
            "features metadata exactly when the features section is present",
            if feat.is_some() {
                "metadata without section"
            } else {
                "section without metadata"
            },
        ));
    }

    let mut seen = [false; section::ALL.len()];
    let mut sections = Vec::with_capacity(manifest.sections.len());
    for e in &manifest.sections {
        let sec = format!("section {}", e.name);
        let Some(k) = idx(&e.name) else {
            return Err(Error::invalid(
                path,
                "manifest",
                "section name",
                format!("one of {:?}", section::ALL),
                format!("{:?}", e.name),
            ));
        };
        if seen[k] {
            return Err(Error::invalid(
                path,
                &sec,
                "name",
                "each section at most once",
                "a duplicate",
            ));
        }
        seen[k] = true;
        let Some((dtypes, shape)) = expected(&e.name, meta, sup, feat) else {
            unreachable!("every name of section::ALL has an expected shape")
        };
        if !dtypes.contains(&e.dtype) {
            let names: Vec<_> = dtypes.iter().map(|d| d.name()).collect();
            return Err(Error::invalid(
                path,
                &sec,
                "dtype",
                names.join(" or "),
                e.dtype.name(),
            ));
        }
        if e.shape != shape {
            return Err(Error::invalid(
                path,
                &sec,
                "shape",
                format!("{shape:?}"),
                format!("{:?}", e.shape),
            ));
        }
        let Some(want_len) = byte_len(&e.shape, e.dtype) else {
            return Err(Error::invalid(
                path,
                &sec,
                "shape",
                "a size that fits in 64 bits",
                format!("{:?}", e.shape),
            ));
        };
        if e.length != want_len {
            return Err(Error::invalid(
                path,
                &sec,
                "length",
                format!("{want_len} bytes"),
                e.length,
            ));
        }
        if e.offset % ALIGN != 0 || e.offset < ALIGN {
            return Err(Error::invalid(
                path,
                &sec,
                "offset",
                format!("a multiple of {ALIGN} past the header page"),
                e.offset,
            ));
        }
        let end = e.offset.saturating_add(e.length);
        if end > len {
            return Err(truncated(path, &sec, e.offset, end, len));
        }
        if end > m_off || e.offset > m_off {
            return Err(Error::Overlap {
                path: path.to_path_buf(),
                first: e.name.clone(),
                first_start: e.offset,
                first_end: end,
                second: "manifest".into(),
                second_start: m_off,
                second_end: m_end,
            });
        }
        sections.push(SectionInfo {
            name: e.name.clone(),
            dtype: e.dtype,
            shape: e.shape.clone(),
            offset: e.offset,
            length: e.length,
            crc32: e.crc32,
        });
    }
    let mut order: Vec<&SectionInfo> = sections.iter().filter(|s| s.length > 0).collect();
    order.sort_by_key(|s| s.offset);
    for w in order.windows(2) {
        let (a, b) = (w[0], w[1]);
        if a.offset + a.length > b.offset {
            return Err(Error::Overlap {
                path: path.to_path_buf(),
                first: a.name.clone(),
                first_start: a.offset,
                first_end: a.offset + a.length,
                second: b.name.clone(),
                second_start: b.offset,
                second_end: b.offset + b.length,
            });
        }
    }
    let has = |n: &str| idx(n).is_some_and(|k| seen[k]);
    for required in [section::CAMERAS, section::IMAGES] {
        if !has(required) {
            return Err(Error::invalid(
                path,
                "manifest",
                "sections",
                format!("a {required} section"),
                "none",
            ));
        }
    }
    let together = |a: &str, b: &str| -> Result<()> {
        if has(a) != has(b) {
            let (present, absent) = if has(a) { (a, b) } else { (b, a) };
            return Err(Error::invalid(
                path,
                "manifest",
                "sections",
                format!("{a} and {b} together"),
                format!("{present} without {absent}"),
            ));
        }
        Ok(())
    };
    together(section::MASKS, section::INSTANCE_CLASSES)?;
    together(section::POINTS_XYZ, section::POINTS_RGB)?;
    together(section::SUP_MASKS, section::SUP_LOGITS)?;
    together(section::SUP_MASKS, section::SUP_CODEBOOK)?;
    if sup.is_some() != has(section::SUP_MASKS) {
        return Err(Error::invalid(
            path,
            "manifest",
            "supervision",
            "supervision metadata exactly when sup_* sections are present",
            if sup.is_some() {
                "metadata without sections"
            } else {
                "sections without metadata"
            },
        ));
    }
    if meta.instances > 0 && !has(section::MASKS) {
        return Err(Error::invalid(
            path,
            "manifest",
            "scene.instances",
            "0 when there are no masks",
            meta.instances,
        ));
    }
    if meta.points > 0 && !has(section::POINTS_XYZ) {
        return Err(Error::invalid(
            path,
            "manifest",
            "scene.points",
            "0 when there are no points",
            meta.points,
        ));
    }
    Ok((version, manifest, sections))
}
