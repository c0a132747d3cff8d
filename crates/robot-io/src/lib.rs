//! Robot I/O of RoboTTT (DESIGN §6): the MCAP episode log ([`log`]), shared by the
//! simulator, the daemon and the trainer; the URDF robot model ([`robot`]) and the
//! action guard ([`guard`]) that keeps every command inside the robot's limits.

pub mod error;
pub mod guard;
pub mod log;
pub mod robot;

pub use error::{Error, Result};
