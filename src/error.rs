//! Error types per domain and the one exit-code table (DESIGN.md §6).
//!
//! Messages say what was wrong, with the offending value, and the file last. Each domain has its
//! own enum; [`Error`] wraps them for `main`, which maps every error to an [`ExitCode`].

use std::path::PathBuf;

/// Process exit codes. This is the only place they are defined (DESIGN.md §6).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum ExitCode {
    /// Success.
    Ok = 0,
    /// Some tiles failed; listed in the manifest.
    Partial = 2,
    /// Usage or configuration error.
    Usage = 64,
    /// Bad input data.
    DataErr = 65,
    /// Input missing or unreadable.
    NoInput = 66,
    /// Internal error, or a mesh that fails validation.
    Software = 70,
    /// Cannot create the output.
    CantCreate = 73,
    /// I/O error (disk full, ...).
    IoErr = 74,
    /// Temporary failure: retry later (lock held, pre-empted).
    TempFail = 75,
    /// Interrupted by Ctrl-C.
    Interrupted = 130,
}

/// Errors from reading point files.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ReadError {
    /// The path does not exist.
    #[error("input not found: {}", path.display())]
    NotFound {
        /// The missing path.
        path: PathBuf,
    },
    /// The path is a directory.
    #[error("input is a directory, not a point file: {}", path.display())]
    IsDirectory {
        /// The path.
        path: PathBuf,
    },
    /// The file exists but cannot be opened (permissions, ...).
    #[error("cannot open input ({source}): {}", path.display())]
    Open {
        /// The path.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The magic bytes match no supported format.
    #[error("unrecognised file format (first bytes {magic:?}; expected LAS/LAZ, PLY or XYZ text): {}", path.display())]
    UnknownFormat {
        /// The path.
        path: PathBuf,
        /// The first bytes, for the message.
        magic: String,
    },
    /// The file is malformed.
    #[error("bad data: {what}: {}", path.display())]
    BadData {
        /// The path.
        path: PathBuf,
        /// What is wrong, with the value and the offset or record.
        what: String,
    },
    /// Fewer records than the header declares.
    #[error(
        "truncated: header declares {declared} records but only {available} are present \
         (use --allow-truncated to read the valid prefix): {}", path.display()
    )]
    Truncated {
        /// The path.
        path: PathBuf,
        /// Records the header declares.
        declared: u64,
        /// Records actually present.
        available: u64,
    },
    /// An I/O error while reading.
    #[error("I/O error while reading ({source}): {}", path.display())]
    Io {
        /// The path.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
}

impl ReadError {
    /// Exit code for this error.
    pub fn exit_code(&self) -> ExitCode {
        match self {
            ReadError::NotFound { .. } | ReadError::IsDirectory { .. } | ReadError::Open { .. } => ExitCode::NoInput,
            ReadError::UnknownFormat { .. } | ReadError::BadData { .. } | ReadError::Truncated { .. } => ExitCode::DataErr,
            ReadError::Io { .. } => ExitCode::IoErr,
        }
    }

    pub(crate) fn bad(path: &std::path::Path, what: impl Into<String>) -> Self {
        ReadError::BadData { path: path.to_path_buf(), what: what.into() }
    }
}

/// Errors from writing outputs.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum WriteError {
    /// The output (or its temporary file) cannot be created.
    #[error("cannot create output ({source}): {}", path.display())]
    Create {
        /// The path.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// Writing failed (disk full, ...); the previous output, if any, is untouched.
    #[error("I/O error while writing ({source}); the previous output is untouched: {}", path.display())]
    Io {
        /// The path.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The mesh does not fit the PLY layout chosen (uint indices).
    #[error("mesh too large for uint indices: {count} vertices: {}", path.display())]
    TooLarge {
        /// The path.
        path: PathBuf,
        /// Vertex count.
        count: u64,
    },
}

impl WriteError {
    /// Exit code for this error.
    pub fn exit_code(&self) -> ExitCode {
        match self {
            WriteError::Create { .. } => ExitCode::CantCreate,
            WriteError::Io { .. } => ExitCode::IoErr,
            WriteError::TooLarge { .. } => ExitCode::Software,
        }
    }
}

/// Errors in configuration or usage.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ConfigError {
    /// The config file cannot be read.
    #[error("cannot read config file ({source}): {}", path.display())]
    Read {
        /// The path.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The config file does not parse (unknown keys included).
    #[error("invalid config: {message}: {}", path.display())]
    Parse {
        /// The path.
        path: PathBuf,
        /// The parser's message (names the key).
        message: String,
    },
    /// A setting has an invalid value.
    #[error("invalid setting {key} = {value}: {reason}")]
    Invalid {
        /// The key, e.g. `tiling.tile_size`.
        key: String,
        /// The value given.
        value: String,
        /// Why it is invalid.
        reason: String,
    },
    /// The command is not available yet.
    #[error("{0}")]
    Unsupported(String),
}

/// Errors while meshing or validating meshes.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum MeshError {
    /// The mesh failed validation.
    #[error("mesh failed validation: {summary}")]
    Invalid {
        /// What failed, with offending ids.
        summary: String,
    },
    /// A mesh file does not exist (exit 66, as a missing scan).
    #[error("mesh not found: {}", path.display())]
    NotFound {
        /// The path.
        path: PathBuf,
    },
    /// A mesh file could not be parsed.
    #[error("cannot read mesh: {what}: {}", path.display())]
    Read {
        /// The path.
        path: PathBuf,
        /// What is wrong.
        what: String,
    },
    /// The occupancy function failed.
    #[error("occupancy evaluation failed: {0}")]
    Occupancy(String),
    /// Too many evaluations (runaway growth).
    #[error("evaluation cap of {cap} lattice points reached (runaway region growth)")]
    EvaluationCap {
        /// The cap.
        cap: u64,
    },
}

/// Errors of the network, its weights and training.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ModelError {
    /// A weights file does not match the model.
    #[error("weights do not match the model: {what}: {}", path.display())]
    Mismatch {
        /// The path.
        path: PathBuf,
        /// First mismatched tensor and both shapes.
        what: String,
    },
    /// A weights file does not exist (exit 66).
    #[error("weights not found: {}", path.display())]
    NotFound {
        /// The path.
        path: PathBuf,
    },
    /// A weights file cannot be read.
    #[error("cannot read weights ({what}): {}", path.display())]
    Read {
        /// The path.
        path: PathBuf,
        /// What is wrong.
        what: String,
    },
    /// Any other model failure.
    #[error("model error: {0}")]
    Other(String),
}

/// The crate-level error: one variant per domain.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// Reading input.
    #[error(transparent)]
    Read(#[from] ReadError),
    /// Writing output.
    #[error(transparent)]
    Write(#[from] WriteError),
    /// Configuration or usage.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// Meshing or validation.
    #[error(transparent)]
    Mesh(#[from] MeshError),
    /// Model and weights.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// Interrupted by the user.
    #[error("interrupted")]
    Interrupted,
    /// SIGTERM (a scheduler's pre-emption): stopped cleanly, finished tiles kept.
    #[error("terminated (SIGTERM): stopped cleanly, finished tiles are kept; rerun the same command to resume")]
    Preempted,
    /// Some tiles failed or were not run; the mesh was not written.
    #[error(
        "{failed} of {tiles} tiles failed or did not run ({first}); listed in {}; the mesh was not written — rerun to retry them, or pass --allow-partial to mesh the rest with holes",
        manifest.display()
    )]
    Partial {
        /// Tiles not done.
        failed: usize,
        /// Tiles in the plan.
        tiles: usize,
        /// The first few, with their errors.
        first: String,
        /// The manifest listing them.
        manifest: PathBuf,
    },
    /// Another run holds the work directory: retry later.
    #[error("work directory is in use by {holder} (lock file {}); retry when it has finished", path.display())]
    Locked {
        /// The lock file.
        path: PathBuf,
        /// Who holds it (pid and host).
        holder: String,
    },
}

impl Error {
    /// Exit code for this error (DESIGN.md §6).
    pub fn exit_code(&self) -> ExitCode {
        match self {
            Error::Read(e) => e.exit_code(),
            Error::Write(e) => e.exit_code(),
            // A capability this build does not have yet is not the user's mistake.
            Error::Config(ConfigError::Unsupported(_)) => ExitCode::Software,
            Error::Config(_) => ExitCode::Usage,
            Error::Mesh(MeshError::NotFound { .. }) | Error::Model(ModelError::NotFound { .. }) => ExitCode::NoInput,
            Error::Mesh(MeshError::Read { .. }) => ExitCode::DataErr,
            Error::Mesh(_) => ExitCode::Software,
            Error::Model(ModelError::Read { .. } | ModelError::Mismatch { .. }) => ExitCode::DataErr,
            Error::Model(_) => ExitCode::Software,
            Error::Interrupted => ExitCode::Interrupted,
            Error::Locked { .. } | Error::Preempted => ExitCode::TempFail,
            Error::Partial { .. } => ExitCode::Partial,
        }
    }
}

/// Crate result alias.
pub type Result<T, E = Error> = std::result::Result<T, E>;
