//! What every optimiser shares, whatever its family: the box a run searches, the
//! data a run starts from, and the observations and pending points of
//! model-based optimisers. Nothing here knows any optimiser, so the optimiser
//! modules and the registry ([`crate::optimizer`]) all depend on this module and
//! never on each other.

use serde::{Deserialize, Serialize};

use crate::settings::SettingError;

/// Relative widening of the demonstrations' bounding box for optimisers that
/// search a box (10 % in all: 5 % of the width on each side).
pub const DEMONSTRATION_BOX_WIDENING: f64 = 0.10;

/// Where a run's start distribution comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StartFrom {
    /// The task's demonstrations.
    Demonstrations,
    /// The task's parameter bounds.
    Bounds,
}

/// An axis-aligned box in parameter space.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SearchBox {
    /// Lower corner.
    pub lower: Vec<f64>,
    /// Upper corner.
    pub upper: Vec<f64>,
}

impl SearchBox {
    /// The bounding box of `points`, widened by `widening` of its width in all
    /// (half on each side). A flat dimension gets a half-width of
    /// `widening / 2 · max(|value|, 1)` so the box never degenerates.
    pub fn around_points(points: &[Vec<f64>], widening: f64) -> Option<SearchBox> {
        let first = points.first()?;
        let mut lower = first.clone();
        let mut upper = first.clone();
        for point in &points[1..] {
            for (i, &v) in point.iter().enumerate() {
                lower[i] = lower[i].min(v);
                upper[i] = upper[i].max(v);
            }
        }
        for (lo, hi) in lower.iter_mut().zip(upper.iter_mut()) {
            let width = *hi - *lo;
            let half_extra = if width > 0.0 {
                widening / 2.0 * width
            } else {
                widening / 2.0 * lo.abs().max(1.0)
            };
            *lo -= half_extra;
            *hi += half_extra;
        }
        Some(SearchBox { lower, upper })
    }

    /// The centre of the box.
    pub fn centre(&self) -> Vec<f64> {
        self.lower
            .iter()
            .zip(&self.upper)
            .map(|(l, u)| (l + u) / 2.0)
            .collect()
    }
}

/// What a run may start from.
#[derive(Debug, Clone, Copy)]
pub struct StartData<'a> {
    /// Parameter dimension D.
    pub parameter_dim: usize,
    /// Context dimension C.
    pub context_dim: usize,
    /// The task's parameter bounds, if any.
    pub bounds: Option<&'a SearchBox>,
    /// The task's context bounds (empty boxes for C = 0).
    pub context_box: &'a SearchBox,
    /// The task's demonstrations as (context, weights).
    pub demonstrations: &'a [(Vec<f64>, Vec<f64>)],
    /// The requested start, if any (otherwise: explicit mean, demonstrations, bounds, zero).
    pub start_from: Option<StartFrom>,
    /// The run's seed (random features are drawn from it).
    pub seed: u64,
}

impl StartData<'_> {
    /// The box of optimisers that search one (`random`, `bo-ucb`): the task's
    /// bounds, else the demonstrations' bounding box widened by
    /// [`DEMONSTRATION_BOX_WIDENING`] (a requested `init` picks one).
    pub fn search_box(&self) -> Result<SearchBox, SettingError> {
        let weights: Vec<Vec<f64>> = self.demonstrations.iter().map(|(_, w)| w.clone()).collect();
        let from_demonstrations = || SearchBox::around_points(&weights, DEMONSTRATION_BOX_WIDENING);
        let search_box = match self.start_from {
                    Some(StartFrom::Bounds) => self
                        .bounds
                        .cloned()
                        .ok_or_else(|| SettingError::new("init", "the task has no parameter bounds"))?,
                    Some(StartFrom::Demonstrations) => from_demonstrations()
                        .ok_or_else(|| SettingError::new("init", "the task has no demonstrations"))?,
                    None => self.bounds.cloned().or_else(from_demonstrations).ok_or_else(|| {
                        SettingError::new(
                            "",
                            "this optimiser searches a box: it needs parameter bounds on the task or at least one demonstration",
                        )
                    })?,
                };
        Ok(search_box)
    }
}

/// One observation of a model-based optimiser: searched point x, context s, reward.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    /// Searched parameters (weights or latent point), length P.
    pub x: Vec<f64>,
    /// Context, length C.
    pub context: Vec<f64>,
    /// Observed reward.
    pub reward: f64,
}

/// A leased, untold trial: a kriging-believer fantasy for the next ask.
#[derive(Debug, Clone, PartialEq)]
pub struct Pending {
    /// Searched parameters, length P.
    pub x: Vec<f64>,
    /// Context, length C.
    pub context: Vec<f64>,
}

/// What a model-based policy query answers: the model's best point at a context.
#[derive(Debug, Clone, PartialEq)]
pub struct Greedy {
    /// The searched parameters.
    pub x: Vec<f64>,
    /// Predicted reward (e.g. the posterior mean), if the model predicts one.
    pub mean: Option<f64>,
    /// Its standard deviation, if the model has one.
    pub std: Option<f64>,
}

/// Index of the best-rewarded point among those whose context is nearest to
/// `context`; distances are per dimension scaled by `scale` (the context ranges).
/// Points are `(context, reward)`; ties within 1e-12 count as equally near.
pub fn best_at_nearest_context(
    points: &[(&[f64], f64)],
    context: &[f64],
    scale: &[f64],
) -> Option<usize> {
    let distance = |c: &[f64]| -> f64 {
        c.iter()
            .zip(context)
            .zip(scale)
            .map(|((a, b), s)| ((a - b) / s).powi(2))
            .sum::<f64>()
    };
    let nearest = points
        .iter()
        .map(|(c, _)| distance(c))
        .fold(f64::INFINITY, f64::min);
    points
        .iter()
        .enumerate()
        .filter(|(_, (c, _))| distance(c) <= nearest + 1e-12)
        .max_by(|(_, (_, a)), (_, (_, b))| a.total_cmp(b))
        .map(|(i, _)| i)
}
