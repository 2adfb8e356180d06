//! Helpers shared by the integration tests (not a test crate of its own).
#![allow(dead_code)]

pub mod seed_maps;
