//! Robot I/O of RoboTTT (DESIGN §6): the MCAP episode log ([`log`]), shared by the
//! simulator, the daemon and the trainer.

pub mod error;
pub mod log;

pub use error::{Error, Result};
