//! Hand-written, deterministic simulation on nalgebra: kinematics, dynamics, the
//! tetherball (a rope winding onto a pole), trajectory generation and the rendering of pen paths as images (movement primitives come from `apprentice-core`, the server's own).

pub mod dynamics;
pub mod embodiment;
pub mod kinematics;
pub mod render;
pub mod tether;
pub mod trajectory;
