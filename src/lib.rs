//! RoboTTT engine facade: assembles a policy from ttt-core, flow-head and robot-io.
pub use flow_head;
pub use robot_io;
pub use ttt_core;
