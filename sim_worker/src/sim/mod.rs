//! Hand-written, deterministic simulation on nalgebra: kinematics, dynamics, the
//! tetherball pendulum, trajectory generation and the rendering of pen paths as images (movement primitives come from `apprentice-core`, the server's own).

pub mod dynamics;
pub mod embodiment;
pub mod kinematics;
pub mod render;
pub mod tether;
pub mod trajectory;
