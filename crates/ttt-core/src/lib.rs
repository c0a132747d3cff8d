//! Numeric core of RoboTTT (see docs/architecture.md).
