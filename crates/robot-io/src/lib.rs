//! Robot I/O of RoboTTT (see docs/architecture.md).
