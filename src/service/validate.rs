//! Field-level validation helpers: collect every problem, then fail once.

use super::{ServiceError, ServiceResult};
use crate::api::{ContextDim, FieldError};

/// Collects validation errors with the fields they concern; a field that is
/// too large (see [`FieldErrors::too_large`]) makes the whole error a 413.
#[derive(Debug, Default)]
pub struct FieldErrors(Vec<FieldError>, bool);

impl FieldErrors {
    /// Records a problem with `field`.
    pub fn push(&mut self, field: impl Into<String>, message: impl Into<String>) {
        self.0.push(FieldError {
            field: field.into(),
            message: message.into(),
        });
    }

    /// Records a field over a size limit: the error becomes
    /// [`ServiceError::TooLarge`].
    pub fn too_large(&mut self, field: impl Into<String>, message: impl Into<String>) {
        self.1 = true;
        self.push(field, message);
    }

    /// True when nothing was recorded.
    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    /// `Ok(())` when nothing was recorded, else a validation error with every problem.
    pub fn into_result(self) -> ServiceResult<()> {
        if self.0.is_empty() {
            Ok(())
        } else if self.1 {
            Err(ServiceError::TooLarge(self.0))
        } else {
            Err(ServiceError::Validation(self.0))
        }
    }

    /// Checks that `values` has `expected` entries, all finite.
    pub fn vector(&mut self, field: &str, values: &[f64], expected: usize) {
        if values.len() != expected {
            self.push(
                field,
                format!("has {} values, expected {expected}", values.len()),
            );
            return;
        }
        self.finite(field, values);
    }

    /// Checks that every entry of `values` is finite.
    pub fn finite(&mut self, field: &str, values: &[f64]) {
        for (i, v) in values.iter().enumerate() {
            if !v.is_finite() {
                self.push(format!("{field}[{i}]"), "must be a finite number");
            }
        }
    }

    /// Checks a context vector against the task's context dimensions.
    pub fn context(&mut self, field: &str, values: &[f64], dims: &[ContextDim]) {
        let before = self.0.len();
        self.vector(field, values, dims.len());
        if self.0.len() > before {
            return;
        }
        for (i, (v, dim)) in values.iter().zip(dims).enumerate() {
            if *v < dim.lower || *v > dim.upper {
                self.push(
                    format!("{field}[{i}]"),
                    format!(
                        "{} = {v} is outside [{}, {}]",
                        dim.name, dim.lower, dim.upper
                    ),
                );
            }
        }
    }

    /// Checks an optional free text's length.
    pub fn text(&mut self, field: &str, value: Option<&str>, max_chars: usize) {
        if let Some(text) = value {
            if text.chars().count() > max_chars {
                self.push(field, format!("is longer than {max_chars} characters"));
            }
        }
    }
}
