//! `sago-import inspect`: a container's summary and every check, collected rather than stopped
//! at the first problem.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use super::{ReadOptions, SceneFile, UNKNOWN_CLASS};
use crate::dataset::Dataset;
use crate::error::Error;

/// The result of inspecting one file.
#[derive(Debug)]
pub struct Inspection {
    pub path: PathBuf,
    /// The opened file, if its structure (header, manifest, section table, cameras) is sound.
    pub file: Option<SceneFile>,
    /// Every problem found: a structural error alone, or all checksum / padding / content /
    /// dataset problems.
    pub errors: Vec<Error>,
}

/// Opens `path` without stopping at data problems, then runs every check (and, with a
/// dataset, its resolution and class checks).
pub fn inspect(path: &Path, dataset: Option<&Dataset>) -> Inspection {
    match SceneFile::open_with(path, ReadOptions { verify: false }) {
        Err(e) => Inspection {
            path: path.to_path_buf(),
            file: None,
            errors: vec![e],
        },
        Ok(f) => {
            let mut errors = f.check_all();
            if let Some(d) = dataset {
                if let Err(e) = d.check_scene(&f) {
                    errors.push(e);
                }
            }
            Inspection {
                path: path.to_path_buf(),
                file: Some(f),
                errors,
            }
        }
    }
}

fn human(n: u64) -> String {
    match n {
        n if n >= 1 << 30 => format!("{:.2} GiB", n as f64 / (1u64 << 30) as f64),
        n if n >= 1 << 20 => format!("{:.2} MiB", n as f64 / (1u64 << 20) as f64),
        n if n >= 1 << 10 => format!("{:.1} KiB", n as f64 / 1024.0),
        n => format!("{n} B"),
    }
}

impl Inspection {
    pub fn ok(&self) -> bool {
        self.errors.is_empty()
    }

    /// Sections whose checksum does not match.
    pub fn bad_sections(&self) -> Vec<&str> {
        self.errors
            .iter()
            .filter_map(|e| match e {
                Error::Checksum { section, .. } => Some(section.as_str()),
                _ => None,
            })
            .collect()
    }

    /// Human-readable summary: scene, views, resolution, instances, a table of sections with
    /// their checksum status, then the problems.
    pub fn to_text(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(s, "{}", self.path.display());
        if let Some(f) = &self.file {
            let bad = self.bad_sections();
            let _ = writeln!(s, "  scene       {}", f.name());
            let _ = writeln!(
                s,
                "  views       {} at {}x{}",
                f.num_views(),
                f.width(),
                f.height()
            );
            if let Some(c) = f.instance_classes() {
                let names = f.instance_names();
                let list: Vec<String> = c
                    .iter()
                    .enumerate()
                    .map(|(i, &id)| {
                        let id = if id == UNKNOWN_CLASS {
                            "?".to_string()
                        } else {
                            id.to_string()
                        };
                        match names.get(i) {
                            Some(n) if !n.is_empty() => format!("{}:{id}({n})", i + 1),
                            _ => format!("{}:{id}", i + 1),
                        }
                    })
                    .collect();
                let _ = writeln!(
                    s,
                    "  instances   {} (instance:class) {}",
                    c.len(),
                    list.join(" ")
                );
            }
            if let Some(n) = f.num_classes() {
                let _ = writeln!(s, "  classes     {n}");
            }
            if let Some(p) = f.points() {
                let _ = writeln!(s, "  points      {}", p.xyz.len());
            }
            if let Some(x) = f.supervision() {
                let _ = writeln!(
                    s,
                    "  supervision K={} C={} D={} from {:?}",
                    x.k, x.c, x.d, x.producer
                );
            }
            if let Some(x) = f.features() {
                let _ = writeln!(
                    s,
                    "  features    {}x{}x{} f16 from {:?}",
                    x.grid_h, x.grid_w, x.channels, x.backbone
                );
            }
            let _ = writeln!(s, "  file        {}", human(f.file_len()));
            let _ = writeln!(
                s,
                "  {:<17} {:<5} {:<22} {:>10} {:>12}  {:<8}  check",
                "section", "dtype", "shape", "offset", "size", "crc32"
            );
            for sec in f.sections() {
                let status = if bad.contains(&sec.name.as_str()) {
                    "BAD"
                } else {
                    "ok"
                };
                let _ = writeln!(
                    s,
                    "  {:<17} {:<5} {:<22} {:>10} {:>12}  {:08x}  {status}",
                    sec.name,
                    sec.dtype.name(),
                    format!("{:?}", sec.shape),
                    sec.offset,
                    human(sec.length),
                    sec.crc32
                );
            }
        }
        for e in &self.errors {
            let _ = writeln!(s, "  error: {e}");
        }
        let _ = writeln!(
            s,
            "  {}",
            if self.ok() {
                "all checks passed"
            } else {
                "PROBLEMS FOUND"
            }
        );
        s
    }

    /// Machine-readable summary.
    pub fn to_json(&self) -> serde_json::Value {
        let errors: Vec<String> = self.errors.iter().map(|e| e.to_string()).collect();
        let Some(f) = &self.file else {
            return serde_json::json!({"file": self.path, "ok": false, "errors": errors});
        };
        let bad = self.bad_sections();
        let sections: Vec<_> = f
            .sections()
            .iter()
            .map(|s| {
                serde_json::json!({
                    "name": s.name, "dtype": s.dtype.name(), "shape": s.shape, "offset": s.offset,
                    "length": s.length, "crc32": format!("{:08x}", s.crc32),
                    "checksum_ok": !bad.contains(&s.name.as_str()),
                })
            })
            .collect();
        serde_json::json!({
            "file": self.path, "ok": self.ok(), "version": f.version(), "name": f.name(), "views": f.num_views(),
            "width": f.width(), "height": f.height(), "instances": f.num_instances(),
            "instance_classes": f.instance_classes(), "instance_names": f.instance_names(),
            "num_classes": f.num_classes(), "points": f.points().map_or(0, |p| p.xyz.len()),
            "supervision": f.supervision().map(|s| serde_json::json!({"k": s.k, "c": s.c, "d": s.d, "producer": s.producer})),
            "features": f.features().map(|x| serde_json::json!({"backbone": x.backbone, "grid": [x.grid_h, x.grid_w], "channels": x.channels})),
            "file_bytes": f.file_len(), "sections": sections, "errors": errors,
        })
    }
}
