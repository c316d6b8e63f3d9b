//! Hand-written, deterministic simulation on nalgebra: kinematics, dynamics, the
//! tetherball pendulum, trajectory generation and the server's movement primitives.

pub mod dynamics;
pub mod kinematics;
pub mod pendulum;
pub mod primitives;
pub mod trajectory;
