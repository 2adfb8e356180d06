//! Plain configuration structs of the map, with `Default`s that follow the O2V-Mapping paper.

use crate::error::{O2vError, Result};

/// How queue feature rows are stored in the arena.
///
/// ```
/// use o2v_core::{FeaturePrecision, MapConfig, VoxelMap};
/// assert_eq!(MapConfig::default().feature_precision, FeaturePrecision::F16);
/// let stored = |precision| {
///     let config = MapConfig { feature_dim: 2, num_scales: 1, feature_precision: precision, ..Default::default() };
///     let mut map = VoxelMap::new(config.clone()).unwrap();
///     map.octree.allocate_points(&[glam::Vec3::ZERO]);
///     map.queues.observe(0, 0, &[0.6, 0.8], 1.0, 0).unwrap();
///     (map.queues.entries(0, 0).features[0], o2v_core::budget::block_bytes(&config))
/// };
/// let (half, half_bytes) = stored(FeaturePrecision::F16);
/// let (single, single_bytes) = stored(FeaturePrecision::F32);
/// assert!((half - 0.6).abs() > 1e-5 && (half - 0.6).abs() < 1e-3); // rounded to f16
/// assert!((single - 0.6).abs() < 1e-6);
/// assert_eq!(single_bytes, 2 * half_bytes);
/// ```
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FeaturePrecision {
    /// IEEE half precision (2 bytes per value): half the memory, about 3 significant digits.
    F16,
    /// Single precision (4 bytes per value).
    F32,
}

/// Settings of the retrieval map of object instances.
///
/// ```
/// use o2v_core::RetrievalConfig;
/// use o2v_core::retrieval::{ObservationResult, RetrievalMap, candidate_box};
/// let c = RetrievalConfig::default();
/// assert_eq!((c.alpha, c.distance_eps, c.min_points), (3.0, 0.1, 20));
/// let small = candidate_box(&[glam::Vec3::ONE; 10]); // 10 points
/// let mut r = RetrievalMap::new(c, 2);
/// assert_eq!(r.observe_instance_boxes(&[1.0, 0.0], &[1.0], &[small], 0).unwrap(), vec![ObservationResult::Skipped]);
/// let mut r = RetrievalMap::new(RetrievalConfig { min_points: 10, ..Default::default() }, 2);
/// assert_eq!(r.observe_instance_boxes(&[1.0, 0.0], &[1.0], &[small], 0).unwrap()[0].id(), Some(0));
/// ```
#[derive(Clone, Debug, PartialEq)]
pub struct RetrievalConfig {
    /// Merge threshold alpha, in 1/m: candidate j merges into instance i when
    /// `cos(f_i, f_j) / max(dist(c_i, c_j), distance_eps) > alpha`.
    pub alpha: f32,
    /// Floor of the centroid distance in the merge score, in meters (keeps the score finite for coincident centroids).
    pub distance_eps: f32,
    /// Candidates with fewer 3D points than this are ignored.
    pub min_points: u32,
}

impl Default for RetrievalConfig {
    fn default() -> Self {
        RetrievalConfig {
            alpha: 3.0,
            distance_eps: 0.1,
            min_points: 20,
        }
    }
}

/// Settings of the sparse voxel map. Every field has a paper-faithful default.
///
/// ```
/// let c = o2v_core::MapConfig::default();
/// assert_eq!(c.voxel_size, 0.16);
/// assert!(c.validate().is_ok());
/// ```
#[derive(Clone, Debug, PartialEq)]
pub struct MapConfig {
    /// Side of a base voxel in meters (geometry and color corners live on base voxels).
    pub voxel_size: f32,
    /// How many times a base voxel may be split into 8 children (1: 16 cm -> 8 cm).
    pub max_depth: u8,
    /// Dimension D of language features.
    pub feature_dim: usize,
    /// Number of mask scales (label maps per frame).
    pub num_scales: usize,
    /// Entries per (leaf, scale) feature queue.
    pub queue_capacity: usize,
    /// An observation merges into the most similar queue entry when their cosine is at least this.
    pub merge_threshold: f32,
    /// A base voxel splits when, within one frame, it receives masks whose features have a cosine below this.
    pub split_threshold: f32,
    /// A mask must cover at least this many pixels of a voxel to count for the split test.
    pub split_min_pixels: u32,
    /// Storage precision of queue feature rows.
    pub feature_precision: FeaturePrecision,
    /// Depths below this (meters) are rejected as too close.
    pub depth_min: f32,
    /// Depths above this (meters) are rejected as too far.
    pub depth_max: f32,
    /// Retrieval-map settings.
    pub retrieval: RetrievalConfig,
    /// Memory budget: most leaf nodes the map may hold (`None`: unbounded). A base voxel is one leaf, a split adds
    /// seven; growth past the budget is refused (see [`crate::budget`]). Not stored in saved maps (a runtime limit).
    pub max_leaves: Option<usize>,
    /// Memory budget: most bytes of stored language features, `queue blocks x Q x D x (2 or 4)` plus
    /// `instances x D x 4` (`None`: unbounded); growth past it is refused (see [`crate::budget`]). Not stored in
    /// saved maps.
    pub max_feature_bytes: Option<usize>,
}

impl Default for MapConfig {
    fn default() -> Self {
        MapConfig {
            voxel_size: 0.16,
            max_depth: 1,
            feature_dim: 512,
            num_scales: 3,
            queue_capacity: 4,
            merge_threshold: 0.85,
            split_threshold: 0.75,
            split_min_pixels: 4,
            feature_precision: FeaturePrecision::F16,
            depth_min: 0.05,
            depth_max: 12.0,
            retrieval: RetrievalConfig::default(),
            max_leaves: None,
            max_feature_bytes: None,
        }
    }
}

impl MapConfig {
    /// Check every field; the error names the field and the expected range.
    ///
    /// ```
    /// use o2v_core::MapConfig;
    /// assert!(MapConfig::default().validate().is_ok());
    /// let bad = MapConfig { queue_capacity: 0, ..Default::default() };
    /// assert!(bad.validate().unwrap_err().to_string().contains("queue_capacity"));
    /// ```
    pub fn validate(&self) -> Result<()> {
        if !(self.voxel_size.is_finite() && self.voxel_size > 1e-3 && self.voxel_size <= 100.0) {
            return Err(O2vError::invalid(
                "voxel_size",
                format!("expected 0.001 < voxel_size <= 100 m, got {}", self.voxel_size),
            ));
        }
        if self.max_depth > 6 {
            return Err(O2vError::invalid(
                "max_depth",
                format!("expected 0..=6 split levels, got {}", self.max_depth),
            ));
        }
        if self.feature_dim == 0 || self.feature_dim > 65536 {
            return Err(O2vError::invalid(
                "feature_dim",
                format!("expected 1..=65536, got {}", self.feature_dim),
            ));
        }
        if self.num_scales == 0 || self.num_scales > 16 {
            return Err(O2vError::invalid(
                "num_scales",
                format!("expected 1..=16, got {}", self.num_scales),
            ));
        }
        if self.queue_capacity == 0 || self.queue_capacity > 64 {
            return Err(O2vError::invalid(
                "queue_capacity",
                format!("expected 1..=64, got {}", self.queue_capacity),
            ));
        }
        for (name, v) in [
            ("merge_threshold", self.merge_threshold),
            ("split_threshold", self.split_threshold),
        ] {
            if !(v.is_finite() && (-1.0..=1.0).contains(&v)) {
                return Err(O2vError::invalid(
                    name,
                    format!("expected a cosine in [-1, 1], got {v}"),
                ));
            }
        }
        if !(self.depth_min.is_finite()
            && self.depth_min >= 0.0
            && self.depth_max.is_finite()
            && self.depth_max > self.depth_min)
        {
            return Err(O2vError::invalid(
                "depth_min/depth_max",
                format!(
                    "expected finite 0 <= depth_min < depth_max, got {} and {}",
                    self.depth_min, self.depth_max
                ),
            ));
        }
        let r = &self.retrieval;
        if !(r.alpha.is_finite() && r.alpha >= 0.0) {
            return Err(O2vError::invalid(
                "retrieval.alpha",
                format!("expected a finite value >= 0 (1/m), got {}", r.alpha),
            ));
        }
        if !(r.distance_eps.is_finite() && r.distance_eps > 0.0) {
            return Err(O2vError::invalid(
                "retrieval.distance_eps",
                format!("expected > 0 m, got {}", r.distance_eps),
            ));
        }
        Ok(())
    }
}
