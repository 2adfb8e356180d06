//! The memory budget of a map: [`MapConfig::max_leaves`] and [`MapConfig::max_feature_bytes`].
//!
//! # What is counted
//!
//! - **Leaves**: [`crate::Octree::num_leaves`]. A new base voxel adds one leaf, a split adds seven (one leaf becomes
//!   eight).
//! - **Feature bytes** ([`VoxelMap::feature_bytes`]): the language features the map stores, `blocks x Q x D x b`
//!   for the queue blocks of observed (leaf, scale) pairs (`b` = 2 for f16, 4 for f32, see [`crate::features`]) plus
//!   `instances x D x 4` for the retrieval map. Weights, frame counters and the octree itself are not counted (they
//!   are a few percent of it at D = 512).
//!
//! # The rule when a budget is reached
//!
//! Ids are stable and append-only (the field's torch tables index corners by id), so nothing is ever evicted:
//! the map stops **growing** where it is least useful and keeps updating what it already holds.
//! - **New base voxels** of one call are admitted nearest to the camera first (distance from the camera center to
//!   the voxel center; ties and calls without a camera: in the order of their first point) while leaves are left;
//!   the points of refused voxels are dropped from that call (`budget_refused_voxels`, `budget_refused_points`).
//!   Far geometry goes first: depth noise grows with distance, and a far region is seen again from nearer.
//! - **Splits** (seven leaves, and `8 x` the parent's queue blocks, which the children inherit) are taken in
//!   ascending leaf id order while both budgets allow; a refused split leaves the leaf whole, and it receives the
//!   votes of its points as a leaf at `max_depth` does (`budget_refused_splits`). New voxels come before splits:
//!   coverage before refinement.
//! - **New queue blocks** (the first vote of a (leaf, scale) pair) are admitted by descending total vote weight
//!   while feature bytes are left; the votes of refused pairs are dropped (`budget_refused_votes`). Votes into
//!   queues that exist always apply (they merge or replace entries in place: no growth).
//! - **New instances** (`D x 4` bytes each) are refused once the feature bytes are spent: the candidate gets no
//!   instance (`budget_refused_instances`); merges into existing instances continue. In
//!   [`VoxelMap::integrate_semantic_frame`] instances are observed before the voxels (an instance is the cheaper,
//!   first answer to a query).
//!
//! Every refusal is counted in [`crate::fusion::IntegrationStats`]; `budget_reached` says a call refused something.

use crate::config::{FeaturePrecision, MapConfig};
use crate::map::VoxelMap;
use glam::{IVec3, Vec3};

/// Where a map stands against its budget, as returned by [`VoxelMap::budget_status`].
///
/// ```
/// let config = o2v_core::MapConfig { max_leaves: Some(2), ..Default::default() };
/// let mut map = o2v_core::VoxelMap::new(config).unwrap();
/// map.octree.allocate_points(&[glam::Vec3::splat(0.05)]);
/// let s = map.budget_status();
/// assert_eq!((s.leaves, s.max_leaves, s.max_feature_bytes), (1, Some(2), None));
/// assert!(!s.is_full());
/// map.octree.allocate_points(&[glam::Vec3::splat(1.0)]); // a second base voxel: the leaf budget is spent
/// assert!(map.budget_status().is_full());
/// ```
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct BudgetStatus {
    /// Current leaf count.
    pub leaves: usize,
    /// The leaf budget (`None`: unbounded).
    pub max_leaves: Option<usize>,
    /// Current feature bytes ([`VoxelMap::feature_bytes`]).
    pub feature_bytes: usize,
    /// The feature byte budget (`None`: unbounded).
    pub max_feature_bytes: Option<usize>,
}

impl BudgetStatus {
    /// Whether a budget is spent: no room for one more base voxel, or for one more queue block.
    ///
    /// ```
    /// let s = o2v_core::budget::BudgetStatus { leaves: 5, max_leaves: Some(5), ..Default::default() };
    /// assert!(s.is_full());
    /// assert!(!o2v_core::budget::BudgetStatus::default().is_full());
    /// ```
    pub fn is_full(&self) -> bool {
        self.max_leaves.is_some_and(|m| self.leaves >= m)
            || self.max_feature_bytes.is_some_and(|m| self.feature_bytes >= m)
    }
}

/// Bytes of one stored feature value at `precision`.
///
/// ```
/// use o2v_core::FeaturePrecision;
/// assert_eq!(o2v_core::budget::value_bytes(FeaturePrecision::F16), 2);
/// ```
pub fn value_bytes(precision: FeaturePrecision) -> usize {
    match precision {
        FeaturePrecision::F16 => 2,
        FeaturePrecision::F32 => 4,
    }
}

/// Bytes of one queue block (`Q x D` values) under `config`.
///
/// ```
/// let c = o2v_core::MapConfig::default(); // Q = 4, D = 512, f16
/// assert_eq!(o2v_core::budget::block_bytes(&c), 4096);
/// ```
pub fn block_bytes(config: &MapConfig) -> usize {
    config.queue_capacity * config.feature_dim * value_bytes(config.feature_precision)
}

impl VoxelMap {
    /// Bytes of stored language features: queue blocks `x Q x D x (2 or 4)` plus instances `x D x 4` (see the
    /// module documentation).
    ///
    /// ```
    /// let mut map = o2v_core::VoxelMap::new(o2v_core::MapConfig { feature_dim: 4, ..Default::default() }).unwrap();
    /// map.octree.allocate_points(&[glam::Vec3::ZERO]);
    /// map.queues.observe(0, 0, &[1.0, 0.0, 0.0, 0.0], 1.0, 0).unwrap();
    /// assert_eq!(map.feature_bytes(), 4 * 4 * 2); // one block: Q = 4 rows of D = 4 f16 values
    /// ```
    pub fn feature_bytes(&self) -> usize {
        self.queues.num_blocks() * block_bytes(&self.config) + self.instances.len() * self.config.feature_dim * 4
    }

    /// Leaves that may still be created (`usize::MAX` when unbounded).
    ///
    /// ```
    /// let config = o2v_core::MapConfig { max_leaves: Some(3), ..Default::default() };
    /// let mut map = o2v_core::VoxelMap::new(config).unwrap();
    /// map.octree.allocate_points(&[glam::Vec3::ZERO]);
    /// assert_eq!(map.leaves_left(), 2);
    /// ```
    pub fn leaves_left(&self) -> usize {
        self.config
            .max_leaves
            .map_or(usize::MAX, |m| m.saturating_sub(self.octree.num_leaves()))
    }

    /// Feature bytes that may still be stored (`usize::MAX` when unbounded).
    ///
    /// ```
    /// let config = o2v_core::MapConfig { max_feature_bytes: Some(10_000), ..Default::default() };
    /// assert_eq!(o2v_core::VoxelMap::new(config).unwrap().feature_bytes_left(), 10_000);
    /// ```
    pub fn feature_bytes_left(&self) -> usize {
        self.config
            .max_feature_bytes
            .map_or(usize::MAX, |m| m.saturating_sub(self.feature_bytes()))
    }

    /// The current leaf count and feature bytes with their budgets.
    ///
    /// ```
    /// let map = o2v_core::VoxelMap::new(o2v_core::MapConfig::default()).unwrap();
    /// let s = map.budget_status();
    /// assert_eq!((s.leaves, s.feature_bytes, s.max_leaves), (0, 0, None));
    /// ```
    pub fn budget_status(&self) -> BudgetStatus {
        BudgetStatus {
            leaves: self.octree.num_leaves(),
            max_leaves: self.config.max_leaves,
            feature_bytes: self.feature_bytes(),
            max_feature_bytes: self.config.max_feature_bytes,
        }
    }

    /// Whether splitting leaf `node` fits the budget: seven more leaves, and the blocks its children would inherit
    /// (`8 x` its observed scales).
    ///
    /// ```
    /// let config = o2v_core::MapConfig { max_leaves: Some(8), ..Default::default() };
    /// let mut map = o2v_core::VoxelMap::new(config).unwrap();
    /// map.octree.allocate_points(&[glam::Vec3::splat(0.01)]);
    /// assert!(map.split_fits_budget(0));
    /// map.octree.allocate_points(&[glam::Vec3::splat(1.0)]); // 2 leaves: a split would make 9
    /// assert!(!map.split_fits_budget(0));
    /// ```
    pub fn split_fits_budget(&self, node: u32) -> bool {
        if self.leaves_left() < 7 {
            return false;
        }
        if self.config.max_feature_bytes.is_none() {
            return true;
        }
        let observed = (0..self.config.num_scales)
            .filter(|&s| self.queues.block_of(node, s).is_some())
            .count();
        (8 * observed).saturating_mul(block_bytes(&self.config)) <= self.feature_bytes_left()
    }

    /// Which of the `candidates` (new base voxel keys, in the order of their first point) the leaf budget admits:
    /// all when they fit, else the `leaves_left` nearest to `camera` (ties: earlier first), or the first ones
    /// without a camera. Returns one flag per candidate.
    ///
    /// ```
    /// use glam::{IVec3, Vec3};
    /// let config = o2v_core::MapConfig { voxel_size: 1.0, max_leaves: Some(1), ..Default::default() };
    /// let map = o2v_core::VoxelMap::new(config).unwrap();
    /// let keys = [IVec3::new(5, 0, 0), IVec3::new(1, 0, 0)];
    /// assert_eq!(map.admit_new_voxels(&keys, Some(Vec3::ZERO)), vec![false, true]);
    /// assert_eq!(map.admit_new_voxels(&keys, None), vec![true, false]);
    /// ```
    pub fn admit_new_voxels(&self, candidates: &[IVec3], camera: Option<Vec3>) -> Vec<bool> {
        let left = self.leaves_left();
        if candidates.len() <= left {
            return vec![true; candidates.len()];
        }
        let mut admit = vec![false; candidates.len()];
        let mut order: Vec<usize> = (0..candidates.len()).collect();
        if let Some(c) = camera {
            let s = self.octree.voxel_size();
            let dist = |k: IVec3| ((k.as_vec3() + Vec3::splat(0.5)) * s).distance_squared(c);
            let d: Vec<f32> = candidates.iter().map(|&k| dist(k)).collect();
            order.sort_by(|&a, &b| d[a].total_cmp(&d[b]).then(a.cmp(&b)));
        }
        for &i in &order[..left] {
            admit[i] = true;
        }
        admit
    }
}

/// What [`VoxelMap::allocate_points`] did.
///
/// ```
/// use glam::Vec3;
/// let mut map = o2v_core::VoxelMap::new(o2v_core::MapConfig { voxel_size: 1.0, ..Default::default() }).unwrap();
/// let points = [Vec3::splat(0.5), Vec3::splat(0.7), Vec3::splat(1.5)]; // two voxels
/// let a = map.allocate_points(&points, None);
/// assert_eq!(a, o2v_core::budget::Allocation { allocated: 2, refused_voxels: 0, refused_points: 0 });
/// assert_eq!(map.allocate_points(&points, None).allocated, 0); // already allocated
/// ```
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Allocation {
    /// Base voxels newly allocated.
    pub allocated: usize,
    /// New base voxels refused by the leaf budget.
    pub refused_voxels: usize,
    /// Points that fell in refused voxels.
    pub refused_points: usize,
}

impl VoxelMap {
    /// Allocate the base voxels that hold `points` (non-finite and out-of-grid points are skipped), within the leaf
    /// budget: new voxels get ids in the order of their first point; when they do not all fit, the ones nearest to
    /// `camera` are admitted (see the module documentation).
    ///
    /// ```
    /// use glam::Vec3;
    /// let config = o2v_core::MapConfig { voxel_size: 1.0, max_leaves: Some(1), ..Default::default() };
    /// let mut map = o2v_core::VoxelMap::new(config).unwrap();
    /// let points = [Vec3::new(5.5, 0.5, 0.5), Vec3::new(1.5, 0.5, 0.5), Vec3::new(1.2, 0.5, 0.5)];
    /// let a = map.allocate_points(&points, Some(Vec3::ZERO));
    /// assert_eq!((a.allocated, a.refused_voxels, a.refused_points), (1, 1, 1));
    /// assert_eq!(map.octree.base_of_point(Vec3::new(1.5, 0.5, 0.5)), Some(0));
    /// ```
    pub fn allocate_points(&mut self, points: &[Vec3], camera: Option<Vec3>) -> Allocation {
        use rayon::prelude::*;
        let s = self.octree.voxel_size();
        let keys: Vec<Option<IVec3>> = points.par_iter().map(|&p| crate::key::voxel_key(p, s)).collect();
        if self.config.max_leaves.is_none() {
            let allocated = self.octree.allocate_keys(keys.into_iter().flatten());
            return Allocation {
                allocated,
                ..Default::default()
            };
        }
        let mut slot: crate::key::KeyMap<usize> = crate::key::KeyMap::default();
        let mut new_keys: Vec<IVec3> = Vec::new();
        let mut counts: Vec<usize> = Vec::new();
        for k in keys.into_iter().flatten() {
            if self.octree.base_id(k).is_some() {
                continue;
            }
            let next = new_keys.len();
            let i = *slot.entry(k).or_insert(next);
            if i == next {
                new_keys.push(k);
                counts.push(0);
            }
            counts[i] += 1;
        }
        let admit = self.admit_new_voxels(&new_keys, camera);
        let mut out = Allocation::default();
        for ((&k, &n), ok) in new_keys.iter().zip(&counts).zip(admit) {
            if ok {
                self.octree.allocate_key(k);
                out.allocated += 1;
            } else {
                out.refused_voxels += 1;
                out.refused_points += n;
            }
        }
        out
    }
}
