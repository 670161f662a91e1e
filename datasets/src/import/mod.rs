//! Importers from published dataset layouts into scene containers.
//!
//! Each importer returns a [`Scene`] (and a report of what it skipped). Instances carry names
//! (`Scene::instance_names`, e.g. Kubric asset ids); [`assign_classes_locally`] or
//! [`add_to_dataset`] turn names into class ids, the latter consistently across a dataset.

pub mod colmap;
pub mod kubric;
pub mod nerf;
pub mod octscenes;

use std::path::{Path, PathBuf};

use crate::container::{write_scene, Scene, UNKNOWN_CLASS};
use crate::dataset::{DatasetMeta, Split};
use crate::error::{Error, Result};

/// Options shared by the importers.
#[derive(Clone, Debug, Default)]
pub struct ImportOptions {
    /// Downscale so that the longer image side is at most this many pixels.
    pub max_size: Option<u32>,
    /// Import the frames that have image files and report the others, instead of failing.
    pub skip_missing: bool,
    /// Worker threads for decoding (0: all cores).
    pub threads: usize,
}

/// What an import did besides producing the scene.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ImportReport {
    /// Frames listed by the source.
    pub frames_listed: usize,
    /// Frames imported.
    pub frames_imported: usize,
    /// Frames skipped because their image file is missing (as named by the source).
    pub skipped_missing: Vec<String>,
    /// Source resolution and imported resolution.
    pub source_size: (u32, u32),
    pub output_size: (u32, u32),
}

/// Class ids from instance names, local to one scene: the distinct names in order of first
/// appearance become classes 0, 1, …; instances without a name stay [`UNKNOWN_CLASS`].
pub fn assign_classes_locally(scene: &mut Scene) {
    if scene.instance_names.is_empty() {
        return;
    }
    let mut names: Vec<String> = Vec::new();
    scene.instance_classes = scene
        .instance_names
        .iter()
        .map(|n| {
            if n.is_empty() {
                return UNKNOWN_CLASS;
            }
            match names.iter().position(|x| x == n) {
                Some(i) => i as u32,
                None => {
                    names.push(n.clone());
                    names.len() as u32 - 1
                }
            }
        })
        .collect();
    scene.num_classes = if names.is_empty() {
        None
    } else {
        Some(names.len() as u32)
    };
}

/// Adds `scene` to the dataset at `dir` (created with an empty class list if it has no
/// `dataset.json`): instance names become class ids of the dataset (new names are appended to
/// its class list), the scene is written to `dir/SPLIT/NAME.sago`, and `dataset.json` is
/// updated. The scene's resolution must match the dataset's.
pub fn add_to_dataset(
    dir: &Path,
    split: Split,
    scene: &mut Scene,
    provenance: serde_json::Value,
) -> Result<PathBuf> {
    std::fs::create_dir_all(dir.join(split.dir_name()))
        .map_err(|e| Error::io(dir, "create dataset folder", e))?;
    let mut meta = if dir.join(crate::dataset::DATASET_JSON).exists() {
        DatasetMeta::read(dir)?
    } else {
        DatasetMeta::new(
            Vec::new(),
            scene.width,
            scene.height,
            serde_json::json!({ "imports": [] }),
        )
    };
    let [w, h] = meta.resolution;
    if (w, h) != (scene.width, scene.height) {
        return Err(Error::invalid(
            &dir.join(crate::dataset::DATASET_JSON),
            "dataset.json",
            "resolution",
            format!(
                "{}x{} (the imported scene's size; use --max-size to match)",
                scene.width, scene.height
            ),
            format!("{w}x{h}"),
        ));
    }
    if !scene.instance_names.is_empty() {
        scene.instance_classes = scene
            .instance_names
            .iter()
            .map(|n| {
                if n.is_empty() {
                    UNKNOWN_CLASS
                } else {
                    meta.class_id(n)
                }
            })
            .collect();
    }
    // The dataset's class list grows as scenes are added: dataset.json, not the scene, holds C.
    scene.num_classes = None;
    let path = dir
        .join(split.dir_name())
        .join(format!("{}.sago", scene.name));
    write_scene(&path, scene)?;
    if let Some(list) = meta
        .provenance
        .get_mut("imports")
        .and_then(|v| v.as_array_mut())
    {
        list.push(provenance);
    }
    meta.write(dir)?;
    Ok(path)
}

/// A name for a scene taken from its source folder.
pub(crate) fn scene_name_of(path: &Path) -> String {
    let p = if path.is_file() {
        path.parent().unwrap_or(path)
    } else {
        path
    };
    let canonical = p.canonicalize().unwrap_or_else(|_| p.to_path_buf());
    canonical
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .filter(|n| !n.is_empty())
        .unwrap_or_else(|| "scene".into())
}

/// Runs `f` on every item with up to `threads` workers (0: all cores), keeping order.
pub(crate) fn par_map<T: Sync, R: Send>(
    items: &[T],
    threads: usize,
    f: impl Fn(&T) -> R + Sync,
) -> Vec<R> {
    let n = if threads > 0 {
        threads
    } else {
        std::thread::available_parallelism().map_or(1, |n| n.get())
    }
    .min(items.len().max(1));
    let next = std::sync::atomic::AtomicUsize::new(0);
    let results: Vec<std::sync::Mutex<Option<R>>> =
        items.iter().map(|_| std::sync::Mutex::new(None)).collect();
    std::thread::scope(|s| {
        for _ in 0..n {
            s.spawn(|| loop {
                let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                let Some(item) = items.get(i) else { break };
                let r = f(item);
                if let Ok(mut slot) = results[i].lock() {
                    *slot = Some(r);
                }
            });
        }
    });
    results
        .into_iter()
        .map(|m| {
            m.into_inner()
                .ok()
                .flatten()
                .expect("every item was processed")
        })
        .collect()
}

/// Checks a camera-to-world (or world-to-camera) rotation read from a source file: finite
/// entries, orthonormal within [`crate::container::ROTATION_TOLERANCE`], det +1.
pub(crate) fn check_rotation(path: &Path, what: &str, r: &crate::geom::M3) -> Result<()> {
    let tol = crate::container::ROTATION_TOLERANCE as f64;
    if r.iter().flatten().any(|x| !x.is_finite()) {
        return Err(Error::invalid(
            path,
            what,
            "rotation",
            "finite entries",
            format!("{r:?}"),
        ));
    }
    let mut worst = 0.0f64;
    for i in 0..3 {
        for j in 0..3 {
            let dot: f64 = (0..3).map(|k| r[k][i] * r[k][j]).sum();
            worst = worst.max((dot - if i == j { 1.0 } else { 0.0 }).abs());
        }
    }
    let det = r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1])
        - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
        + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0]);
    if worst > tol || (det - 1.0).abs() > tol {
        return Err(Error::invalid(
            path,
            what,
            "rotation",
            format!("orthonormal with det +1 (tolerance {tol})"),
            format!("max |RᵀR − I| = {worst:.3e}, det = {det:.6}"),
        ));
    }
    Ok(())
}
