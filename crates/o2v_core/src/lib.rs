//! # o2v_core
//!
//! The pure-Rust core of o2vmap: a sparse voxel octree for online open-vocabulary 3D mapping (O2V-Mapping).
//! It owns the voxel keys and octree ([`octree`]), trilinear corner lookup ([`corners`]), ray-voxel traversal and
//! sampling ([`raycast`]), per-voxel language feature queues ([`features`]), frame integration with adaptive splitting
//! and multi-view voting ([`fusion`]), the retrieval map of instances ([`retrieval`]), text relevance ([`relevance`]),
//! persistence ([`persist`]), the memory budget ([`budget`]), and two fast paths of the field's optimisation: the spatial hash grid lookups of its
//! fine color features ([`hashgrid`]) and Adam on the rows of a table a step touches ([`row_adam`]).
//! It knows nothing of Python, torch, files formats other than its own, or CLIs.

#![warn(missing_docs)]

pub mod budget;
pub mod codec;
pub mod config;
pub mod corners;
pub mod error;
pub mod features;
pub mod fusion;
pub mod hashgrid;
pub mod key;
pub mod map;
pub mod octree;
pub mod persist;
pub mod raycast;
pub mod relevance;
pub mod retrieval;
pub mod row_adam;

pub use budget::BudgetStatus;
pub use config::{FeaturePrecision, MapConfig, RetrievalConfig};
pub use corners::TrilinearLookup;
pub use error::{O2vError, Result};
pub use map::VoxelMap;
pub use octree::{BaseVoxel, ChildLocator, NO_NODE, Node, Octree};
pub use raycast::{RayHits, RaySamples, RaySampling};
pub use retrieval::{CandidateBox, InstanceTable, ObservationResult, QueryHits, RetrievalMap};
