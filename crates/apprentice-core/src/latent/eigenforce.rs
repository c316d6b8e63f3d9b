//! The dynamic motion library ("eigenforces") of a DMP task, in closed form.
//!
//! Each demonstration's forcing term per dof, sampled at T = `samples` evenly
//! spaced times (`Dmp::forcing_basis`, f = Φw before the amplitude factor), is
//! a block of one row of a matrix X; the thin SVD X = U Σ Vᵀ gives orthonormal
//! eigenforces (rows of Vᵀ, by decreasing singular value) and the
//! demonstrations' library weights W = UΣ = XV. A `joint` library is one SVD
//! over all dofs concatenated, `independent` one per dof, `groups` one per
//! group of dofs. `latent_dim` is the total number of library weights, split
//! equally between the groups (so it must be a multiple of their number):
//! comparisons at equal `latent_dim` are at equal weight count.
//!
//! With `center` the mean forcing term is subtracted first (kept as the
//! scaler's mean weights) and library weight 0 decodes to the mean motion.
//!
//! Decoding maps library weights c to the forcing term f = Σ cᵢvᵢ (+ the mean)
//! and projects f onto the DMP basis per dof by least squares, w = Φ⁺f; the
//! eigenforces lie in the span of the basis (they are combinations of rows of
//! X), so the projection is exact up to rounding, and the decoded weights are
//! the task's own DMP weights: every optimiser and worker runs unchanged, and
//! start and goal come from the task as for any DMP run. Encoding is the
//! projection c = Vᵀ(Φw − mean), in weight space c = Eᵀ(w − w̄) with the
//! encoder rows E = (I ⊗ Φᵀ)V.

use std::sync::Arc;

use faer::linalg::solvers::SolveLstsq;
use faer::Mat;
use rand::RngCore;
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

use super::{
    tagged, untagged, Family, FitShape, FitStep, FittedLatent, KindFit, LatentError, LatentKind,
    ModelSettings, Scaler, Spectrum, Training, WeightLayout,
};
use crate::budget::{Cost, StepKind};
use crate::primitives::Dmp;
use crate::settings::{from_value_strict, SettingError};

/// The `eigenforce` kind.
pub(super) struct EigenforceFamily;

/// The tag of an eigenforce body in the stored state.
const TAG: &str = "eigenforce";
/// Default forcing samples per dof (the thesis' T = 100).
const DEFAULT_SAMPLES: usize = 100;
/// Largest accepted `samples`.
const MAX_SAMPLES: usize = 10_000;

/// How the dofs are split into libraries (the Model JSON's `structure`):
/// `"joint"`, `"independent"` or `{"groups": [[0, 1], [2, 3]]}`.
#[derive(Debug, Clone, PartialEq)]
pub(super) enum Structure {
    /// One SVD over all dofs concatenated.
    Joint,
    /// One SVD per dof.
    Independent,
    /// One SVD per group; every dof in exactly one group.
    Groups(Vec<Vec<usize>>),
}

impl Structure {
    /// The groups of dofs, in latent order.
    fn groups(&self, dof: usize) -> Vec<Vec<usize>> {
        match self {
            Structure::Joint => vec![(0..dof).collect()],
            Structure::Independent => (0..dof).map(|d| vec![d]).collect(),
            Structure::Groups(groups) => groups.clone(),
        }
    }

    /// Checks explicit groups against `dof`: non-empty, in range, disjoint and
    /// covering every dof (an uncovered dof would have no forcing term).
    fn check(&self, dof: usize) -> Result<(), SettingError> {
        let Structure::Groups(groups) = self else {
            return Ok(());
        };
        if groups.is_empty() {
            return Err(SettingError::new(
                "structure.groups",
                "must list at least one group",
            ));
        }
        let mut owner: Vec<Option<usize>> = vec![None; dof];
        for (g, group) in groups.iter().enumerate() {
            if group.is_empty() {
                return Err(SettingError::new(
                    format!("structure.groups[{g}]"),
                    "is empty; every group needs at least one dof",
                ));
            }
            for (j, &d) in group.iter().enumerate() {
                let field = format!("structure.groups[{g}][{j}]");
                if d >= dof {
                    return Err(SettingError::new(
                        field,
                        format!("dof {d} is out of range: the task has {dof} dofs"),
                    ));
                }
                if let Some(first) = owner[d] {
                    return Err(SettingError::new(
                        field,
                        format!("dof {d} is already in group {first}; groups must not overlap"),
                    ));
                }
                owner[d] = Some(g);
            }
        }
        if let Some(d) = owner.iter().position(Option::is_none) {
            return Err(SettingError::new(
                "structure.groups",
                format!("dof {d} is in no group; the groups must cover every dof"),
            ));
        }
        Ok(())
    }
}

impl Serialize for Structure {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeMap;
        match self {
            Structure::Joint => serializer.serialize_str("joint"),
            Structure::Independent => serializer.serialize_str("independent"),
            Structure::Groups(groups) => {
                let mut map = serializer.serialize_map(Some(1))?;
                map.serialize_entry("groups", groups)?;
                map.end()
            }
        }
    }
}

impl<'de> Deserialize<'de> for Structure {
    fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        use serde::de::Error;
        const EXPECTED: &str =
            "expected \"joint\", \"independent\" or {\"groups\": [[dof, ...], ...]}";
        match Value::deserialize(deserializer)? {
            Value::String(name) if name == "joint" => Ok(Structure::Joint),
            Value::String(name) if name == "independent" => Ok(Structure::Independent),
            Value::Object(mut map) if map.len() == 1 && map.contains_key("groups") => {
                serde_json::from_value(map.remove("groups").expect("checked key"))
                    .map(Structure::Groups)
                    .map_err(|e| D::Error::custom(format!("groups: {e}")))
            }
            other => Err(D::Error::custom(format!("{EXPECTED}, got {other}"))),
        }
    }
}

/// The resolved settings of an eigenforce model, as stored: the request's
/// options with defaults, and the task's DMP and dof count the library needs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct EigenforceSettings {
    kind: LatentKind,
    /// Total library weights, split equally between the groups.
    latent_dim: usize,
    structure: Structure,
    /// Forcing samples per dof (T).
    samples: usize,
    /// Subtract the mean forcing term before the SVD.
    center: bool,
    /// The task's DMP.
    dmp: Dmp,
    /// The task's degrees of freedom.
    dof: usize,
}

impl EigenforceSettings {
    /// Components per group.
    fn per_group(&self) -> usize {
        self.latent_dim / self.structure.groups(self.dof).len()
    }
}

/// The request options of the kind (every other `NewModel` field is refused).
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Request {
    #[serde(default)]
    structure: Option<Structure>,
    #[serde(default)]
    samples: Option<usize>,
    #[serde(default)]
    center: Option<bool>,
}

impl Family for EigenforceFamily {
    fn has_encoder(&self) -> bool {
        true
    }

    fn needs_context(&self) -> bool {
        false
    }

    fn resolve(
        &self,
        kind: LatentKind,
        latent_dim: usize,
        options: &Map<String, Value>,
        layout: &WeightLayout,
    ) -> Result<Map<String, Value>, SettingError> {
        let request: Request = from_value_strict(Value::Object(options.clone()))?;
        let (dmp, dof) = match layout {
            WeightLayout::Dmp { dmp, dof } => (dmp, dof),
            WeightLayout::Other(name) => {
                return Err(SettingError::new(
                    "kind",
                    format!("{kind} needs a dmp task (a library of forcing terms); this task's encoding is {name}"),
                ))
            }
        };
        let settings = EigenforceSettings {
            kind,
            latent_dim,
            structure: request.structure.unwrap_or(Structure::Joint),
            samples: request.samples.unwrap_or(DEFAULT_SAMPLES),
            center: request.center.unwrap_or(true),
            dmp: *dmp,
            dof: *dof,
        };
        let n_basis = dmp.n_basis;
        if settings.samples < n_basis.max(2) || settings.samples > MAX_SAMPLES {
            return Err(SettingError::new(
                "samples",
                format!(
                    "must be in {}..={MAX_SAMPLES} (at least the {n_basis} basis functions, so that decoding is exact), got {}",
                    n_basis.max(2),
                    settings.samples
                ),
            ));
        }
        settings.structure.check(*dof)?;
        let groups = settings.structure.groups(*dof);
        if latent_dim == 0 || !latent_dim.is_multiple_of(groups.len()) {
            return Err(SettingError::new(
                "latent_dim",
                format!(
                    "is the total number of library weights, split equally between the {} groups: must be a positive multiple of {}, got {latent_dim}",
                    groups.len(),
                    groups.len()
                ),
            ));
        }
        let smallest = groups.iter().map(Vec::len).min().expect("checked groups");
        if settings.per_group() > smallest * n_basis {
            return Err(SettingError::new(
                "latent_dim",
                format!(
                    "{} components per group exceed the rank bound of the smallest group ({smallest} dofs × {n_basis} basis functions)",
                    settings.per_group()
                ),
            ));
        }
        let Ok(Value::Object(mut resolved)) = serde_json::to_value(&settings) else {
            unreachable!("EigenforceSettings serializes to an object")
        };
        resolved.remove("kind");
        resolved.remove("latent_dim");
        Ok(resolved)
    }

    fn cost(&self, settings: &ModelSettings, shape: FitShape) -> Result<Cost, LatentError> {
        let settings: EigenforceSettings = settings.parse()?;
        let n = shape.demonstrations as f64;
        let (t, nb) = (settings.samples as f64, settings.dmp.n_basis as f64);
        let k = settings.per_group() as f64;
        let groups = settings.structure.groups(settings.dof);
        let d = (settings.dof * settings.dmp.n_basis) as f64;
        // Per group of g dofs: the thin SVD of Z (N × g·K, X's SVD) with U and
        // V, the k eigenforces (g·T each) with their weights and encoder rows.
        let (mut working, mut stored, mut svd, mut forces) = (0.0_f64, 0.0, 0.0, 0.0);
        for dofs in &groups {
            let g = dofs.len() as f64;
            let (rows, cols) = (n.max(g * nb), n.min(g * nb));
            working = working.max(2.0 * n * g * nb + cols * cols);
            stored += n.min(g * t) + k * g * (t + 2.0 * nb);
            svd += svd_flops(rows, cols);
            forces += k * g * t * (nb + 2.0 * t);
        }
        // The weights and their centred copy, Φ, Q, R and Φ⁺ (T × T identity
        // solved); the residuals encode and decode every row.
        working += 2.0 * n * d + 2.0 * t * t + 3.0 * t * nb;
        forces += 2.0 * t * t * nb;
        svd += 4.0 * n * d * settings.latent_dim as f64;
        // Scaler, residual variances and the demonstrations' library weights.
        stored += 3.0 * d + n * settings.latent_dim as f64;
        Ok(Cost {
            subject: format!(
                "an eigenforce fit of {n} demonstrations × {} dofs × {} samples",
                settings.dof, settings.samples
            ),
            // The setting that drives the cost: the forcing samples when their
            // T² terms dominate, else the size of the library.
            field: if forces > svd {
                "samples"
            } else {
                "latent_dim"
            },
            working_numbers: working,
            stored_numbers: stored,
            flops: svd + forces,
            step: StepKind::Fit,
            way_out:
                "use fewer demonstrations, fewer basis functions, or smaller groups (structure)",
        })
    }

    fn check_weights_cost(
        &self,
        settings: &ModelSettings,
        shape: FitShape,
    ) -> Result<Option<Cost>, LatentError> {
        // The rank check: the singular values (no vectors) of every group's Z.
        let settings: EigenforceSettings = settings.parse()?;
        let n = shape.demonstrations as f64;
        let nb = settings.dmp.n_basis as f64;
        let d = (settings.dof * settings.dmp.n_basis) as f64;
        let (mut working, mut flops) = (0.0_f64, 0.0);
        for dofs in settings.structure.groups(settings.dof) {
            let c = dofs.len() as f64 * nb;
            working = working.max(2.0 * n * c);
            flops += singular_value_flops(n.max(c), n.min(c));
        }
        Ok(Some(Cost {
            subject: format!(
                "the rank check of an eigenforce library of {n} demonstrations × {} dofs",
                settings.dof
            ),
            field: "latent_dim",
            working_numbers: working + n * d,
            stored_numbers: 0.0,
            flops,
            step: StepKind::Request,
            way_out:
                "use fewer demonstrations, fewer basis functions, or smaller groups (structure)",
        }))
    }

    fn check_weights(
        &self,
        settings: &ModelSettings,
        weights: &[Vec<f64>],
    ) -> Result<(), LatentError> {
        let settings: EigenforceSettings = settings.parse()?;
        let y = centred(&settings, weights)?.1;
        let basis = ForcingBasis::new(&settings)?;
        for dofs in settings.structure.groups(settings.dof) {
            let values = basis
                .reduced(&y, &dofs)
                .singular_values()
                .map_err(|e| LatentError::FitFailed(format!("rank check: {e:?}")))?;
            let rank = numerical_rank(&values, y.len(), dofs.len() * settings.samples);
            check_rank(&settings, &dofs, rank, weights.len())?;
        }
        Ok(())
    }

    fn fit(
        &self,
        settings: &ModelSettings,
        training: Training<'_>,
        _rng: &mut dyn RngCore,
        _progress: &mut dyn FnMut(FitStep) -> bool,
    ) -> Result<KindFit, LatentError> {
        let settings: EigenforceSettings = settings.parse()?;
        let (weights_scaler, y) = centred(&settings, training.weights)?;
        let (library, log_likelihood) = EigenforceLatent::fit(&settings, &y)?;
        Ok(KindFit {
            weights_scaler,
            latent: y.iter().map(|row| library.encode(row)).collect(),
            log_likelihood,
            iterations: 0,
            stopped_early: false,
            body: Arc::new(library),
        })
    }

    fn restore(&self, body: Value) -> Result<Arc<dyn FittedLatent>, serde_json::Error> {
        Ok(Arc::new(untagged::<EigenforceLatent>(TAG, body)?))
    }
}

/// The scaler (the mean weights with `center`, else the identity) and the
/// weights in its units; refuses weights that are not `dof × n_basis` long.
fn centred(
    settings: &EigenforceSettings,
    weights: &[Vec<f64>],
) -> Result<(Scaler, Vec<Vec<f64>>), LatentError> {
    let d = settings.dof * settings.dmp.n_basis;
    if weights[0].len() != d {
        return Err(LatentError::InvalidData {
            field: "weights",
            message: format!(
                "rows have {} values, the DMP has {} dofs × {} basis functions",
                weights[0].len(),
                settings.dof,
                settings.dmp.n_basis
            ),
        });
    }
    let scaler = if settings.center {
        Scaler::fit(weights, d, false)
    } else {
        Scaler {
            mean: vec![0.0; d],
            scale: vec![1.0; d],
        }
    };
    let y = weights.iter().map(|w| scaler.apply(w)).collect();
    Ok((scaler, y))
}

/// The DMP's forcing basis Φ (T × n_basis) and its thin QR factors.
///
/// A group's forcing matrix is X = Y (I ⊗ Φᵀ) = Z (I ⊗ Qᵀ) with the small
/// Z = Y (I ⊗ Rᵀ) (N × |group|·n_basis): Q has orthonormal columns, so X and Z
/// have the same singular values and left vectors, and X's right vectors are
/// (I ⊗ Q) times Z's. The library decomposes Z, exactly X's SVD in far fewer
/// columns when T > n_basis (`bench/eigenforce_fit.sh` measures both).
struct ForcingBasis {
    phi: Mat<f64>,
    q: Mat<f64>,
    r: Mat<f64>,
}

impl ForcingBasis {
    fn new(settings: &EigenforceSettings) -> Result<Self, LatentError> {
        let phi = settings.dmp.forcing_basis(settings.samples).map_err(|e| {
            LatentError::InvalidSetting {
                field: "samples",
                message: e.to_string(),
            }
        })?;
        let qr = phi.qr();
        let (q, r) = (qr.compute_thin_Q(), qr.thin_R().to_owned());
        Ok(ForcingBasis { phi, q, r })
    }

    /// Z = Y_g (I ⊗ Rᵀ) of the group `dofs` of the weight rows `y`.
    fn reduced(&self, y: &[Vec<f64>], dofs: &[usize]) -> Mat<f64> {
        let nb = self.r.nrows();
        Mat::from_fn(y.len(), dofs.len() * nb, |i, col| {
            let (a, k) = (col / nb, col % nb);
            (k..nb)
                .map(|m| y[i][dofs[a] * nb + m] * self.r[(k, m)])
                .sum::<f64>()
        })
    }
}

/// Operations of a thin SVD with both factors of an m × n matrix, m ≥ n
/// (Golub and Van Loan's R-SVD count, 6mn² + 20n³).
fn svd_flops(m: f64, n: f64) -> f64 {
    6.0 * m * n * n + 20.0 * n.powi(3)
}

/// Operations of the singular values alone of an m × n matrix, m ≥ n
/// (bidiagonalisation, 4mn² − 4n³/3, and the iterations, rounded up to 4mn²).
fn singular_value_flops(m: f64, n: f64) -> f64 {
    4.0 * m * n * n
}

/// Singular values above `σ₁ · max(rows, cols) · ε` (NumPy's `matrix_rank` rule).
fn numerical_rank(values: &[f64], rows: usize, cols: usize) -> usize {
    let top = values.first().copied().unwrap_or(0.0);
    let tol = top * rows.max(cols) as f64 * f64::EPSILON;
    values.iter().filter(|&&s| s > tol).count()
}

/// Refuses more components per group than the group's forcing matrix has rank.
fn check_rank(
    settings: &EigenforceSettings,
    dofs: &[usize],
    rank: usize,
    demonstrations: usize,
) -> Result<(), LatentError> {
    let k = settings.per_group();
    if k > rank {
        let centring = if settings.center { ", centred" } else { "" };
        return Err(LatentError::InvalidSetting {
            field: "latent_dim",
            message: format!(
                "{k} components per group exceed the rank {rank} of the forcing terms of dofs {dofs:?} ({demonstrations} demonstrations{centring})"
            ),
        });
    }
    Ok(())
}

/// The library of one group of dofs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct GroupLibrary {
    /// The group's dofs, in the order of their blocks.
    dofs: Vec<usize>,
    /// Every singular value of the group's forcing matrix, descending.
    singular_values: Vec<f64>,
    /// The kept eigenforces (rows of Vᵀ, unit length, mutually orthogonal),
    /// each `dofs.len() × samples` values, dof block after dof block; each
    /// signed so that its largest-magnitude entry is positive.
    eigenforces: Vec<Vec<f64>>,
    /// Each eigenforce's DMP weights Φ⁺v (`dofs.len() × n_basis`).
    weights: Vec<Vec<f64>>,
    /// Each eigenforce's encoder row (I ⊗ Φᵀ)v (`dofs.len() × n_basis`).
    encoder: Vec<Vec<f64>>,
}

/// A fitted eigenforce library (in the scaler's units: centred weights or not).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(super) struct EigenforceLatent {
    n_basis: usize,
    groups: Vec<GroupLibrary>,
    /// Per weight, the mean squared residual of the training weights.
    residual_variance: Vec<f64>,
}

impl EigenforceLatent {
    /// The library of the (scaled) weight rows `y` with its log-likelihood:
    /// the forcing samples under isotropic Gaussian residuals at the
    /// maximum-likelihood noise variance (the mean discarded energy per
    /// sample, floored at 10⁻¹² of the mean energy).
    fn fit(settings: &EigenforceSettings, y: &[Vec<f64>]) -> Result<(Self, f64), LatentError> {
        let basis = ForcingBasis::new(settings)?;
        let phi = &basis.phi;
        let (t, nb, n) = (settings.samples, settings.dmp.n_basis, y.len());
        // Φ⁺ (nb × T), by least squares on the identity.
        let pinv = phi.qr().solve_lstsq(Mat::<f64>::identity(t, t));
        let k = settings.per_group();
        let mut groups = Vec::new();
        let (mut total, mut residual) = (0.0, 0.0);
        for dofs in settings.structure.groups(settings.dof) {
            let svd = basis
                .reduced(y, &dofs)
                .thin_svd()
                .map_err(|e| LatentError::FitFailed(format!("eigenforce SVD: {e:?}")))?;
            // X's spectrum: Z's values, then zeros up to min(N, |group|·T).
            let mut values: Vec<f64> = svd.S().column_vector().iter().copied().collect();
            values.resize(n.min(dofs.len() * t), 0.0);
            check_rank(
                settings,
                &dofs,
                numerical_rank(&values, n, dofs.len() * t),
                n,
            )?;
            total += values.iter().map(|s| s * s).sum::<f64>();
            residual += values[k..].iter().map(|s| s * s).sum::<f64>();
            let v = svd.V();
            let mut library = GroupLibrary {
                dofs: dofs.clone(),
                singular_values: values,
                eigenforces: Vec::with_capacity(k),
                weights: Vec::with_capacity(k),
                encoder: Vec::with_capacity(k),
            };
            for c in 0..k {
                // X's right vector: (I ⊗ Q) times Z's.
                let mut force: Vec<f64> = (0..dofs.len() * t)
                    .map(|row| {
                        let (a, j) = (row / t, row % t);
                        (0..nb)
                            .map(|m| basis.q[(j, m)] * v[(a * nb + m, c)])
                            .sum::<f64>()
                    })
                    .collect();
                let big =
                    force
                        .iter()
                        .copied()
                        .fold(0.0_f64, |m, x| if x.abs() > m.abs() { x } else { m });
                if big < 0.0 {
                    force.iter_mut().for_each(|x| *x = -*x);
                }
                let mut weights = Vec::with_capacity(dofs.len() * nb);
                let mut encoder = Vec::with_capacity(dofs.len() * nb);
                for block in force.chunks(t) {
                    weights.extend(
                        (0..nb).map(|m| (0..t).map(|j| pinv[(m, j)] * block[j]).sum::<f64>()),
                    );
                    encoder.extend(
                        (0..nb).map(|m| (0..t).map(|j| phi[(j, m)] * block[j]).sum::<f64>()),
                    );
                }
                library.eigenforces.push(force);
                library.weights.push(weights);
                library.encoder.push(encoder);
            }
            groups.push(library);
        }
        let d = settings.dof * nb;
        let mut latent = EigenforceLatent {
            n_basis: nb,
            groups,
            residual_variance: vec![0.0; d],
        };
        let mut variance = vec![0.0; d];
        for row in y {
            let back = latent.decode(&latent.encode(row));
            for (v, (a, b)) in variance.iter_mut().zip(back.iter().zip(row)) {
                *v += (a - b).powi(2) / n as f64;
            }
        }
        latent.residual_variance = variance;
        let entries = (n * settings.dof * t) as f64;
        let noise = (residual / entries).max(1e-12 * total / entries);
        let log_likelihood =
            -0.5 * (entries * (2.0 * std::f64::consts::PI * noise).ln() + residual / noise);
        Ok((latent, log_likelihood))
    }

    /// The library weights of (scaled) DMP weights `y`, group after group.
    fn encode(&self, y: &[f64]) -> Vec<f64> {
        let nb = self.n_basis;
        self.groups
            .iter()
            .flat_map(|g| {
                g.encoder.iter().map(move |e| {
                    g.dofs
                        .iter()
                        .enumerate()
                        .map(|(a, &d)| {
                            e[a * nb..][..nb]
                                .iter()
                                .zip(&y[d * nb..][..nb])
                                .map(|(p, q)| p * q)
                                .sum::<f64>()
                        })
                        .sum::<f64>()
                })
            })
            .collect()
    }

    /// The (scaled) DMP weights of library weights `c`.
    fn decode(&self, c: &[f64]) -> Vec<f64> {
        let nb = self.n_basis;
        let mut y = vec![0.0; self.residual_variance.len()];
        let mut next = c.iter();
        for g in &self.groups {
            for w in &g.weights {
                let c = next.next().expect("one library weight per component");
                for (a, &d) in g.dofs.iter().enumerate() {
                    for m in 0..nb {
                        y[d * nb + m] += c * w[a * nb + m];
                    }
                }
            }
        }
        y
    }

    fn total_energy(&self) -> f64 {
        self.groups
            .iter()
            .flat_map(|g| &g.singular_values)
            .map(|s| s * s)
            .sum()
    }
}

impl FittedLatent for EigenforceLatent {
    fn decode(
        &self,
        latent: &[f64],
        _context: &[f64],
    ) -> Result<(Vec<f64>, Vec<f64>), LatentError> {
        Ok((
            EigenforceLatent::decode(self, latent),
            self.residual_variance.clone(),
        ))
    }

    fn encode(&self, weights: &[f64], _context: &[f64]) -> Option<Result<Vec<f64>, LatentError>> {
        Some(Ok(EigenforceLatent::encode(self, weights)))
    }

    /// Each kept component's share of the total variance over all groups.
    fn relevance(&self) -> Vec<f64> {
        let total = self.total_energy();
        self.groups
            .iter()
            .flat_map(|g| g.singular_values[..g.eigenforces.len()].iter())
            .map(|s| if total > 0.0 { s * s / total } else { 0.0 })
            .collect()
    }

    fn noise_variance(&self) -> f64 {
        self.residual_variance.iter().sum::<f64>() / self.residual_variance.len() as f64
    }

    fn spectra(&self) -> Option<Vec<Spectrum>> {
        Some(
            self.groups
                .iter()
                .map(|g| {
                    let total: f64 = g.singular_values.iter().map(|s| s * s).sum();
                    Spectrum {
                        dofs: g.dofs.clone(),
                        singular_values: g.singular_values.clone(),
                        explained_variance_ratio: g
                            .singular_values
                            .iter()
                            .map(|s| if total > 0.0 { s * s / total } else { 0.0 })
                            .collect(),
                        components: g.eigenforces.len(),
                    }
                })
                .collect(),
        )
    }

    fn to_json(&self) -> Value {
        tagged(TAG, self)
    }
}

#[cfg(test)]
mod tests {
    use super::super::{LatentKind, LatentModel, ModelSettings, WeightLayout};
    use super::*;
    use serde_json::json;

    /// The NumPy reference of bench/eigenforce_fixture.py.
    fn fixture() -> Value {
        serde_json::from_str(include_str!(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/fixtures/eigenforce_numpy.json"
        )))
        .unwrap()
    }

    fn rows(v: &Value) -> Vec<Vec<f64>> {
        serde_json::from_value(v.clone()).unwrap()
    }

    fn layout(dof: usize, n_basis: usize) -> WeightLayout {
        WeightLayout::Dmp {
            dmp: Dmp::new(n_basis),
            dof,
        }
    }

    fn settings(latent_dim: usize, options: Value, layout: &WeightLayout) -> ModelSettings {
        let Value::Object(options) = options else {
            panic!("options are an object")
        };
        LatentKind::Eigenforce
            .settings(latent_dim, &options, layout)
            .unwrap()
    }

    fn fit(latent_dim: usize, options: Value, weights: &[Vec<f64>], dof: usize) -> LatentModel {
        let nb = weights[0].len() / dof;
        let s = settings(latent_dim, options, &layout(dof, nb));
        let mut rng = rand_chacha::ChaCha8Rng::from_seed([0; 32]);
        LatentModel::fit(
            s,
            weights,
            &vec![vec![]; weights.len()],
            &mut rng,
            &mut |_, _| true,
        )
        .unwrap()
    }

    use rand::SeedableRng;

    /// The N × (|dofs| · T) forcing matrix of a group: row i holds Φ y_d for each
    /// dof d of the group, block after block.
    fn forcing_matrix(phi: &Mat<f64>, y: &[Vec<f64>], dofs: &[usize], nb: usize) -> Mat<f64> {
        let t = phi.nrows();
        let n = y.len();
        let mut x = Mat::<f64>::zeros(n, dofs.len() * t);
        for (a, &d) in dofs.iter().enumerate() {
            let w = Mat::from_fn(n, nb, |i, m| y[i][d * nb + m]);
            let block = &w * phi.transpose();
            x.as_mut()
                .submatrix_mut(0, a * t, n, t)
                .copy_from(block.as_ref());
        }
        x
    }

    fn max_abs_diff(a: &[f64], b: &[f64]) -> f64 {
        assert_eq!(a.len(), b.len());
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f64::max)
    }

    #[test]
    fn forcing_matrices_and_svd_match_numpy() {
        let f = fixture();
        let weights = rows(&f["weights"]);
        let (dof, nb) = (3, 6);
        let t = f["samples"].as_u64().unwrap() as usize;
        let phi = Dmp::new(nb).forcing_basis(t).unwrap();
        let reference = rows(&f["forcing_basis"]);
        for j in 0..t {
            let ours: Vec<f64> = (0..nb).map(|m| phi[(j, m)]).collect();
            assert!(max_abs_diff(&ours, &reference[j]) < 1e-14, "row {j}");
        }
        let cases = f["cases"].as_array().unwrap();
        assert_eq!(cases.len(), 6);
        for case in cases {
            let center = case["center"].as_bool().unwrap();
            let groups = case["groups"].as_array().unwrap();
            let options = json!({"structure": case["structure"], "samples": t, "center": center});
            let s: EigenforceSettings = settings(groups.len(), options, &layout(dof, nb))
                .parse()
                .unwrap();
            let (_, y) = centred(&s, &weights).unwrap();
            // Every component of each group: the full spectrum, one per group.
            for (g, group) in groups.iter().enumerate() {
                let dofs: Vec<usize> = serde_json::from_value(group["dofs"].clone()).unwrap();
                assert_eq!(dofs, s.structure.groups(dof)[g]);
                let x = forcing_matrix(&phi, &y, &dofs, nb);
                let xr = rows(&group["x"]);
                let scale = xr.iter().flatten().fold(0.0_f64, |m, v| m.max(v.abs()));
                for (i, row) in xr.iter().enumerate() {
                    let ours: Vec<f64> = (0..x.ncols()).map(|c| x[(i, c)]).collect();
                    assert!(max_abs_diff(&ours, row) < 1e-12 * scale, "{case} row {i}");
                }
            }
            // Every component up to the smallest group rank of the reference
            // (11 centred rows or 12; a single dof has rank ≤ 6, its basis).
            let k = groups
                .iter()
                .map(|g| {
                    let sv: Vec<f64> =
                        serde_json::from_value(g["singular_values"].clone()).unwrap();
                    let cols = g["x"][0].as_array().unwrap().len();
                    numerical_rank(&sv, weights.len(), cols)
                })
                .min()
                .unwrap();
            let full = EigenforceSettings {
                latent_dim: k * groups.len(),
                ..s.clone()
            };
            let (lib, _) = EigenforceLatent::fit(&full, &y).unwrap();
            for (g, group) in groups.iter().enumerate() {
                let sv: Vec<f64> =
                    serde_json::from_value(group["singular_values"].clone()).unwrap();
                let ours = &lib.groups[g].singular_values;
                assert_eq!(ours.len(), sv.len());
                for (a, b) in ours.iter().zip(&sv) {
                    assert!((a - b).abs() < 1e-9 * sv[0], "{case}: {a} vs {b}");
                }
                let vt = rows(&group["vt"]);
                for (c, force) in lib.groups[g].eigenforces.iter().enumerate() {
                    // Distinct singular values fix each eigenforce up to sign.
                    let gap = (sv[c] - sv.get(c + 1).copied().unwrap_or(0.0)).min(if c > 0 {
                        sv[c - 1] - sv[c]
                    } else {
                        f64::INFINITY
                    });
                    if gap < 1e-6 * sv[0] {
                        continue;
                    }
                    let sign = force
                        .iter()
                        .zip(&vt[c])
                        .map(|(a, b)| a * b)
                        .sum::<f64>()
                        .signum();
                    let flipped: Vec<f64> = vt[c].iter().map(|v| v * sign).collect();
                    assert!(
                        max_abs_diff(force, &flipped) < 1e-7 * sv[0] / gap,
                        "{case} component {c}"
                    );
                }
            }
        }
    }

    /// `n` rows of 3 dofs × 6 weights, standard normal around 5.
    fn random_weights(n: usize) -> Vec<Vec<f64>> {
        use rand::Rng;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        (0..n)
            .map(|_| {
                (0..18)
                    .map(|_| 5.0 + rng.sample::<f64, _>(rand_distr::StandardNormal))
                    .collect()
            })
            .collect()
    }

    #[test]
    fn eigenforces_are_orthonormal_and_full_rank_reconstructs_exactly() {
        // 30 generic rows: every group's forcing matrix has full rank
        // (its dofs × 6 basis functions), below N − 1.
        let weights = random_weights(30);
        for center in [true, false] {
            for (structure, k, groups) in [(json!("joint"), 18, 1), (json!("independent"), 6, 3)] {
                let options = json!({"structure": structure, "samples": 20, "center": center});
                let m = fit(k * groups, options, &weights, 3);
                assert!(
                    m.reconstruction_rmse() < 1e-10,
                    "{structure} {center}: {}",
                    m.reconstruction_rmse()
                );
                let spectra = m.spectra().unwrap();
                assert_eq!(spectra.len(), groups);
                for s in &spectra {
                    assert_eq!(s.components, k);
                    assert!((s.explained_variance_ratio.iter().sum::<f64>() - 1.0).abs() < 1e-12);
                    assert!(s.singular_values.windows(2).all(|p| p[0] >= p[1]));
                }
                // Full rank: the kept components carry all the variance.
                let relevance: f64 = m.relevance().iter().sum();
                assert!((relevance - 1.0).abs() < 1e-9, "{relevance}");
                // encode(decode(c)) = c.
                let c: Vec<f64> = (0..k * groups)
                    .map(|i| (i as f64 * 0.7).sin() * 3.0)
                    .collect();
                let back = m.encode(&m.decode(&c, &[]).unwrap().mean, &[]).unwrap();
                assert!(max_abs_diff(&back, &c) < 1e-8, "{structure} {center}");
            }
        }
        let weights = rows(&fixture()["weights"]);
        // Orthonormality of the stored eigenforces.
        let s: EigenforceSettings = settings(11, json!({"samples": 20}), &layout(3, 6))
            .parse()
            .unwrap();
        let (_, y) = centred(&s, &weights).unwrap();
        let (lib, _) = EigenforceLatent::fit(&s, &y).unwrap();
        let v = &lib.groups[0].eigenforces;
        for a in 0..v.len() {
            for b in 0..v.len() {
                let dot: f64 = v[a].iter().zip(&v[b]).map(|(p, q)| p * q).sum();
                let expected = if a == b { 1.0 } else { 0.0 };
                assert!((dot - expected).abs() < 1e-12, "{a} {b}: {dot}");
            }
        }
    }

    #[test]
    fn fewer_components_keep_the_leading_forcing_energy() {
        // Rank-3 data plus small noise: 3 joint components reconstruct the
        // forcing terms to the noise level, and the latent points are UΣ.
        let weights = rows(&fixture()["weights"]);
        let m = fit(3, json!({"samples": 20}), &weights, 3);
        let spectra = m.spectra().unwrap();
        let kept: f64 = spectra[0].explained_variance_ratio[..3].iter().sum();
        assert!(kept > 0.999, "{kept}");
        let relevance = m.relevance();
        assert_eq!(relevance.len(), 3);
        assert!((relevance.iter().sum::<f64>() - kept).abs() < 1e-12);
        let sv = &spectra[0].singular_values;
        for c in 0..3 {
            let norm: f64 = m
                .latent_points()
                .iter()
                .map(|p| p[c] * p[c])
                .sum::<f64>()
                .sqrt();
            assert!((norm - sv[c]).abs() < 1e-9 * sv[0], "{norm} vs {}", sv[c]);
        }
        // The latent origin of a centred library is the mean motion.
        let mean = m.decode(&[0.0; 3], &[]).unwrap().mean;
        for (j, value) in mean.iter().enumerate() {
            let expected = weights.iter().map(|w| w[j]).sum::<f64>() / weights.len() as f64;
            assert!((value - expected).abs() < 1e-9, "{j}");
        }
        // The stored form decodes the same numbers.
        let json = serde_json::to_string(&m).unwrap();
        let back: LatentModel = serde_json::from_str(&json).unwrap();
        let c = [1.0, -2.0, 0.5];
        assert_eq!(back.decode(&c, &[]).unwrap(), m.decode(&c, &[]).unwrap());
        assert!(m.noise_variance() > 0.0 && m.noise_variance() < 0.05_f64.powi(2) * 2.0);
    }

    fn resolve_error(latent_dim: usize, options: Value, layout: &WeightLayout) -> String {
        let Value::Object(options) = options else {
            panic!("options are an object")
        };
        LatentKind::Eigenforce
            .settings(latent_dim, &options, layout)
            .unwrap_err()
            .field
    }

    #[test]
    fn bad_settings_name_their_field() {
        let dmp = layout(4, 5);
        assert_eq!(
            resolve_error(2, json!({}), &WeightLayout::Other("promp")),
            "kind"
        );
        assert_eq!(
            resolve_error(2, json!({}), &WeightLayout::Other("raw")),
            "kind"
        );
        assert_eq!(resolve_error(2, json!({"max_iters": 5}), &dmp), "max_iters");
        assert_eq!(
            resolve_error(2, json!({"structure": "pairs"}), &dmp),
            "structure"
        );
        assert_eq!(
            resolve_error(2, json!({"structure": {"groups": []}}), &dmp),
            "structure.groups"
        );
        assert_eq!(
            resolve_error(2, json!({"structure": {"groups": [[0, 1], []]}}), &dmp),
            "structure.groups[1]"
        );
        assert_eq!(
            resolve_error(
                2,
                json!({"structure": {"groups": [[0, 1], [1, 2, 3]]}}),
                &dmp
            ),
            "structure.groups[1][0]"
        );
        assert_eq!(
            resolve_error(2, json!({"structure": {"groups": [[0, 1], [2, 4]]}}), &dmp),
            "structure.groups[1][1]"
        );
        assert_eq!(
            resolve_error(2, json!({"structure": {"groups": [[0, 1], [2]]}}), &dmp),
            "structure.groups"
        );
        assert_eq!(
            resolve_error(2, json!({"structure": {"groups": [[0, -1]]}}), &dmp),
            "structure"
        );
        assert_eq!(
            resolve_error(3, json!({"structure": "independent"}), &dmp),
            "latent_dim"
        );
        assert_eq!(
            resolve_error(24, json!({"structure": "independent"}), &dmp),
            "latent_dim"
        );
        assert_eq!(resolve_error(2, json!({"samples": 4}), &dmp), "samples");
        assert_eq!(
            resolve_error(2, json!({"samples": 20_000}), &dmp),
            "samples"
        );
        assert_eq!(resolve_error(2, json!({"center": "yes"}), &dmp), "center");
        // Defaults resolve and are stored with the task's DMP.
        let s = settings(4, json!({"structure": {"groups": [[0, 1], [2, 3]]}}), &dmp);
        assert_eq!(s.options["samples"], 100);
        assert_eq!(s.options["center"], true);
        assert_eq!(s.options["dof"], 4);
        assert_eq!(s.options["structure"], json!({"groups": [[0, 1], [2, 3]]}));
        assert_eq!(settings(4, json!({}), &dmp).options["structure"], "joint");
    }

    #[test]
    fn latent_dim_above_the_rank_is_refused() {
        // Five demonstrations that are two distinct ones: rank 2 uncentred, 1 centred.
        let a: Vec<f64> = (0..10).map(|i| (i as f64).sin()).collect();
        let b: Vec<f64> = (0..10).map(|i| (i as f64 * 0.3).cos()).collect();
        let weights = vec![a.clone(), b.clone(), a.clone(), b, a];
        let lay = layout(2, 5);
        for (center, rank) in [(false, 2), (true, 1)] {
            let ok = settings(rank, json!({"center": center, "samples": 30}), &lay);
            ok.check_weights(&weights).unwrap();
            let bad = settings(rank + 1, json!({"center": center, "samples": 30}), &lay);
            let err = bad.check_weights(&weights).unwrap_err();
            assert_eq!(err.field(), "latent_dim", "{err}");
            let mut rng = rand_chacha::ChaCha8Rng::from_seed([0; 32]);
            let fitted =
                LatentModel::fit(bad, &weights, &vec![vec![]; 5], &mut rng, &mut |_, _| true);
            assert_eq!(fitted.unwrap_err().field(), "latent_dim");
        }
    }

    #[test]
    fn costs_follow_the_group_svds_and_the_budget_refuses_large_fits() {
        use crate::budget::Budget;
        let shape = |demonstrations| FitShape {
            demonstrations,
            weight_dim: 120,
            context_dim: 0,
            trajectory: None,
        };
        let lay = layout(12, 10);
        let joint = settings(12, json!({}), &lay);
        let independent = settings(12, json!({"structure": "independent"}), &lay);
        let family = EigenforceFamily;
        let (j, i) = (
            family.cost(&joint, shape(6000)).unwrap(),
            family.cost(&independent, shape(6000)).unwrap(),
        );
        // One 6000 × 120 SVD against twelve 6000 × 10 ones.
        assert!(j.flops > svd_flops(6000.0, 120.0));
        assert!(i.flops < j.flops / 5.0, "{} vs {}", i.flops, j.flops);
        assert_eq!(j.step, StepKind::Fit);
        let check = family
            .check_weights_cost(&joint, shape(6000))
            .unwrap()
            .unwrap();
        assert_eq!(check.step, StepKind::Request);
        assert!(check.flops < j.flops);
        // The bench's size fits the defaults; a million demonstrations' rank
        // check does not fit one request step.
        joint.check_data(shape(6000), &Budget::default()).unwrap();
        let err = joint
            .check_data(shape(1_000_000), &Budget::default())
            .unwrap_err();
        assert_eq!(err.field(), "latent_dim", "{err}");
        assert!(err.to_string().contains("--max-"), "{err}");
    }
}
