//! The one error type of planning: a scene that cannot be planned, naming what was wrong.

/// Why a scene was refused. Every variant names the offending field (`objects[2].box_size_mm`,
/// `hand.sensors[1].half_angle_deg`, ...) so a person can fix the file.
#[derive(Debug, thiserror::Error)]
pub enum SceneError {
    /// A field has a value outside its allowed range, or is not finite.
    #[error("{field}: {problem}")]
    Invalid {
        /// Path of the field, e.g. `objects[1].candidates[0].jaw_opening_mm`.
        field: String,
        /// What is wrong with it.
        problem: String,
    },
    /// A list holds more entries than the planner accepts.
    #[error("{field}: {count} entries; at most {max} are accepted")]
    TooMany {
        /// Path of the list.
        field: String,
        /// Entries found.
        count: usize,
        /// The limit.
        max: usize,
    },
}

impl SceneError {
    /// Shorthand for [`SceneError::Invalid`].
    pub fn invalid(field: impl Into<String>, problem: impl Into<String>) -> Self {
        Self::Invalid {
            field: field.into(),
            problem: problem.into(),
        }
    }
}

/// Checks `lo <= value <= hi` and finiteness; the field path is built only on failure.
pub(crate) fn check_range(
    field: impl FnOnce() -> String,
    value: f64,
    lo: f64,
    hi: f64,
    unit: &str,
) -> Result<(), SceneError> {
    if !value.is_finite() {
        return Err(SceneError::invalid(
            field(),
            format!("{value} is not a finite number"),
        ));
    }
    if value < lo || value > hi {
        return Err(SceneError::invalid(
            field(),
            format!("{value} {unit} is outside the accepted range [{lo}, {hi}] {unit}"),
        ));
    }
    Ok(())
}

/// Like [`check_range`] but the lower bound is excluded (`lo < value <= hi`).
pub(crate) fn check_positive(
    field: impl FnOnce() -> String,
    value: f64,
    hi: f64,
    unit: &str,
) -> Result<(), SceneError> {
    if !value.is_finite() {
        return Err(SceneError::invalid(
            field(),
            format!("{value} is not a finite number"),
        ));
    }
    if value <= 0.0 || value > hi {
        return Err(SceneError::invalid(
            field(),
            format!("{value} {unit} must be greater than 0 and at most {hi} {unit}"),
        ));
    }
    Ok(())
}

/// Checks a count against its bound.
pub(crate) fn check_count(
    field: impl FnOnce() -> String,
    count: usize,
    max: usize,
) -> Result<(), SceneError> {
    if count > max {
        return Err(SceneError::TooMany {
            field: field(),
            count,
            max,
        });
    }
    Ok(())
}

/// Maximum length of a name (object, candidate, region, sensor, container) in bytes.
pub const MAX_NAME_BYTES: usize = 64;

/// Checks a name: non-empty, at most [`MAX_NAME_BYTES`], no control characters.
pub(crate) fn check_name(field: impl FnOnce() -> String, name: &str) -> Result<(), SceneError> {
    if name.is_empty() {
        return Err(SceneError::invalid(field(), "must not be empty"));
    }
    if name.len() > MAX_NAME_BYTES {
        return Err(SceneError::invalid(
            field(),
            format!(
                "{} bytes; at most {MAX_NAME_BYTES} are accepted",
                name.len()
            ),
        ));
    }
    if name.chars().any(char::is_control) {
        return Err(SceneError::invalid(field(), "contains control characters"));
    }
    Ok(())
}
