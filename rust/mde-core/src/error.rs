use std::path::{Path, PathBuf};

/// Every failure names the file it concerns, so a user with 40k frames can find the bad one.
#[derive(Debug, thiserror::Error)]
pub enum CoreError {
    #[error("{path}: file not found")]
    NotFound { path: PathBuf },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// Malformed KITTI input: calibration, velodyne scan, PNG, split line.
    #[error("{path}: {msg}")]
    Format { path: PathBuf, msg: String },
    /// A shard that cannot be written or read back.
    #[error("{path}: {msg}")]
    Shard { path: PathBuf, msg: String },
    /// A file that differs from what its manifest promises (size, sha256, rows): corrupt,
    /// truncated, or replaced by another.
    #[error("{path}: {msg}")]
    Verify { path: PathBuf, msg: String },
    /// Bad arguments from the caller (sizes, modes).
    #[error("{0}")]
    Invalid(String),
    /// A failure that is no fault of the caller's input: a worker thread that panicked or
    /// stopped, a codec that refused its own output. Surfaces as a bug, with a traceback.
    #[error("{0}")]
    Internal(String),
}

pub type Result<T> = std::result::Result<T, CoreError>;

impl CoreError {
    pub fn io(path: &Path, source: std::io::Error) -> Self {
        if source.kind() == std::io::ErrorKind::NotFound {
            CoreError::NotFound {
                path: path.to_path_buf(),
            }
        } else if source.kind() == std::io::ErrorKind::InvalidData {
            // read_to_string on bytes that are not UTF-8: the file's content, not the machine
            CoreError::Format {
                path: path.to_path_buf(),
                msg: format!("not a text file mde can read ({source})"),
            }
        } else {
            CoreError::Io {
                path: path.to_path_buf(),
                source,
            }
        }
    }
    pub fn format(path: &Path, msg: impl Into<String>) -> Self {
        CoreError::Format {
            path: path.to_path_buf(),
            msg: msg.into(),
        }
    }
    /// The kind of the underlying OS error (`NotFound` for [`CoreError::NotFound`]), so
    /// callers can tell a missing file from a full disk or a permission problem.
    pub fn io_kind(&self) -> Option<std::io::ErrorKind> {
        match self {
            CoreError::NotFound { .. } => Some(std::io::ErrorKind::NotFound),
            CoreError::Io { source, .. } => Some(source.kind()),
            _ => None,
        }
    }
    pub fn verify(path: &Path, msg: impl Into<String>) -> Self {
        CoreError::Verify {
            path: path.to_path_buf(),
            msg: msg.into(),
        }
    }
    pub fn shard(path: &Path, msg: impl Into<String>) -> Self {
        CoreError::Shard {
            path: path.to_path_buf(),
            msg: msg.into(),
        }
    }
}
