//! Dataset directories: `DATASET/{train,test}/SCENE.sago` plus `DATASET/dataset.json`.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::container::{SceneFile, UNKNOWN_CLASS};
use crate::error::{Error, Result};

/// Name of the metadata file at the root of a dataset.
pub const DATASET_JSON: &str = "dataset.json";
/// Value of [`DatasetMeta::format`].
pub const DATASET_FORMAT: &str = "sago-dataset";
/// Current [`DatasetMeta::version`].
pub const DATASET_VERSION: u32 = 1;

/// A dataset split.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Split {
    Train,
    Test,
}

impl Split {
    pub const ALL: [Split; 2] = [Split::Train, Split::Test];
    pub fn dir_name(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Test => "test",
        }
    }
}

impl std::str::FromStr for Split {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Split, String> {
        match s {
            "train" => Ok(Split::Train),
            "test" => Ok(Split::Test),
            other => Err(format!("expected `train` or `test`, got `{other}`")),
        }
    }
}

/// Contents of `dataset.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetMeta {
    /// Always [`DATASET_FORMAT`].
    pub format: String,
    /// Always [`DATASET_VERSION`].
    pub version: u32,
    /// Object class names; class id i is `classes[i]`.
    pub classes: Vec<String>,
    /// Number of classes C (= `classes.len()`).
    pub num_classes: u32,
    /// [width, height] of every view of every scene.
    pub resolution: [u32; 2],
    /// Where the data came from (generator and seed, importer and source, …); free-form.
    #[serde(default)]
    pub provenance: serde_json::Value,
}

impl DatasetMeta {
    pub fn new(
        classes: Vec<String>,
        width: u32,
        height: u32,
        provenance: serde_json::Value,
    ) -> Self {
        DatasetMeta {
            format: DATASET_FORMAT.into(),
            version: DATASET_VERSION,
            num_classes: classes.len() as u32,
            classes,
            resolution: [width, height],
            provenance,
        }
    }

    /// Reads and checks `dir/dataset.json`.
    pub fn read(dir: &Path) -> Result<DatasetMeta> {
        let path = dir.join(DATASET_JSON);
        let bytes = std::fs::read(&path).map_err(|e| Error::io(&path, "read", e))?;
        let meta: DatasetMeta =
            serde_json::from_slice(&bytes).map_err(|e| Error::parse(&path, "dataset.json", e))?;
        let bad = |field: &str, expected: String, found: String| {
            Err(Error::invalid(
                &path,
                "dataset.json",
                field,
                expected,
                found,
            ))
        };
        if meta.format != DATASET_FORMAT {
            return bad(
                "format",
                format!("{DATASET_FORMAT:?}"),
                format!("{:?}", meta.format),
            );
        }
        if meta.version != DATASET_VERSION {
            return bad(
                "version",
                DATASET_VERSION.to_string(),
                meta.version.to_string(),
            );
        }
        if meta.num_classes as usize != meta.classes.len() {
            return bad(
                "num_classes",
                format!("{} (the number of class names)", meta.classes.len()),
                meta.num_classes.to_string(),
            );
        }
        let [w, h] = meta.resolution;
        let max = crate::container::MAX_SIDE;
        if !(1..=max).contains(&w) || !(1..=max).contains(&h) {
            return bad(
                "resolution",
                format!("sides in 1..={max}"),
                format!("{w}x{h}"),
            );
        }
        Ok(meta)
    }

    /// Writes `dir/dataset.json` atomically (temporary file + rename).
    pub fn write(&self, dir: &Path) -> Result<()> {
        let path = dir.join(DATASET_JSON);
        let tmp = dir.join(format!(".{DATASET_JSON}.tmp.{}", std::process::id()));
        let json =
            serde_json::to_vec_pretty(self).map_err(|e| Error::parse(&path, "dataset.json", e))?;
        std::fs::write(&tmp, json).map_err(|e| Error::io(&tmp, "write", e))?;
        std::fs::rename(&tmp, &path).map_err(|e| Error::io(&path, "rename temporary file", e))
    }

    /// The id of class `name`, adding it if new.
    pub fn class_id(&mut self, name: &str) -> u32 {
        if let Some(i) = self.classes.iter().position(|c| c == name) {
            return i as u32;
        }
        self.classes.push(name.to_string());
        self.num_classes = self.classes.len() as u32;
        self.num_classes - 1
    }
}

/// An opened dataset directory.
#[derive(Clone, Debug)]
pub struct Dataset {
    pub root: PathBuf,
    pub meta: DatasetMeta,
    pub train: Vec<PathBuf>,
    pub test: Vec<PathBuf>,
}

/// The `.sago` files of `dir`, sorted by name; empty if `dir` does not exist.
fn list_scenes(dir: &Path) -> Result<Vec<PathBuf>> {
    if !dir.exists() {
        return Ok(Vec::new());
    }
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).map_err(|e| Error::io(dir, "list", e))? {
        let e = e.map_err(|e| Error::io(dir, "list", e))?;
        let p = e.path();
        if p.extension().is_some_and(|x| x == "sago")
            && !p
                .file_name()
                .is_some_and(|n| n.to_string_lossy().starts_with('.'))
        {
            out.push(p);
        }
    }
    out.sort();
    Ok(out)
}

impl Dataset {
    /// Reads `dataset.json` and lists both splits.
    pub fn open(root: impl AsRef<Path>) -> Result<Dataset> {
        let root = root.as_ref().to_path_buf();
        let meta = DatasetMeta::read(&root)?;
        let train = list_scenes(&root.join("train"))?;
        let test = list_scenes(&root.join("test"))?;
        Ok(Dataset {
            root,
            meta,
            train,
            test,
        })
    }

    pub fn scenes(&self, split: Split) -> &[PathBuf] {
        match split {
            Split::Train => &self.train,
            Split::Test => &self.test,
        }
    }

    /// Opens scene `i` of `split` and checks it against the dataset's resolution and classes.
    pub fn open_scene(&self, split: Split, i: usize) -> Result<SceneFile> {
        let path = self.scenes(split).get(i).ok_or_else(|| Error::Missing {
            path: self.root.join(split.dir_name()),
            what: format!("scene {i} (the split has {})", self.scenes(split).len()),
        })?;
        let f = SceneFile::open(path)?;
        self.check_scene(&f)?;
        Ok(f)
    }

    /// Streams the scenes of `split`, each opened, verified and passed to `prepare` on a
    /// background thread one scene ahead of use (see [`crate::stream::SceneStream`]).
    pub fn stream<T: Send + 'static>(
        &self,
        split: Split,
        prepare: impl FnMut(&SceneFile) -> T + Send + 'static,
    ) -> crate::stream::SceneStream<T> {
        crate::stream::SceneStream::new(self.scenes(split).to_vec(), Default::default(), prepare)
    }

    /// Checks that a scene matches the dataset: resolution, class ids within C.
    pub fn check_scene(&self, f: &SceneFile) -> Result<()> {
        let [w, h] = self.meta.resolution;
        if (f.width(), f.height()) != (w, h) {
            return Err(Error::invalid(
                f.path(),
                "manifest.scene",
                "resolution",
                format!("{w}x{h} (from {DATASET_JSON})"),
                format!("{}x{}", f.width(), f.height()),
            ));
        }
        if let Some(classes) = f.instance_classes() {
            for (i, &c) in classes.iter().enumerate() {
                if c != UNKNOWN_CLASS && c >= self.meta.num_classes {
                    return Err(Error::invalid(
                        f.path(),
                        "instance_classes",
                        format!("instance {i}"),
                        format!(
                            "a class id below {} (from {DATASET_JSON})",
                            self.meta.num_classes
                        ),
                        c,
                    ));
                }
            }
        }
        Ok(())
    }
}
