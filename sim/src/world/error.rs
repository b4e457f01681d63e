//! The one error type of the world: a refused scene (naming the field) or a refused
//! operation.

/// Why a scene was refused or an operation on the world failed.
#[derive(Debug, thiserror::Error)]
pub enum WorldError {
    /// A field of a scene (file or code) is out of range or inconsistent.
    #[error("scene: `{field}`: {why}")]
    Invalid { field: String, why: String },
    /// The scene file (or a description it names) cannot be read.
    #[error("scene file {path}: cannot read: {why}")]
    Io { path: String, why: String },
    /// The scene file is larger than [`super::file::MAX_SCENE_FILE_BYTES`].
    #[error("scene file {path}: {bytes} bytes, at most {limit} allowed")]
    TooLarge {
        path: String,
        bytes: u64,
        limit: u64,
    },
    /// The scene file is not valid TOML or has unknown/missing fields.
    #[error("scene file {path}: {why}")]
    Toml { path: String, why: String },
    /// An object index that does not exist.
    #[error("no object {index} (the world has {count})")]
    NoSuchObject { index: usize, count: usize },
    /// `grasp` while already holding an object.
    #[error("already holding object {0}")]
    AlreadyGrasping(usize),
    /// `grasp` of an object that is not between the fingers.
    #[error("object {0} is not between the fingers")]
    NotBetweenFingers(usize),
}

pub(crate) fn invalid(field: impl Into<String>, why: impl Into<String>) -> WorldError {
    WorldError::Invalid {
        field: field.into(),
        why: why.into(),
    }
}
