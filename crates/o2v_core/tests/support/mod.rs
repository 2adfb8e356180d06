//! Helpers shared by the integration tests (not a test crate of its own).
#![allow(dead_code)]

pub mod map_mutator;
pub mod seed_maps;
