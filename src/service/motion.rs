//! Between a task's encoding and `core::primitives`: encode uploaded
//! trajectories, decode weights into trajectories.

use std::future::Future;

use super::{App, ServiceResult};
use crate::api::{Encoding, Task};
use crate::core::latent::{TrajectoryCodec, WeightLayout};
use crate::core::primitives::{Dmp, PrimitiveError, Promp};
use crate::store;

/// A demonstration trajectory encoded by the task's primitive.
pub(super) struct Encoded {
    /// The weights (length D).
    pub weights: Vec<f64>,
    /// DMP start (first point of the trajectory).
    pub start: Option<Vec<f64>>,
    /// DMP goal (last point of the trajectory).
    pub goal: Option<Vec<f64>>,
}

/// The DMP of a `dmp` encoding, with defaults resolved.
fn dmp_of(encoding: &Encoding) -> Option<Dmp> {
    match encoding {
        Encoding::Dmp {
            basis,
            alpha,
            beta,
            alpha_z,
            scale_amplitude,
            ..
        } => Some(Dmp {
            n_basis: *basis as usize,
            alpha: *alpha,
            beta: beta.unwrap_or(Dmp::default_beta(*alpha)),
            alpha_z: alpha_z.unwrap_or(Dmp::default_alpha_z(*alpha)),
            scale_amplitude: *scale_amplitude,
        }),
        _ => None,
    }
}

/// What the task's weights parameterize, for the latent kinds that depend on it.
pub(super) fn weight_layout(task: &Task) -> WeightLayout {
    match (&task.encoding, dmp_of(&task.encoding), &task.trajectory) {
        (_, Some(dmp), Some(shape)) => WeightLayout::Dmp {
            dmp,
            dof: shape.dof as usize,
        },
        (Encoding::Promp { .. }, ..) => WeightLayout::Other("promp"),
        (Encoding::Raw { .. }, ..) => WeightLayout::Other("raw"),
        (Encoding::Dmp { .. }, ..) => unreachable!("dmp tasks have a trajectory shape"),
    }
}

/// Encodes a trajectory of a `promp` or `dmp` task (`raw` tasks take weights only).
pub(super) fn encode(task: &Task, trajectory: &[Vec<f64>]) -> Result<Encoded, PrimitiveError> {
    let dt = task.trajectory.as_ref().map_or(1.0, |t| t.dt);
    match &task.encoding {
        Encoding::Promp { basis } => Ok(Encoded {
            weights: Promp {
                n_basis: *basis as usize,
            }
            .encode(trajectory)?,
            start: None,
            goal: None,
        }),
        encoding @ Encoding::Dmp { .. } => {
            let dmp = dmp_of(encoding).expect("a dmp encoding has a DMP");
            let encoded = dmp.encode(trajectory, dt)?;
            Ok(Encoded {
                weights: encoded.weights,
                start: Some(encoded.start),
                goal: Some(encoded.goal),
            })
        }
        Encoding::Raw { .. } => Ok(Encoded {
            weights: Vec::new(),
            start: None,
            goal: None,
        }),
    }
}

/// The codec between a task's trajectories and weights that trajectory latent
/// kinds decode through: the ProMP basis, or the DMP with the start and goal
/// its decoding uses (the task's, else the demonstrations' mean; see
/// [`App::trajectory_of`]). `None` for `raw` tasks and for DMP tasks with
/// neither. `mean_start_goal` reads the demonstrations' mean start and goal;
/// it is called only for a DMP task without a fixed start or goal, so ProMP
/// and fixed-DMP tasks touch no connection.
pub(super) async fn trajectory_codec<Read, Reading>(
    task: &Task,
    mean_start_goal: Read,
) -> ServiceResult<Option<TrajectoryCodec>>
where
    Read: FnOnce() -> Reading,
    Reading: Future<Output = ServiceResult<Option<(Vec<f64>, Vec<f64>)>>>,
{
    let dt = task.trajectory.as_ref().map_or(1.0, |t| t.dt);
    Ok(match &task.encoding {
        Encoding::Promp { basis } => Some(TrajectoryCodec::Promp {
            promp: Promp {
                n_basis: *basis as usize,
            },
        }),
        encoding @ Encoding::Dmp { start, goal, .. } => {
            let dmp = dmp_of(encoding).expect("a dmp encoding has a DMP");
            let demonstrated = if start.is_none() || goal.is_none() {
                mean_start_goal().await?
            } else {
                None
            };
            let start = start
                .clone()
                .or_else(|| demonstrated.as_ref().map(|d| d.0.clone()));
            let goal = goal
                .clone()
                .or_else(|| demonstrated.as_ref().map(|d| d.1.clone()));
            match (start, goal) {
                (Some(start), Some(goal)) => Some(TrajectoryCodec::Dmp {
                    dmp,
                    dt,
                    start,
                    goal,
                }),
                _ => None,
            }
        }
        Encoding::Raw { .. } => None,
    })
}

impl App {
    /// The task's trajectory codec, or `None` for `raw` tasks, tasks without a
    /// trajectory shape and DMP tasks that have neither a fixed start/goal nor
    /// demonstrations (reads the demonstrations' mean start/goal only when the
    /// task needs it).
    pub(super) async fn codec_of(&self, task: &Task) -> ServiceResult<Option<TrajectoryCodec>> {
        if task.trajectory.is_none() {
            return Ok(None);
        }
        let read = || async {
            let mut conn = self.store.read().await?;
            Ok(store::demonstrations::mean_start_goal(&mut conn, task.id, i64::MAX).await?)
        };
        trajectory_codec(task, read).await
    }

    /// The trajectory that `weights` decode to for `task`, or `None` when the
    /// task has no codec ([`App::codec_of`]).
    pub(super) async fn trajectory_of(
        &self,
        task: &Task,
        weights: &[f64],
    ) -> ServiceResult<Option<Vec<Vec<f64>>>> {
        match self.codec_of(task).await? {
            Some(codec) => decode_trajectory(task, &codec, weights).map(Some),
            None => Ok(None),
        }
    }
}

/// The trajectory `weights` decode to through `codec` at the task's shape.
pub(super) fn decode_trajectory(
    task: &Task,
    codec: &TrajectoryCodec,
    weights: &[f64],
) -> ServiceResult<Vec<Vec<f64>>> {
    let Some(shape) = task.trajectory.as_ref() else {
        return Err(super::ServiceError::Internal(format!(
            "task {} has no trajectory shape to decode at",
            task.id
        )));
    };
    // Weights are validated against the task before they are stored, so a
    // decoding failure here is a broken invariant, not a client error.
    codec
        .trajectory(weights, shape.dof as usize, shape.steps as usize)
        .map_err(|e| {
            super::ServiceError::Internal(format!(
                "stored weights of task {} do not decode: {e}",
                task.id
            ))
        })
}
