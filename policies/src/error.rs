//! The library's error type: candle errors plus the checkpoint and configuration failures a
//! caller must be able to tell apart.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(transparent)]
    Candle(#[from] candle_core::Error),

    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },

    #[error("{path}: invalid JSON: {source}")]
    Json {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },

    /// A checkpoint that does not fit the model it is loaded into.
    #[error("checkpoint {file}: {message}")]
    Checkpoint { file: PathBuf, message: String },

    /// Inputs or a configuration that the model cannot use.
    #[error("invalid {what}: {message}")]
    Invalid { what: &'static str, message: String },
}

pub type Result<T> = std::result::Result<T, Error>;

pub(crate) fn invalid(what: &'static str, message: impl Into<String>) -> Error {
    Error::Invalid { what, message: message.into() }
}
