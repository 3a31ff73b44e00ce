//! Helpers shared by the integration tests.

pub mod alloc_counter;
