//! Writing containers: validate the scene, stream the sections to a temporary file in the
//! destination's folder, write the manifest and header, sync, rename.

use std::fs::File;
use std::io::{BufWriter, Cursor, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use super::validate::{check_camera, check_classes, check_finite, check_finite_f16};
use super::validate::{check_mask_values, check_meta};
use super::{align_up, section, Dtype, Header, Manifest, Masks, Scene, SceneMeta, SectionEntry};
use super::{FeaturesMeta, SupervisionMeta, ALIGN, FEATURES_VERSION, MIN_VERSION};
use crate::error::{Error, Result};

/// Writes `scene` to `path` atomically: the bytes go to a temporary file in the same folder,
/// which is synced and renamed over `path` only once complete. The scene is validated first
/// with the same checks the reader applies. The file is container version 2 when the scene has
/// features and version 1 otherwise.
pub fn write_scene(path: &Path, scene: &Scene) -> Result<()> {
    let plan = plan(path, scene)?;
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let file_name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "scene".into());
    let tmp = dir.join(format!(
        ".{file_name}.tmp.{}.{}",
        std::process::id(),
        COUNTER.fetch_add(1, Ordering::Relaxed)
    ));
    let result = (|| {
        let file = File::create(&tmp).map_err(|e| Error::io(&tmp, "create temporary file", e))?;
        let mut w = BufWriter::with_capacity(1 << 20, file);
        emit(&tmp, &mut w, scene, &plan)?;
        let file = w
            .into_inner()
            .map_err(|e| Error::io(&tmp, "write", e.into_error()))?;
        file.sync_all().map_err(|e| Error::io(&tmp, "sync", e))?;
        drop(file);
        std::fs::rename(&tmp, path).map_err(|e| Error::io(path, "rename temporary file", e))
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// Encodes `scene` into the bytes of a container (for tests and in-memory use). `label` names
/// the scene in errors.
pub fn encode_scene(label: &Path, scene: &Scene) -> Result<Vec<u8>> {
    let plan = plan(label, scene)?;
    let mut c = Cursor::new(Vec::new());
    emit(label, &mut c, scene, &plan)?;
    Ok(c.into_inner())
}

struct Plan {
    version: u32,
    meta: SceneMeta,
    sup: Option<SupervisionMeta>,
    feat: Option<FeaturesMeta>,
    /// (name, dtype, shape) in file order.
    sections: Vec<(&'static str, Dtype, Vec<u64>)>,
}

fn plan(path: &Path, s: &Scene) -> Result<Plan> {
    let points = s.points.as_ref().map_or(0, |p| p.xyz.len() as u64);
    let meta = SceneMeta {
        name: s.name.clone(),
        views: s.cameras.len() as u32,
        width: s.width,
        height: s.height,
        instances: s.instance_classes.len() as u32,
        instance_names: s.instance_names.clone(),
        num_classes: s.num_classes,
        points,
    };
    if s.cameras.len() > u32::MAX as usize || s.instance_classes.len() > u32::MAX as usize {
        return Err(Error::invalid(
            path,
            "scene",
            "views",
            "fewer views",
            s.cameras.len(),
        ));
    }
    let sup = s.supervision.as_ref().map(|x| SupervisionMeta {
        k: x.k,
        c: x.c,
        d: x.d,
        producer: x.producer.clone(),
    });
    let feat = s.features.as_ref().map(|x| FeaturesMeta {
        backbone: x.backbone.clone(),
        grid: [x.grid_h, x.grid_w],
        channels: x.channels,
    });
    check_meta(path, &meta, sup.as_ref(), feat.as_ref())?;
    let (v, h, w) = (meta.views as u64, s.height as u64, s.width as u64);
    let px = (h * w) as usize;
    let need = |sec: &str, found: usize, expected: u64| -> Result<()> {
        if found as u64 != expected {
            Err(Error::invalid(
                path,
                sec,
                "length",
                format!("{expected} elements"),
                found,
            ))
        } else {
            Ok(())
        }
    };
    for (i, c) in s.cameras.iter().enumerate() {
        check_camera(path, i, c)?;
    }
    let mut sections = vec![
        (
            section::CAMERAS,
            Dtype::F32,
            vec![v, super::CAMERA_F32S as u64],
        ),
        (section::IMAGES, Dtype::U8, vec![v, h, w, 3]),
    ];
    need(section::IMAGES, s.images.len(), v * h * w * 3)?;
    match &s.masks {
        Some(m) => {
            need(section::MASKS, m.len(), v * h * w)?;
            let dtype = match m {
                Masks::U8(d) => {
                    check_mask_values(path, d, px, meta.instances)?;
                    Dtype::U8
                }
                Masks::U16(d) => {
                    check_mask_values(path, d, px, meta.instances)?;
                    Dtype::U16
                }
            };
            check_classes(path, &s.instance_classes, s.num_classes)?;
            sections.push((section::MASKS, dtype, vec![v, h, w]));
            sections.push((
                section::INSTANCE_CLASSES,
                Dtype::U32,
                vec![meta.instances as u64],
            ));
        }
        None if !s.instance_classes.is_empty() => {
            return Err(Error::invalid(
                path,
                section::INSTANCE_CLASSES,
                "presence",
                "instance classes only together with masks",
                format!("{} classes without masks", s.instance_classes.len()),
            ));
        }
        None => {}
    }
    if let Some(d) = &s.depth {
        need(section::DEPTH, d.len(), v * h * w)?;
        check_finite(path, section::DEPTH, d, true)?;
        sections.push((section::DEPTH, Dtype::F32, vec![v, h, w]));
    }
    if let Some(p) = &s.points {
        need(section::POINTS_RGB, p.rgb.len(), points)?;
        check_finite(
            path,
            section::POINTS_XYZ,
            bytemuck::cast_slice(&p.xyz),
            false,
        )?;
        sections.push((section::POINTS_XYZ, Dtype::F32, vec![points, 3]));
        sections.push((section::POINTS_RGB, Dtype::U8, vec![points, 3]));
    }
    if let Some(x) = &s.supervision {
        let (k, c, d) = (x.k as u64, x.c as u64, x.d as u64);
        need(section::SUP_MASKS, x.masks.len(), v * k * h * w)?;
        need(section::SUP_LOGITS, x.logits.len(), v * k * c)?;
        need(section::SUP_CODEBOOK, x.codebook.len(), c * d)?;
        check_finite(path, section::SUP_LOGITS, &x.logits, false)?;
        check_finite(path, section::SUP_CODEBOOK, &x.codebook, false)?;
        sections.push((section::SUP_MASKS, Dtype::U8, vec![v, k, h, w]));
        sections.push((section::SUP_LOGITS, Dtype::F32, vec![v, k, c]));
        sections.push((section::SUP_CODEBOOK, Dtype::F32, vec![c, d]));
    }
    if let Some(x) = &s.features {
        let (gh, gw, f) = (x.grid_h as u64, x.grid_w as u64, x.channels as u64);
        need(section::FEATURES, x.data.len(), v * gh * gw * f)?;
        check_finite_f16(path, section::FEATURES, &x.data, (gh * gw * f) as usize)?;
        sections.push((section::FEATURES, Dtype::F16, vec![v, gh, gw, f]));
    }
    let version = if feat.is_some() {
        FEATURES_VERSION
    } else {
        MIN_VERSION
    };
    Ok(Plan {
        version,
        meta,
        sup,
        feat,
        sections,
    })
}

fn section_bytes<'a>(s: &'a Scene, name: &str, cameras: &'a [f32]) -> &'a [u8] {
    match name {
        section::CAMERAS => bytemuck::cast_slice(cameras),
        section::IMAGES => &s.images,
        section::MASKS => match s.masks.as_ref() {
            Some(Masks::U8(d)) => d,
            Some(Masks::U16(d)) => bytemuck::cast_slice(d),
            None => &[],
        },
        section::INSTANCE_CLASSES => bytemuck::cast_slice(&s.instance_classes),
        section::DEPTH => s.depth.as_deref().map_or(&[], bytemuck::cast_slice),
        section::POINTS_XYZ => s
            .points
            .as_ref()
            .map_or(&[], |p| bytemuck::cast_slice(&p.xyz)),
        section::POINTS_RGB => s
            .points
            .as_ref()
            .map_or(&[], |p| bytemuck::cast_slice(&p.rgb)),
        section::SUP_MASKS => s.supervision.as_ref().map_or(&[], |x| &x.masks),
        section::SUP_LOGITS => s
            .supervision
            .as_ref()
            .map_or(&[], |x| bytemuck::cast_slice(&x.logits)),
        section::SUP_CODEBOOK => s
            .supervision
            .as_ref()
            .map_or(&[], |x| bytemuck::cast_slice(&x.codebook)),
        section::FEATURES => s
            .features
            .as_ref()
            .map_or(&[], |x| bytemuck::cast_slice(&x.data)),
        _ => &[],
    }
}

fn emit<W: Write + Seek>(path: &Path, w: &mut W, s: &Scene, plan: &Plan) -> Result<()> {
    let io = |e| Error::io(path, "write", e);
    let cameras: Vec<f32> = s.cameras.iter().flat_map(|c| c.to_record()).collect();
    w.write_all(&[0u8; ALIGN as usize]).map_err(io)?;
    let mut pos = ALIGN;
    let zeros = vec![0u8; ALIGN as usize];
    let mut entries = Vec::with_capacity(plan.sections.len());
    for (name, dtype, shape) in &plan.sections {
        let bytes = section_bytes(s, name, &cameras);
        let offset = pos;
        w.write_all(bytes).map_err(io)?;
        let length = bytes.len() as u64;
        pos += length;
        let pad = align_up(pos) - pos;
        w.write_all(&zeros[..pad as usize]).map_err(io)?;
        pos += pad;
        entries.push(SectionEntry {
            name: (*name).to_string(),
            dtype: *dtype,
            shape: shape.clone(),
            offset,
            length,
            crc32: crc32fast::hash(bytes),
        });
    }
    let manifest = Manifest {
        scene: plan.meta.clone(),
        supervision: plan.sup.clone(),
        features: plan.feat.clone(),
        sections: entries,
    };
    let json = serde_json::to_vec_pretty(&manifest)
        .map_err(|e| Error::invalid(path, "manifest", "json", "serialisable manifest", e))?;
    w.write_all(&json).map_err(io)?;
    let header = Header {
        version: plan.version,
        manifest_offset: pos,
        manifest_len: json.len() as u64,
        manifest_crc32: crc32fast::hash(&json),
    };
    w.seek(SeekFrom::Start(0)).map_err(io)?;
    w.write_all(&header.encode()).map_err(io)?;
    w.flush().map_err(io)?;
    Ok(())
}

/// Reads the container at `path`, lets `edit` change the scene (e.g. attach supervision or
/// features), and writes it back atomically (version 2 exactly when the scene then has
/// features). The original stays intact if anything fails.
pub fn update_scene(path: &Path, edit: impl FnOnce(&mut Scene)) -> Result<()> {
    let mut scene = super::SceneFile::open(path)?.to_scene();
    edit(&mut scene);
    write_scene(path, &scene)
}
