//! Gaussian processes: kernels with analytic gradients ([`kernel`]), exact
//! regression on standardized targets ([`regression`]) and hyperparameter
//! fitting by L-BFGS on the log marginal likelihood ([`fit`]).

pub(crate) mod dense;
pub mod fit;
pub mod kernel;
pub mod regression;

pub use fit::{FitReport, FitSettings};
pub use kernel::{Ard, Kernel, KernelError, ParamKind};
pub use regression::{GaussianProcess, GpError, Prediction, PredictionGrad, Standardization};
