//! `apprentice-sim`: simulated robot tasks for Apprentice and the worker that
//! runs their episodes against the server over HTTP.

pub mod adapt;
pub mod client;
pub mod experiment;
pub mod perceive;
pub mod shared_gplvm;
pub mod sim;
pub mod tasks;
pub mod worker;
