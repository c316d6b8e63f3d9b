//! The spaces runs search: the task's weights directly, or the latent space of a
//! ready model, which decodes each searched point (with the context) into weights.

use std::sync::Arc;

use super::models::StoredModel;
use super::{ServiceError, ServiceResult};

/// The space a run searches: the task's weights, or a model's latent space.
#[derive(Debug, Clone)]
pub(super) enum RunSpace {
    /// The D weights directly.
    Weights,
    /// The latent space of a ready model; asks decode (x, s) into weights.
    Latent(Arc<StoredModel>),
}

impl RunSpace {
    /// The (latent, weights) of a searched point at a context.
    pub fn weights_of(
        &self,
        x: Vec<f64>,
        context: &[f64],
    ) -> ServiceResult<(Option<Vec<f64>>, Vec<f64>)> {
        match self {
            RunSpace::Weights => Ok((None, x)),
            RunSpace::Latent(stored) => {
                let decoded = stored.model.decode(&x, context).map_err(|e| {
                    ServiceError::Internal(format!("a latent point does not decode: {e}"))
                })?;
                Ok((Some(x), decoded.mean))
            }
        }
    }
}
