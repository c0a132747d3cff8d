//! Flow-matching action head of RoboTTT (see docs/architecture.md).
