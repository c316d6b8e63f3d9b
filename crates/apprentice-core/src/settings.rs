//! Strict parsing of optimiser settings objects, with the offending field named.

use serde::de::DeserializeOwned;

/// A setting that cannot be used, with the field it concerns (relative to the
/// settings object, e.g. `epsilon`; empty for the object itself).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {message}")]
pub struct SettingError {
    /// The offending field.
    pub field: String,
    /// What is wrong with it.
    pub message: String,
}

impl SettingError {
    /// An error about `field`.
    pub fn new(field: impl Into<String>, message: impl Into<String>) -> SettingError {
        SettingError {
            field: field.into(),
            message: message.into(),
        }
    }
}

/// The field a serde error concerns, given serde_path_to_error's path (`.` is
/// the root): its path, plus the key named by `missing field` / `unknown field`
/// messages, whose path is the parent object. Empty for the root itself.
pub fn serde_field(path: &str, message: &str) -> String {
    let named = ["missing field `", "unknown field `"]
        .iter()
        .find_map(|prefix| message.strip_prefix(prefix))
        .and_then(|rest| rest.split('`').next());
    let parent = if path == "." { "" } else { path };
    match named {
        Some(key) if !parent.ends_with(key) => {
            if parent.is_empty() {
                key.to_owned()
            } else {
                format!("{parent}.{key}")
            }
        }
        _ => parent.to_owned(),
    }
}

/// Deserializes `value` into `T`, naming the offending field on error.
pub fn from_value_strict<T: DeserializeOwned>(value: serde_json::Value) -> Result<T, SettingError> {
    serde_path_to_error::deserialize(value).map_err(|e| {
        let message = e.inner().to_string();
        SettingError::new(serde_field(&e.path().to_string(), &message), message)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, serde::Deserialize)]
    #[serde(deny_unknown_fields)]
    #[allow(dead_code)]
    struct Example {
        epsilon: f64,
        inner: Option<Vec<f64>>,
    }

    #[test]
    fn errors_name_fields() {
        let err =
            from_value_strict::<Example>(serde_json::json!({"epsilon": 1, "x": 2})).unwrap_err();
        assert_eq!(err.field, "x");
        let err = from_value_strict::<Example>(serde_json::json!({})).unwrap_err();
        assert_eq!(err.field, "epsilon");
        let err =
            from_value_strict::<Example>(serde_json::json!({"epsilon": 1, "inner": [1, "a"]}))
                .unwrap_err();
        assert_eq!(err.field, "inner[1]");
        assert_eq!(serde_field(".", "invalid type"), "");
    }
}
