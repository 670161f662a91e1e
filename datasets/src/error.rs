//! Typed errors. Every error names the file it concerns and, where it applies, the section or
//! field and what was expected, so that a user can find the problem without a debugger.

use std::path::{Path, PathBuf};

/// Result type of this crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Any error raised while reading, writing, validating or importing data.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The operating system refused an operation on `path`.
    #[error("{}: {op}: {source}", .path.display())]
    Io {
        path: PathBuf,
        op: &'static str,
        #[source]
        source: std::io::Error,
    },
    /// The file does not start with the container magic.
    #[error("{}: header: bad magic: expected {expected:?}, found {found:?}", .path.display())]
    BadMagic {
        path: PathBuf,
        expected: [u8; 8],
        found: Vec<u8>,
    },
    /// The container version is not one this reader knows.
    #[error("{}: header: unknown version {found} (this reader knows versions {min}..={max})", .path.display())]
    UnknownVersion {
        path: PathBuf,
        found: u32,
        /// Oldest version this reader knows.
        min: u32,
        /// Newest version this reader knows.
        max: u32,
    },
    /// The file ends before a region that the header or manifest points at.
    #[error("{}: {what}: truncated: needs bytes {start}..{end}, file has {len} bytes", .path.display())]
    Truncated {
        path: PathBuf,
        what: String,
        start: u64,
        end: u64,
        len: u64,
    },
    /// A stored checksum does not match the bytes.
    #[error("{}: {section}: checksum mismatch: stored crc32 {stored:08x}, computed {computed:08x}", .path.display())]
    Checksum {
        path: PathBuf,
        section: String,
        stored: u32,
        computed: u32,
    },
    /// Two sections (or a section and the header / manifest) share bytes.
    #[error("{}: sections {first} ({first_start}..{first_end}) and {second} ({second_start}..{second_end}) overlap", .path.display())]
    Overlap {
        path: PathBuf,
        first: String,
        first_start: u64,
        first_end: u64,
        second: String,
        second_start: u64,
        second_end: u64,
    },
    /// The manifest is not valid JSON of the expected shape.
    #[error("{}: manifest: {message}", .path.display())]
    Manifest { path: PathBuf, message: String },
    /// A field holds a value outside what the format allows.
    #[error("{}: {section}: {field}: expected {expected}, found {found}", .path.display())]
    Invalid {
        path: PathBuf,
        section: String,
        field: String,
        expected: String,
        found: String,
    },
    /// A required file of an import source is absent.
    #[error("{}: missing {what}", .path.display())]
    Missing { path: PathBuf, what: String },
    /// Frames of an import source point at image files that do not exist.
    #[error("{}: {} of {total} frames have no image file (use --skip-missing to import the rest): {}", .path.display(), .missing.len(), .missing.join(", "))]
    MissingFrames {
        path: PathBuf,
        total: usize,
        missing: Vec<String>,
    },
    /// An image could not be decoded or encoded.
    #[error("{}: image: {message}", .path.display())]
    Image { path: PathBuf, message: String },
    /// A file that must be parsed (JSON, COLMAP text/binary, …) is malformed.
    #[error("{}: {what}: {message}", .path.display())]
    Parse {
        path: PathBuf,
        what: String,
        message: String,
    },
}

impl Error {
    pub(crate) fn io(path: &Path, op: &'static str, source: std::io::Error) -> Self {
        Error::Io {
            path: path.to_path_buf(),
            op,
            source,
        }
    }

    pub(crate) fn invalid(
        path: &Path,
        section: impl Into<String>,
        field: impl Into<String>,
        expected: impl Into<String>,
        found: impl ToString,
    ) -> Self {
        Error::Invalid {
            path: path.to_path_buf(),
            section: section.into(),
            field: field.into(),
            expected: expected.into(),
            found: found.to_string(),
        }
    }

    pub(crate) fn parse(path: &Path, what: impl Into<String>, message: impl ToString) -> Self {
        Error::Parse {
            path: path.to_path_buf(),
            what: what.into(),
            message: message.to_string(),
        }
    }

    pub(crate) fn image(path: &Path, message: impl ToString) -> Self {
        Error::Image {
            path: path.to_path_buf(),
            message: message.to_string(),
        }
    }

    /// The file this error concerns.
    pub fn path(&self) -> &Path {
        match self {
            Error::Io { path, .. }
            | Error::BadMagic { path, .. }
            | Error::UnknownVersion { path, .. }
            | Error::Truncated { path, .. }
            | Error::Checksum { path, .. }
            | Error::Overlap { path, .. }
            | Error::Manifest { path, .. }
            | Error::Invalid { path, .. }
            | Error::Missing { path, .. }
            | Error::MissingFrames { path, .. }
            | Error::Image { path, .. }
            | Error::Parse { path, .. } => path,
        }
    }
}
