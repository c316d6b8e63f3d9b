//! Apprentice: an HTTP service for contextual robot policy search.
//!
//! Layers, with data flowing one way: [`http`] → [`service`] → ([`core`], [`store`]).
//! [`api`] holds the JSON types of the contract that `http` and `service` share;
//! [`core`] is pure numerics with no I/O. See `docs/ARCHITECTURE.md`.

pub mod api;
pub mod config;
pub mod demo;
pub mod http;
pub mod server;
pub mod service;
pub mod store;

/// The pure numerics, in their own crate (`crates/apprentice-core`) so that no
/// I/O dependency can reach them.
pub use apprentice_core as core;
