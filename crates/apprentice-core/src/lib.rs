//! Pure numerics: no I/O, no async, no HTTP, no SQL. Every algorithm here is a
//! plain function or state machine on plain data, testable on its own.

pub mod bo;
pub mod bo_ucb;
pub mod es;
pub mod gp;
pub mod latent;
mod lbfgs;
pub mod linalg;
pub mod optimizer;
pub mod primitives;
pub mod settings;
