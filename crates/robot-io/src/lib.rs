//! Robot I/O of RoboTTT (docs/design.md §6): the MCAP episode log ([`log`]), shared by the
//! simulator, the daemon and the trainer; the URDF robot model ([`robot`]) and the
//! action guard ([`guard`]) that keeps every command inside the robot's limits; the
//! iceoryx2 payload types of the daemon's services ([`payload`]), the Rust [`client`] of
//! the daemon, and the injected [`clock`].

#[cfg(feature = "ipc")]
pub mod client;
pub mod clock;
pub mod error;
pub mod guard;
pub mod log;
pub mod payload;
pub mod robot;
#[cfg(feature = "ipc")]
pub mod service;

pub use error::{Error, Result};
