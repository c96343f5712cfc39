//! The one error type of every reader and writer.
//!
//! Each variant names the file (`path`, the file name as given, or `<memory>` for bytes
//! read from a buffer) and where in it the problem is: a byte offset for binary data, a
//! line number (1-based) for text headers and ASCII bodies.

use std::path::PathBuf;

/// Where in a file a problem is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum At {
    Byte(u64),
    Line(usize),
}

impl std::fmt::Display for At {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            At::Byte(b) => write!(f, "byte {b}"),
            At::Line(l) => write!(f, "line {l}"),
        }
    }
}

/// Why a point-cloud file could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum IoError {
    /// (The cause is in the message, not in `source()`, so that error chains print it once.)
    #[error("{path}: {error}")]
    Io { path: PathBuf, error: std::io::Error },
    #[error("{path}: unknown point-cloud format (extension '{extension}', first bytes {magic:02x?}); known: .las .laz .pcd .ply .bin .npy")]
    UnknownFormat { path: PathBuf, extension: String, magic: Vec<u8> },
    #[error("{path}: {at}: truncated: {what} needs {needed} bytes, {available} left")]
    Truncated { path: PathBuf, at: At, what: String, needed: u64, available: u64 },
    #[error("{path}: {at}: bad header: {what}")]
    BadHeader { path: PathBuf, at: At, what: String },
    #[error("{path}: {at}: unknown header key '{key}'")]
    UnknownKey { path: PathBuf, at: At, key: String },
    #[error("{path}: {at}: {what}: header says {expected}, found {actual}")]
    CountMismatch { path: PathBuf, at: At, what: String, expected: u64, actual: u64 },
    #[error("{path}: {at}: unknown type '{name}'")]
    UnknownType { path: PathBuf, at: At, name: String },
    #[error("{path}: {at}: bad value '{token}' for {what}")]
    BadValue { path: PathBuf, at: At, what: String, token: String },
    #[error("{path}: {at}: header claims {claimed} {what}, but the file's {available} bytes can hold at most {max}")]
    ImplausibleCount { path: PathBuf, at: At, what: String, claimed: u64, available: u64, max: u64 },
    #[error("{path}: {at}: compressed data is corrupt: {what}")]
    Corrupt { path: PathBuf, at: At, what: String },
    #[error("{path}: unsupported: {what}")]
    Unsupported { path: PathBuf, what: String },
    #[error("{path}: no x/y/z: {what}")]
    NoPositions { path: PathBuf, what: String },
    #[error("{path}: LAS/LAZ: {error}")]
    Las { path: PathBuf, error: Box<las::Error> },
    #[error("{path}: cannot write: {what}")]
    Write { path: PathBuf, what: String },
    #[error("{path}: {error}")]
    Cloud { path: PathBuf, error: crate::cloud::CloudError },
}

impl IoError {
    /// The file the error is about.
    pub fn path(&self) -> &std::path::Path {
        match self {
            IoError::Io { path, .. }
            | IoError::UnknownFormat { path, .. }
            | IoError::Truncated { path, .. }
            | IoError::BadHeader { path, .. }
            | IoError::UnknownKey { path, .. }
            | IoError::CountMismatch { path, .. }
            | IoError::UnknownType { path, .. }
            | IoError::BadValue { path, .. }
            | IoError::ImplausibleCount { path, .. }
            | IoError::Corrupt { path, .. }
            | IoError::Unsupported { path, .. }
            | IoError::NoPositions { path, .. }
            | IoError::Las { path, .. }
            | IoError::Write { path, .. }
            | IoError::Cloud { path, .. } => path,
        }
    }
}
