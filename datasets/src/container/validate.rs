//! Checks shared by the writer (on a [`Scene`](super::Scene)) and the reader (on mapped slices).

use std::path::Path;

use super::{
    section, Camera, Dtype, FeaturesMeta, SceneMeta, SupervisionMeta, ROTATION_TOLERANCE,
    UNKNOWN_CLASS,
};
use super::{MAX_BACKBONE_ID, MAX_FEATURE_CHANNELS, MAX_FEATURE_GRID};
use super::{MAX_POINTS, MAX_SIDE, MAX_SUP_C, MAX_SUP_D, MAX_SUP_K, MAX_VIEWS};
use crate::error::{Error, Result};

/// Checks the scene-level numbers of the manifest against the format's limits.
pub(crate) fn check_meta(
    path: &Path,
    m: &SceneMeta,
    sup: Option<&SupervisionMeta>,
    feat: Option<&FeaturesMeta>,
) -> Result<()> {
    // `value` of `part.field` within lo..=hi.
    let within = |part: &str, field: &str, v: u64, lo: u64, hi: u64| -> Result<()> {
        if v < lo || v > hi {
            Err(Error::invalid(path, part, field, format!("{lo}..={hi}"), v))
        } else {
            Ok(())
        }
    };
    let range = |field: &str, v: u64, lo: u64, hi: u64| within("manifest.scene", field, v, lo, hi);
    range("views", m.views as u64, 1, MAX_VIEWS as u64)?;
    range("width", m.width as u64, 1, MAX_SIDE as u64)?;
    range("height", m.height as u64, 1, MAX_SIDE as u64)?;
    range("instances", m.instances as u64, 0, u16::MAX as u64)?;
    range("points", m.points, 0, MAX_POINTS)?;
    if let Some(c) = m.num_classes {
        range("num_classes", c as u64, 1, MAX_SUP_C as u64)?;
    }
    if !m.instance_names.is_empty() && m.instance_names.len() != m.instances as usize {
        return Err(Error::invalid(
            path,
            "manifest.scene",
            "instance_names",
            format!("{} names (one per instance) or none", m.instances),
            m.instance_names.len(),
        ));
    }
    if let Some(s) = sup {
        let range = |field: &str, v: u32, lo: u32, hi: u32| {
            within(
                "manifest.supervision",
                field,
                v.into(),
                lo.into(),
                hi.into(),
            )
        };
        range("k", s.k, 1, MAX_SUP_K)?;
        range("c", s.c, 1, MAX_SUP_C)?;
        range("d", s.d, 1, MAX_SUP_D)?;
    }
    if let Some(f) = feat {
        let range = |field: &str, v: u32, lo: u32, hi: u32| {
            within("manifest.features", field, v.into(), lo.into(), hi.into())
        };
        range("grid[0] (height)", f.grid[0], 1, MAX_FEATURE_GRID)?;
        range("grid[1] (width)", f.grid[1], 1, MAX_FEATURE_GRID)?;
        range("channels", f.channels, 1, MAX_FEATURE_CHANNELS)?;
        if f.backbone.is_empty() || f.backbone.len() > MAX_BACKBONE_ID {
            return Err(Error::invalid(
                path,
                "manifest.features",
                "backbone",
                format!("a non-empty id of at most {MAX_BACKBONE_ID} bytes"),
                format!("{} bytes", f.backbone.len()),
            ));
        }
    }
    Ok(())
}

/// What a section of a given name must look like, given the manifest's numbers.
/// Returns the allowed dtypes and the expected shape, or `None` for an unknown name.
pub(crate) fn expected(
    name: &str,
    m: &SceneMeta,
    sup: Option<&SupervisionMeta>,
    feat: Option<&FeaturesMeta>,
) -> Option<(&'static [Dtype], Vec<u64>)> {
    let (v, h, w) = (m.views as u64, m.height as u64, m.width as u64);
    let (k, c, d) = sup.map_or((0, 0, 0), |s| (s.k as u64, s.c as u64, s.d as u64));
    let (gh, gw, f) = feat.map_or((0, 0, 0), |x| {
        (x.grid[0] as u64, x.grid[1] as u64, x.channels as u64)
    });
    Some(match name {
        section::CAMERAS => (&[Dtype::F32], vec![v, super::CAMERA_F32S as u64]),
        section::IMAGES => (&[Dtype::U8], vec![v, h, w, 3]),
        section::MASKS => (&[Dtype::U8, Dtype::U16], vec![v, h, w]),
        section::INSTANCE_CLASSES => (&[Dtype::U32], vec![m.instances as u64]),
        section::DEPTH => (&[Dtype::F32], vec![v, h, w]),
        section::POINTS_XYZ => (&[Dtype::F32], vec![m.points, 3]),
        section::POINTS_RGB => (&[Dtype::U8], vec![m.points, 3]),
        section::SUP_MASKS => (&[Dtype::U8], vec![v, k, h, w]),
        section::SUP_LOGITS => (&[Dtype::F32], vec![v, k, c]),
        section::SUP_CODEBOOK => (&[Dtype::F32], vec![c, d]),
        section::FEATURES => (&[Dtype::F16], vec![v, gh, gw, f]),
        _ => return None,
    })
}

/// Product of a shape times the element size, without overflow.
pub(crate) fn byte_len(shape: &[u64], dtype: Dtype) -> Option<u64> {
    shape
        .iter()
        .try_fold(dtype.size(), |acc, &x| acc.checked_mul(x))
}

/// Checks one camera: finite, positive focal lengths, orthonormal right-handed rotation,
/// last row (0, 0, 0, 1).
pub(crate) fn check_camera(path: &Path, view: usize, cam: &Camera) -> Result<()> {
    let sec = section::CAMERAS;
    let field = |f: &str| format!("view {view}: {f}");
    for (name, v) in [
        ("fx", cam.fx),
        ("fy", cam.fy),
        ("cx", cam.cx),
        ("cy", cam.cy),
    ] {
        if !v.is_finite() {
            return Err(Error::invalid(path, sec, field(name), "a finite number", v));
        }
    }
    for (name, v) in [("fx", cam.fx), ("fy", cam.fy)] {
        if v <= 0.0 {
            return Err(Error::invalid(
                path,
                sec,
                field(name),
                "a positive focal length",
                v,
            ));
        }
    }
    let m = &cam.world_to_camera;
    for (i, row) in m.iter().enumerate() {
        for (j, &x) in row.iter().enumerate() {
            if !x.is_finite() {
                return Err(Error::invalid(
                    path,
                    sec,
                    field(&format!("world_to_camera[{i}][{j}]")),
                    "a finite number",
                    x,
                ));
            }
        }
    }
    if m[3] != [0.0, 0.0, 0.0, 1.0] {
        return Err(Error::invalid(
            path,
            sec,
            field("world_to_camera last row"),
            "[0, 0, 0, 1]",
            format!("{:?}", m[3]),
        ));
    }
    let mut worst = 0.0f32;
    for i in 0..3 {
        for j in 0..3 {
            let dot: f32 = (0..3).map(|k| m[i][k] * m[j][k]).sum();
            let target = if i == j { 1.0 } else { 0.0 };
            worst = worst.max((dot - target).abs());
        }
    }
    let det = m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
        - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]);
    if worst > ROTATION_TOLERANCE || (det - 1.0).abs() > ROTATION_TOLERANCE {
        return Err(Error::invalid(
            path,
            sec,
            field("rotation"),
            format!("orthonormal with det +1 (tolerance {ROTATION_TOLERANCE})"),
            format!("max |R Rᵀ − I| = {worst:.3e}, det = {det}"),
        ));
    }
    Ok(())
}

/// Checks that every value of `data` is finite (and ≥ 0 when `non_negative`).
pub(crate) fn check_finite(path: &Path, sec: &str, data: &[f32], non_negative: bool) -> Result<()> {
    for (i, &x) in data.iter().enumerate() {
        if !x.is_finite() || (non_negative && x < 0.0) {
            let want = if non_negative {
                "a finite value ≥ 0"
            } else {
                "a finite value"
            };
            return Err(Error::invalid(path, sec, format!("element {i}"), want, x));
        }
    }
    Ok(())
}

/// Checks that every value of `data` (IEEE f16 bits, `per_view` values per view) is finite:
/// an f16 whose exponent bits are all ones is ±inf or NaN.
pub(crate) fn check_finite_f16(
    path: &Path,
    sec: &str,
    data: &[u16],
    per_view: usize,
) -> Result<()> {
    const EXP: u16 = 0x7c00;
    if let Some(i) = data.iter().position(|&x| x & EXP == EXP) {
        let x = data[i];
        let what = match (x & 0x03ff != 0, x & 0x8000 != 0) {
            (true, _) => "NaN",
            (false, false) => "inf",
            (false, true) => "-inf",
        };
        let n = per_view.max(1);
        return Err(Error::invalid(
            path,
            sec,
            format!("view {} element {}", i / n, i % n),
            "a finite value",
            format!("{what} (f16 bits {x:#06x})"),
        ));
    }
    Ok(())
}

/// Checks that no mask value exceeds the number of instances.
pub(crate) fn check_mask_values<T: Copy + Into<u32>>(
    path: &Path,
    data: &[T],
    pixels_per_view: usize,
    instances: u32,
) -> Result<()> {
    let max = data.iter().fold(0u32, |m, &x| m.max(x.into()));
    if max > instances {
        // Find the first offender to report it precisely.
        let i = data.iter().position(|&x| x.into() > instances).unwrap_or(0);
        return Err(Error::invalid(
            path,
            section::MASKS,
            format!(
                "view {} pixel {}",
                i / pixels_per_view.max(1),
                i % pixels_per_view.max(1)
            ),
            format!("an instance value in 0..={instances}"),
            data[i].into(),
        ));
    }
    Ok(())
}

/// Checks the instance class ids against the number of classes, when known.
pub(crate) fn check_classes(path: &Path, classes: &[u32], num_classes: Option<u32>) -> Result<()> {
    if let Some(c) = num_classes {
        for (i, &id) in classes.iter().enumerate() {
            if id != UNKNOWN_CLASS && id >= c {
                return Err(Error::invalid(
                    path,
                    section::INSTANCE_CLASSES,
                    format!("instance {i}"),
                    format!("a class id in 0..{c} (or {UNKNOWN_CLASS} for unknown)"),
                    id,
                ));
            }
        }
    }
    Ok(())
}
