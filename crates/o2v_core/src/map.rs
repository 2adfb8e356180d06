//! The whole open-vocabulary voxel map: octree, feature queues and retrieval map under one config.

use crate::config::MapConfig;
use crate::error::Result;
use crate::features::FeatureQueues;
use crate::octree::Octree;
use crate::retrieval::RetrievalMap;

/// The open-vocabulary voxel map. Operations are implemented next to their concept (`fusion.rs`, `raycast.rs`, ...)
/// as `impl VoxelMap` blocks.
///
/// ```
/// let map = o2v_core::VoxelMap::new(o2v_core::MapConfig::default()).unwrap();
/// assert_eq!(map.octree.num_base_voxels(), 0);
/// ```
#[derive(Clone, Debug)]
pub struct VoxelMap {
    /// The settings the map was created with.
    pub config: MapConfig,
    /// Base voxels, corners and semantic nodes.
    pub octree: Octree,
    /// Language feature queues of the leaf nodes.
    pub queues: FeatureQueues,
    /// Object instances.
    pub instances: RetrievalMap,
}

impl VoxelMap {
    /// An empty map; fails when `config` is out of range.
    ///
    /// ```
    /// assert!(o2v_core::VoxelMap::new(o2v_core::MapConfig::default()).is_ok());
    /// assert!(o2v_core::VoxelMap::new(o2v_core::MapConfig { voxel_size: -1.0, ..Default::default() }).is_err());
    /// ```
    pub fn new(config: MapConfig) -> Result<Self> {
        config.validate()?;
        Ok(VoxelMap {
            octree: Octree::new(config.voxel_size, config.max_depth)?,
            queues: FeatureQueues::new(&config),
            instances: RetrievalMap::new(config.retrieval.clone(), config.feature_dim),
            config,
        })
    }
}

impl VoxelMap {
    /// Split leaf `node` into 8 children; the children inherit the parent's feature queues.
    ///
    /// ```
    /// let config = o2v_core::MapConfig { feature_dim: 2, num_scales: 1, ..Default::default() };
    /// let mut map = o2v_core::VoxelMap::new(config).unwrap();
    /// map.octree.allocate_points(&[glam::Vec3::splat(0.01)]);
    /// map.queues.observe(0, 0, &[1.0, 0.0], 2.0, 0).unwrap();
    /// let kids = map.split_node(0).unwrap();
    /// assert_eq!(map.queues.entries(kids[3], 0).weights, vec![2.0]); // the children inherit the queue
    /// ```
    pub fn split_node(&mut self, node: u32) -> Result<[u32; 8]> {
        let children = self.octree.split(node)?;
        self.queues.inherit(node, &children);
        Ok(children)
    }
}
