//! Pure numerics: no I/O, no async, no HTTP, no SQL. Every algorithm here is a
//! plain function or state machine on plain data, testable on its own.
//!
//! Module order (each depends only on those before it): `settings`, `budget`, `linalg`,
//! `space` → `primitives`, `gp`, `bo`, `latent`, `es` → `kind` (the optimiser
//! seam) → `random`, `es_run`, `bo_ucb`, `power` (the kinds) → `optimizer` (the registry).

pub mod bo;
pub mod bo_ucb;
pub mod budget;
pub mod es;
pub mod es_run;
pub mod gp;
pub mod kind;
pub mod latent;
mod lbfgs;
pub mod linalg;
pub mod nn;
pub mod optimizer;
pub mod perception;
pub mod power;
pub mod primitives;
pub mod random;
pub mod settings;
pub mod space;
