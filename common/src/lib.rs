//! The dexopt domain model (SPEC.md sections 1-4).
//!
//! * [`robot`], [`kinematics`], [`nullspace`]: the bimanual dexterous-sheaths robot, its
//!   forward kinematics, analytic Jacobian and the damped-least-squares / self-motion steps.
//! * [`volume`], [`nifti`], [`nrrd`], [`edt`], [`anatomy`]: label volumes, their file formats,
//!   the exact Euclidean distance transform and the anatomy preprocessing pipeline.
//! * [`collision`]: the collision rule of SPEC section 2 (plain and accelerated, same verdict).
//! * [`coverage`], [`environment`]: RVDSA bookkeeping and an anatomy prepared for evaluation.
//! * [`icosphere`]: the 320-triangle direction discretisation of SPEC section 3.
//! * [`rng`]: counter-based random streams, identical on every platform.
//! * [`trig`]: `libm::sincos` bit for bit, its common case inlined for the hot paths.
//!
//! Nothing here knows about transport, storage or async runtimes.

pub mod anatomy;
pub mod collision;
pub mod coverage;
pub mod edt;
pub mod environment;
pub mod error;
pub mod icosphere;
pub mod kinematics;
pub mod nifti;
pub mod nrrd;
pub mod nullspace;
pub mod rng;
pub mod robot;
pub mod trig;
pub mod volume;

pub use error::{ModelError, Result};
