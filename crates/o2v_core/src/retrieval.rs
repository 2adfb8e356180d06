//! The retrieval map of object instances (O2V-Mapping, section 3.4): every observed mask is an instance candidate
//! (feature, 3D centroid, axis-aligned extent, point count) that merges into the best existing instance when feature
//! similarity over centroid distance is high enough, or opens a new instance.
//!
//! # Merge rule, units and order
//!
//! A candidate `j` (unit feature `f_j`, centroid `c_j` in meters) is scored against every instance `i`:
//!
//! ```text
//! s_i = cos(f_i, f_j) / max(|c_i - c_j|, distance_eps)        [1/m]
//! ```
//!
//! with `|.|` the Euclidean distance in meters and `distance_eps` in meters (default 0.1 m), so the score and `alpha`
//! are in 1/m (default 3.0 / m: identical features merge up to 1/3 m apart; a cosine of 0.6 merges up to 0.2 m). The
//! candidate merges into the instance of highest score (ties: the lowest id) when that score is `> alpha` (strict);
//! otherwise it opens a new instance with the next id. Candidates with fewer than `max(min_points, 1)` points are
//! skipped. Candidates of one call are processed **in the order given**, each seeing the instances created or updated
//! by the ones before it, so two candidates of one frame may merge into the same instance.
//!
//! # Updates on merge
//!
//! With `W_i` the instance weight, `w_j = n_j * confidence_j` the candidate weight (`n_j` its point count), `N_i` the
//! instance point count (all arithmetic in f64, stored as f32):
//! - feature `f_i <- normalise(W_i f_i + w_j f_j)` (when `W_i + w_j == 0`, the unweighted `f_i + f_j`);
//! - weight `W_i <- W_i + w_j`;
//! - centroid `c_i <- (N_i c_i + n_j c_j) / (N_i + n_j)` (point-weighted mean);
//! - extent `<- union` of the two axis-aligned boxes (component-wise min of minima, max of maxima);
//! - point count `N_i <- N_i + n_j`, observations `+1`, first frame `<- min(first, frame_index)`, last frame
//!   `<- max(last, frame_index)`.
//!
//! # Candidate geometry from points
//!
//! [`RetrievalMap::observe_instances`] computes a candidate's centroid as the mean of its points and its extent
//! robustly, per axis, as the [`EXTENT_QUANTILE`] and `1 - EXTENT_QUANTILE` quantiles (2nd and 98th percentile) of
//! its points, with linear interpolation between order statistics: for sorted values `x_0..x_{n-1}` and quantile `q`,
//! `pos = q (n - 1)`, `x_floor(pos) + (x_floor(pos)+1 - x_floor(pos)) (pos - floor(pos))` (numpy's default
//! `np.quantile`). This trims depth-edge outliers that would bloat a min/max box.
//!
//! Scoring costs O(I x D) per candidate (O(M x I x D) per call), run in parallel over instances with rayon when the
//! map is large.

use crate::config::RetrievalConfig;
use crate::error::{O2vError, Result};
use crate::map::VoxelMap;
use glam::Vec3;
use rayon::prelude::*;

/// Quantile used for the robust per-axis extent of a candidate's points (its `1 - q` counterpart is the upper corner).
///
/// ```
/// use glam::Vec3;
/// use o2v_core::retrieval::{EXTENT_QUANTILE, candidate_box};
/// let pts: Vec<Vec3> = (0..=100).map(|i| Vec3::new(i as f32, 0.0, 0.0)).collect(); // x = 0, 1, ..., 100
/// let b = candidate_box(&pts);
/// assert!((b.extent_min.x as f64 - EXTENT_QUANTILE * 100.0).abs() < 1e-5); // 2, not the outlying minimum 0
/// assert!((b.extent_max.x as f64 - (1.0 - EXTENT_QUANTILE) * 100.0).abs() < 1e-5); // 98
/// ```
pub const EXTENT_QUANTILE: f64 = 0.02;

/// Scoring runs in parallel over instances when `instances x dim` is at least this.
const PARALLEL_WORK: usize = 1 << 15;

/// The instances as struct-of-arrays; row `i` of every array is instance id `i` (ids are stable and append-only).
///
/// ```
/// use o2v_core::{RetrievalConfig, RetrievalMap};
/// let mut r = RetrievalMap::new(RetrievalConfig { min_points: 1, ..Default::default() }, 2);
/// let b = o2v_core::retrieval::candidate_box(&[glam::Vec3::ONE; 4]);
/// r.observe_instance_boxes(&[3.0, 4.0], &[0.5], &[b], 7).unwrap();
/// let t = r.table();
/// assert_eq!(t.len(), 1);
/// assert_eq!(t.features, vec![0.6, 0.8]); // row 0, normalised
/// assert_eq!((t.weights[0], t.point_counts[0], t.observations[0]), (2.0, 4, 1)); // weight 4 points x 0.5
/// assert_eq!((t.centroids[0], t.first_frame[0], t.last_frame[0]), (glam::Vec3::ONE, 7, 7));
/// ```
#[derive(Clone, Debug, Default, PartialEq)]
pub struct InstanceTable {
    /// Unit-norm features, `I x D` row-major.
    pub features: Vec<f32>,
    /// Accumulated weight: sum of point count x confidence over the merged candidates.
    pub weights: Vec<f32>,
    /// Point-weighted mean of the merged candidates' centroids, meters.
    pub centroids: Vec<Vec3>,
    /// Minimum corner of the axis-aligned extent, meters.
    pub extent_min: Vec<Vec3>,
    /// Maximum corner of the axis-aligned extent, meters.
    pub extent_max: Vec<Vec3>,
    /// Total point count of the merged candidates.
    pub point_counts: Vec<u64>,
    /// Frame index of the first observation.
    pub first_frame: Vec<u32>,
    /// Frame index of the latest observation.
    pub last_frame: Vec<u32>,
    /// Number of candidates merged into the instance (1 at creation).
    pub observations: Vec<u32>,
}

impl InstanceTable {
    /// Number of instances.
    ///
    /// ```
    /// let t = o2v_core::InstanceTable::default();
    /// assert_eq!(t.len(), 0);
    /// ```
    pub fn len(&self) -> usize {
        self.weights.len()
    }

    /// Whether there are no instances.
    ///
    /// ```
    /// assert!(o2v_core::InstanceTable::default().is_empty());
    /// ```
    pub fn is_empty(&self) -> bool {
        self.weights.is_empty()
    }
}

/// One instance, borrowed from a [`RetrievalMap`].
///
/// ```
/// use glam::Vec3;
/// use o2v_core::{RetrievalConfig, RetrievalMap};
/// let mut r = RetrievalMap::new(RetrievalConfig { min_points: 1, ..Default::default() }, 2);
/// let b = |x: f32, n: usize| o2v_core::retrieval::candidate_box(&vec![Vec3::new(x, 0.0, 0.0); n]);
/// r.observe_instance_boxes(&[1.0, 0.0], &[1.0], &[b(0.0, 1)], 2).unwrap();
/// r.observe_instance_boxes(&[1.0, 0.0], &[1.0], &[b(0.2, 3)], 5).unwrap(); // merges: score 1 / 0.2 m = 5 > 3
/// let i = r.instance(0).unwrap();
/// assert_eq!((i.id, i.point_count, i.observations), (0, 4, 2));
/// assert_eq!((i.first_frame, i.last_frame, i.weight), (2, 5, 4.0));
/// assert!((i.centroid.x - 0.15).abs() < 1e-6); // point-weighted mean (1 x 0 + 3 x 0.2) / 4
/// assert_eq!((i.extent_min.x, i.extent_max.x), (0.0, 0.2)); // the union of the boxes
/// assert_eq!(i.feature, &[1.0, 0.0]);
/// ```
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Instance<'a> {
    /// Instance id.
    pub id: u32,
    /// Unit-norm feature (D values).
    pub feature: &'a [f32],
    /// Accumulated weight (point count x confidence).
    pub weight: f32,
    /// Centroid, meters.
    pub centroid: Vec3,
    /// Minimum corner of the extent, meters.
    pub extent_min: Vec3,
    /// Maximum corner of the extent, meters.
    pub extent_max: Vec3,
    /// Total point count.
    pub point_count: u64,
    /// First frame observed.
    pub first_frame: u32,
    /// Last frame observed.
    pub last_frame: u32,
    /// Number of merged candidates.
    pub observations: u32,
}

/// What happened to one candidate of [`RetrievalMap::observe_instance_boxes`].
///
/// ```
/// use glam::Vec3;
/// use o2v_core::retrieval::{ObservationResult, RetrievalMap, candidate_box};
/// let mut r = RetrievalMap::new(Default::default(), 2); // min_points = 20, alpha = 3 / m
/// let few = candidate_box(&[Vec3::ZERO; 5]);
/// let near = candidate_box(&[Vec3::ZERO; 30]);
/// let same = candidate_box(&[Vec3::X * 0.05; 30]); // 0.05 m from `near`
/// let out = r.observe_instance_boxes(&[1.0, 0.0, 1.0, 0.0, 1.0, 0.0], &[1.0; 3], &[few, near, same], 0).unwrap();
/// assert_eq!(out[0], ObservationResult::Skipped); // 5 points < 20
/// assert_eq!(out[1], ObservationResult::Created(0));
/// assert_eq!(out[2], ObservationResult::Merged { id: 0, score: 10.0 }); // cos 1 / max(0.05 m, 0.1 m)
/// ```
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ObservationResult {
    /// Fewer than `max(min_points, 1)` points: ignored.
    Skipped,
    /// Opened a new instance with this id.
    Created(u32),
    /// Merged into instance `id`, whose score (1/m) was above `alpha`.
    Merged {
        /// The instance merged into.
        id: u32,
        /// Its merge score `cos / max(dist, eps)` in 1/m.
        score: f32,
    },
    /// Would have opened a new instance, but the memory budget is spent ([`crate::budget`]).
    Refused,
}

impl ObservationResult {
    /// The instance the candidate went to, `None` if skipped.
    ///
    /// ```
    /// use o2v_core::retrieval::ObservationResult;
    /// assert_eq!(ObservationResult::Created(3).id(), Some(3));
    /// assert_eq!(ObservationResult::Skipped.id(), None);
    /// ```
    pub fn id(&self) -> Option<u32> {
        match *self {
            ObservationResult::Skipped | ObservationResult::Refused => None,
            ObservationResult::Created(id) | ObservationResult::Merged { id, .. } => Some(id),
        }
    }

    /// Whether the candidate merged into an existing instance.
    ///
    /// ```
    /// use o2v_core::ObservationResult;
    /// assert!(ObservationResult::Merged { id: 2, score: 4.0 }.merged());
    /// assert!(!ObservationResult::Created(2).merged());
    /// ```
    pub fn merged(&self) -> bool {
        matches!(self, ObservationResult::Merged { .. })
    }
}

/// The top-k instances of one text query, best first.
///
/// ```
/// use o2v_core::{RetrievalConfig, RetrievalMap};
/// let mut r = RetrievalMap::new(RetrievalConfig { min_points: 1, ..Default::default() }, 2);
/// let b = o2v_core::retrieval::candidate_box(&[glam::Vec3::ZERO]);
/// let far = o2v_core::retrieval::CandidateBox { centroid: glam::Vec3::X * 5.0, ..b };
/// r.observe_instance_boxes(&[1.0, 0.0, 0.6, 0.8], &[1.0, 1.0], &[b, far], 0).unwrap();
/// let hits = &r.query(&[0.0, 1.0], None, 1).unwrap()[0]; // one text, top 1
/// assert_eq!((hits.ids.clone(), hits.centroids.clone()), (vec![1], vec![glam::Vec3::X * 5.0]));
/// assert!((hits.scores[0] - 0.8).abs() < 1e-6);
/// assert!(hits.relevancy[0].is_nan()); // no negatives given
/// ```
#[derive(Clone, Debug, Default, PartialEq)]
pub struct QueryHits {
    /// Instance ids (at most `top_k`, fewer when the map holds fewer instances).
    pub ids: Vec<u32>,
    /// Cosine of each instance feature with the normalised text feature, descending (ties: ascending id).
    pub scores: Vec<f32>,
    /// LERF relevancy of each hit against the canonical negatives, in `[0, 1]` (NaN when none were given).
    pub relevancy: Vec<f32>,
    /// Centroids of the hits, meters.
    pub centroids: Vec<Vec3>,
    /// Minimum extent corners of the hits.
    pub extent_min: Vec<Vec3>,
    /// Maximum extent corners of the hits.
    pub extent_max: Vec<Vec3>,
}

/// Geometry of one candidate (inputs of [`RetrievalMap::observe_instance_boxes`]).
///
/// ```
/// use glam::Vec3;
/// use o2v_core::retrieval::CandidateBox;
/// let (lo, hi) = (Vec3::splat(-0.5), Vec3::splat(0.5));
/// let c = CandidateBox { centroid: Vec3::ZERO, extent_min: lo, extent_max: hi, point_count: 40 };
/// let mut map = o2v_core::VoxelMap::new(o2v_core::MapConfig { feature_dim: 2, ..Default::default() }).unwrap();
/// assert_eq!(map.observe_instance_boxes(&[1.0, 0.0], &[1.0], &[c], 0).unwrap()[0].id(), Some(0));
/// assert_eq!(map.instances.instance(0).unwrap().extent_max, Vec3::splat(0.5));
/// let inverted = CandidateBox { extent_min: Vec3::ONE, ..c }; // extent_min > extent_max
/// assert!(map.observe_instance_boxes(&[1.0, 0.0], &[1.0], &[inverted], 1).is_err());
/// ```
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CandidateBox {
    /// Centroid, meters.
    pub centroid: Vec3,
    /// Minimum corner, meters.
    pub extent_min: Vec3,
    /// Maximum corner, meters.
    pub extent_max: Vec3,
    /// Number of 3D points behind the candidate.
    pub point_count: u64,
}

/// Object instances observed so far, with their merge settings.
///
/// ```
/// use glam::Vec3;
/// use o2v_core::retrieval::{CandidateBox, RetrievalMap};
/// use o2v_core::RetrievalConfig;
/// let mut r = RetrievalMap::new(RetrievalConfig { min_points: 1, ..Default::default() }, 2);
/// let b = |x: f32| CandidateBox { centroid: Vec3::new(x, 0.0, 0.0), extent_min: Vec3::splat(-1.0),
///                                 extent_max: Vec3::splat(1.0), point_count: 10 };
/// // same feature 0.05 m apart: score 1 / max(0.05, 0.1) = 10 > alpha = 3 -> merge
/// let out = r.observe_instance_boxes(&[1.0, 0.0, 1.0, 0.0], &[1.0, 1.0], &[b(0.0), b(0.05)], 0).unwrap();
/// assert_eq!(out[0].id(), Some(0));
/// assert!(out[1].merged() && out[1].id() == Some(0));
/// // 1 m away: score 1 < 3 -> new instance
/// let out = r.observe_instance_boxes(&[1.0, 0.0], &[1.0], &[b(1.0)], 1).unwrap();
/// assert_eq!(out[0].id(), Some(1));
/// assert_eq!(r.len(), 2);
/// ```
#[derive(Clone, Debug)]
pub struct RetrievalMap {
    /// Merge settings.
    pub config: RetrievalConfig,
    dim: usize,
    table: InstanceTable,
    index: CentroidIndex,
}

/// A candidate can only merge into an instance whose centroid is nearer than `MERGE_RADIUS_SLACK / alpha`: the
/// cosine of two unit features is at most 1 (plus f32 rounding, below 1e-2 for any D <= 65536), so
/// `cos / max(dist, eps) <= alpha` beyond that distance.
const MERGE_RADIUS_SLACK: f32 = 1.01;

/// Below this many instances the merge search scans them all (a BVH query costs more than the scan).
const INDEX_MIN_INSTANCES: usize = 64;

/// The instance centroids in a BVH (`parry3d::partitioning::Bvh`), one point-sized leaf per instance id, moved when
/// a merge moves the centroid; it finds the instances near a candidate without scoring all of them.
#[derive(Clone, Debug, Default)]
struct CentroidIndex {
    bvh: parry3d::partitioning::Bvh,
}

impl CentroidIndex {
    fn build(centroids: &[Vec3]) -> Self {
        let mut index = CentroidIndex::default();
        for (i, &c) in centroids.iter().enumerate() {
            index.set(i as u32, c);
        }
        index
    }

    /// Insert instance `id` at centroid `c`, or move it there.
    fn set(&mut self, id: u32, c: Vec3) {
        self.bvh.insert(parry3d::bounding_volume::Aabb::new(c, c), id);
    }

    /// Replace `out` by the ids of the instances whose centroid lies in the cube of half-side `radius` around `c`
    /// (any order).
    fn near(&self, c: Vec3, radius: f32, out: &mut Vec<u32>) {
        let query = parry3d::bounding_volume::Aabb::new(c - Vec3::splat(radius), c + Vec3::splat(radius));
        out.clear();
        out.extend(self.bvh.intersect_aabb(&query));
    }
}

fn check_config(c: &RetrievalConfig) -> Result<()> {
    if !(c.alpha.is_finite() && c.alpha >= 0.0) {
        return Err(O2vError::invalid(
            "retrieval.alpha",
            format!("expected a finite value >= 0 (1/m), got {}", c.alpha),
        ));
    }
    if !(c.distance_eps.is_finite() && c.distance_eps > 0.0) {
        return Err(O2vError::invalid(
            "retrieval.distance_eps",
            format!("expected > 0 m, got {}", c.distance_eps),
        ));
    }
    Ok(())
}

/// Normalise each `dim`-row of `rows` (f64 norm); error naming `name` for a non-finite or zero row.
fn normalised_rows(name: &'static str, rows: &[f32], dim: usize) -> Result<Vec<f32>> {
    let mut out = rows.to_vec();
    for (r, row) in out.chunks_exact_mut(dim).enumerate() {
        let n2: f64 = row.iter().map(|&v| (v as f64) * (v as f64)).sum();
        if !n2.is_finite() {
            return Err(O2vError::invalid(name, format!("row {r} has non-finite values")));
        }
        if n2 == 0.0 {
            return Err(O2vError::invalid(
                name,
                format!("row {r} has zero norm (features must be non-zero)"),
            ));
        }
        let inv = 1.0 / n2.sqrt();
        row.iter_mut().for_each(|v| *v = (*v as f64 * inv) as f32);
    }
    Ok(out)
}

/// Dot product with 8 independent accumulators (vectorises; the summation order is fixed, so results are
/// deterministic).
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = ca.remainder().iter().zip(cb.remainder()).map(|(x, y)| x * y).sum();
    for (x, y) in ca.zip(cb) {
        for k in 0..8 {
            acc[k] += x[k] * y[k];
        }
    }
    acc.iter().sum::<f32>() + tail
}

fn require_finite_points(name: &'static str, v: &[Vec3]) -> Result<()> {
    match v.iter().position(|p| !p.is_finite()) {
        Some(i) => Err(O2vError::invalid(
            name,
            format!("expected finite values, row {i} is {:?}", v[i]),
        )),
        None => Ok(()),
    }
}

/// Linear-interpolated quantile `q` of `values` (reorders them); `values` must be non-empty.
fn quantile(values: &mut [f32], q: f64) -> f32 {
    let n = values.len();
    let pos = q * (n - 1) as f64;
    let lo = pos.floor() as usize;
    let frac = pos - lo as f64;
    let (_, a, rest) = values.select_nth_unstable_by(lo, f32::total_cmp);
    let a = *a as f64;
    let b = if frac > 0.0 && !rest.is_empty() {
        rest.iter().copied().fold(f32::INFINITY, f32::min) as f64
    } else {
        a
    };
    (a + (b - a) * frac) as f32
}

/// Centroid (mean, f64 accumulation) and robust extent of a non-empty point set.
///
/// ```
/// use glam::Vec3;
/// let pts: Vec<Vec3> = (0..=100).map(|i| Vec3::new(i as f32, 0.0, -(i as f32))).collect();
/// let b = o2v_core::retrieval::candidate_box(&pts);
/// assert_eq!(b.point_count, 101);
/// assert!((b.centroid.x - 50.0).abs() < 1e-6);
/// assert!((b.extent_min.x - 2.0).abs() < 1e-5 && (b.extent_max.x - 98.0).abs() < 1e-5);
/// assert!((b.extent_min.z + 98.0).abs() < 1e-5);
/// ```
pub fn candidate_box(points: &[Vec3]) -> CandidateBox {
    let n = points.len();
    if n == 0 {
        return CandidateBox {
            centroid: Vec3::ZERO,
            extent_min: Vec3::ZERO,
            extent_max: Vec3::ZERO,
            point_count: 0,
        };
    }
    let mut sum = [0.0f64; 3];
    for p in points {
        sum[0] += p.x as f64;
        sum[1] += p.y as f64;
        sum[2] += p.z as f64;
    }
    let centroid = Vec3::new(
        (sum[0] / n as f64) as f32,
        (sum[1] / n as f64) as f32,
        (sum[2] / n as f64) as f32,
    );
    let mut lo = [0.0f32; 3];
    let mut hi = [0.0f32; 3];
    let mut buf = vec![0.0f32; n];
    for axis in 0..3 {
        buf.iter_mut().zip(points).for_each(|(b, p)| *b = p[axis]);
        lo[axis] = quantile(&mut buf, EXTENT_QUANTILE);
        hi[axis] = quantile(&mut buf, 1.0 - EXTENT_QUANTILE);
    }
    CandidateBox {
        centroid,
        extent_min: Vec3::from_array(lo),
        extent_max: Vec3::from_array(hi),
        point_count: n as u64,
    }
}

/// [`candidate_box`] of `points` when they are at least `min_points`, else only their count (a candidate that is
/// skipped needs no geometry).
///
/// ```
/// let b = o2v_core::retrieval::candidate_box_min(&[glam::Vec3::ONE; 3], 5);
/// assert_eq!((b.point_count, b.centroid), (3, glam::Vec3::ZERO));
/// ```
pub fn candidate_box_min(points: &[Vec3], min_points: usize) -> CandidateBox {
    if points.len() < min_points {
        CandidateBox {
            point_count: points.len() as u64,
            ..candidate_box(&[])
        }
    } else {
        candidate_box(points)
    }
}

/// Check CSR offsets: `rows + 1` non-decreasing entries from 0 to `values`; errors name `name`.
///
/// ```
/// use o2v_core::retrieval::check_csr_offsets;
/// assert!(check_csr_offsets("offsets", &[0, 2, 5], 2, 5).is_ok());
/// assert!(check_csr_offsets("offsets", &[0, 3, 2], 2, 2).is_err());
/// ```
pub fn check_csr_offsets(name: &'static str, offsets: &[usize], rows: usize, values: usize) -> Result<()> {
    if offsets.len() != rows + 1 {
        return Err(O2vError::invalid(
            name,
            format!(
                "expected M + 1 = {} offsets for {rows} rows, got {}",
                rows + 1,
                offsets.len()
            ),
        ));
    }
    if offsets[0] != 0 {
        return Err(O2vError::invalid(
            name,
            format!("expected to start at 0, got {}", offsets[0]),
        ));
    }
    if let Some(j) = offsets.windows(2).position(|w| w[1] < w[0]) {
        return Err(O2vError::invalid(
            name,
            format!(
                "expected non-decreasing offsets, got {} then {} at index {j}",
                offsets[j],
                offsets[j + 1]
            ),
        ));
    }
    if offsets[rows] != values {
        return Err(O2vError::invalid(
            name,
            format!(
                "expected the last offset to equal the number of values {values}, got {}",
                offsets[rows]
            ),
        ));
    }
    Ok(())
}

impl RetrievalMap {
    /// An empty retrieval map for features of dimension `dim`.
    ///
    /// ```
    /// let r = o2v_core::RetrievalMap::new(Default::default(), 512);
    /// assert!(r.is_empty() && r.dim() == 512);
    /// ```
    pub fn new(config: RetrievalConfig, dim: usize) -> Self {
        RetrievalMap {
            config,
            dim,
            table: InstanceTable::default(),
            index: CentroidIndex::default(),
        }
    }

    /// Rebuild a map from a saved table (persistence); checks that every array has one row per instance.
    ///
    /// ```
    /// let r = o2v_core::RetrievalMap::new(Default::default(), 4);
    /// let copy = o2v_core::RetrievalMap::from_table(r.config.clone(), 4, r.table().clone()).unwrap();
    /// assert_eq!(copy.len(), 0);
    /// ```
    pub fn from_table(config: RetrievalConfig, dim: usize, table: InstanceTable) -> Result<Self> {
        let n = table.len();
        let lens = [
            table.centroids.len(),
            table.extent_min.len(),
            table.extent_max.len(),
            table.point_counts.len(),
            table.first_frame.len(),
            table.last_frame.len(),
            table.observations.len(),
        ];
        if table.features.len() != n * dim || lens.iter().any(|&l| l != n) {
            return Err(O2vError::invalid(
                "table",
                format!("expected {n} rows in every array and {n} x {dim} feature values"),
            ));
        }
        let index = CentroidIndex::build(&table.centroids);
        Ok(RetrievalMap {
            config,
            dim,
            table,
            index,
        })
    }

    /// Heap bytes of the instance table (every column at its length).
    ///
    /// ```
    /// let r = o2v_core::RetrievalMap::new(Default::default(), 512);
    /// assert_eq!(r.memory_bytes(), 0);
    /// ```
    pub fn memory_bytes(&self) -> usize {
        let t = &self.table;
        t.features.len() * 4 + t.len() * (4 + 3 * 12 + 8 + 3 * 4)
    }

    /// Feature dimension D.
    ///
    /// ```
    /// assert_eq!(o2v_core::RetrievalMap::new(Default::default(), 64).dim(), 64);
    /// ```
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Number of instances (ids are `0..len`).
    ///
    /// ```
    /// assert_eq!(o2v_core::RetrievalMap::new(Default::default(), 4).len(), 0);
    /// ```
    pub fn len(&self) -> usize {
        self.table.len()
    }

    /// Whether no instance exists yet.
    ///
    /// ```
    /// assert!(o2v_core::RetrievalMap::new(Default::default(), 4).is_empty());
    /// ```
    pub fn is_empty(&self) -> bool {
        self.table.is_empty()
    }

    /// All instances as struct-of-arrays.
    ///
    /// ```
    /// let r = o2v_core::RetrievalMap::new(Default::default(), 4);
    /// assert!(r.table().features.is_empty());
    /// ```
    pub fn table(&self) -> &InstanceTable {
        &self.table
    }

    /// Instance `id`, or [`O2vError::NotFound`].
    ///
    /// ```
    /// let r = o2v_core::RetrievalMap::new(Default::default(), 8);
    /// assert!(r.instance(0).is_err());
    /// ```
    pub fn instance(&self, id: u32) -> Result<Instance<'_>> {
        let i = id as usize;
        if i >= self.len() {
            return Err(O2vError::NotFound {
                kind: "instance",
                id: id as i64,
                len: self.len(),
            });
        }
        let t = &self.table;
        Ok(Instance {
            id,
            feature: &t.features[i * self.dim..(i + 1) * self.dim],
            weight: t.weights[i],
            centroid: t.centroids[i],
            extent_min: t.extent_min[i],
            extent_max: t.extent_max[i],
            point_count: t.point_counts[i],
            first_frame: t.first_frame[i],
            last_frame: t.last_frame[i],
            observations: t.observations[i],
        })
    }

    /// Merge score of every instance against a unit feature `f` (`dim` values) at centroid `c`:
    /// `cos / max(dist, eps)` in 1/m, indexed by instance id.
    ///
    /// ```
    /// let mut r = o2v_core::RetrievalMap::new(o2v_core::RetrievalConfig { min_points: 1, ..Default::default() }, 2);
    /// let b = o2v_core::retrieval::candidate_box(&[glam::Vec3::ZERO]);
    /// r.observe_instance_boxes(&[1.0, 0.0], &[1.0], &[b], 0).unwrap();
    /// assert_eq!(r.scores(&[1.0, 0.0], glam::Vec3::new(0.5, 0.0, 0.0)), vec![2.0]); // cos 1 / 0.5 m
    /// ```
    pub fn scores(&self, f: &[f32], c: Vec3) -> Vec<f32> {
        let eps = self.config.distance_eps;
        let score = |(row, ci): (&[f32], &Vec3)| dot(row, f) / ci.distance(c).max(eps);
        let rows = self.table.features.chunks_exact(self.dim.max(1));
        if self.table.features.len() >= PARALLEL_WORK {
            self.table
                .features
                .par_chunks_exact(self.dim.max(1))
                .zip(self.table.centroids.par_iter())
                .map(score)
                .collect()
        } else {
            rows.zip(self.table.centroids.iter()).map(score).collect()
        }
    }

    /// Observe one frame's candidates given their geometry directly. `mask_features` is `M x D` (each row is
    /// normalised here; a zero or non-finite row is an error), `mask_confidence` `M` values `>= 0`, `boxes` `M`
    /// finite boxes with `extent_min <= extent_max`. Candidates are processed in order (see the module docs).
    ///
    /// ```
    /// use o2v_core::retrieval::{RetrievalMap, candidate_box};
    /// let mut r = RetrievalMap::new(o2v_core::RetrievalConfig { min_points: 1, ..Default::default() }, 2);
    /// let b = candidate_box(&[glam::Vec3::ZERO]);
    /// let out = r.observe_instance_boxes(&[1.0, 0.0], &[1.0], &[b], 0).unwrap();
    /// assert_eq!(out[0].id(), Some(0));
    /// assert!(r.observe_instance_boxes(&[0.0, 0.0], &[1.0], &[b], 0).is_err()); // a zero feature
    /// ```
    pub fn observe_instance_boxes(
        &mut self,
        mask_features: &[f32],
        mask_confidence: &[f32],
        boxes: &[CandidateBox],
        frame_index: u32,
    ) -> Result<Vec<ObservationResult>> {
        self.observe_instance_boxes_within(mask_features, mask_confidence, boxes, frame_index, usize::MAX)
    }

    /// [`RetrievalMap::observe_instance_boxes`] creating at most `max_new` instances: a later candidate that would
    /// open one is [`ObservationResult::Refused`] (the memory budget, see [`crate::budget`]); merges are unaffected.
    ///
    /// ```
    /// use o2v_core::retrieval::{ObservationResult, RetrievalMap, candidate_box};
    /// let mut r = RetrievalMap::new(o2v_core::RetrievalConfig { min_points: 1, ..Default::default() }, 2);
    /// let b = candidate_box(&[glam::Vec3::ZERO]);
    /// let far = o2v_core::retrieval::CandidateBox { centroid: glam::Vec3::X * 9.0, ..b };
    /// let out = r.observe_instance_boxes_within(&[1.0, 0.0, 1.0, 0.0], &[1.0, 1.0], &[b, far], 0, 1).unwrap();
    /// assert_eq!(out[1], ObservationResult::Refused);
    /// ```
    pub fn observe_instance_boxes_within(
        &mut self,
        mask_features: &[f32],
        mask_confidence: &[f32],
        boxes: &[CandidateBox],
        frame_index: u32,
        max_new: usize,
    ) -> Result<Vec<ObservationResult>> {
        let features = self.check_candidates(mask_features, mask_confidence, boxes)?;
        Ok(self.observe_checked(&features, mask_confidence, boxes, frame_index, max_new))
    }

    /// Validate one call's candidates (see [`RetrievalMap::observe_instance_boxes`]) without changing the map;
    /// returns their unit features (normalised in f64).
    ///
    /// ```
    /// let r = o2v_core::RetrievalMap::new(Default::default(), 2);
    /// let b = o2v_core::retrieval::candidate_box(&[glam::Vec3::ZERO]);
    /// assert_eq!(r.check_candidates(&[3.0, 4.0], &[1.0], &[b]).unwrap(), vec![0.6, 0.8]);
    /// assert!(r.check_candidates(&[3.0, 4.0], &[-1.0], &[b]).is_err());
    /// ```
    pub fn check_candidates(
        &self,
        mask_features: &[f32],
        mask_confidence: &[f32],
        boxes: &[CandidateBox],
    ) -> Result<Vec<f32>> {
        check_config(&self.config)?;
        let m = boxes.len();
        let d = self.dim;
        if d == 0 {
            return Err(O2vError::invalid(
                "feature_dim",
                "expected a feature dimension >= 1, got 0",
            ));
        }
        if mask_features.len() != m * d {
            return Err(O2vError::invalid(
                "mask_features",
                format!(
                    "expected {m} x {d} values ({m} candidates, feature_dim {d}), got {}",
                    mask_features.len()
                ),
            ));
        }
        if mask_confidence.len() != m {
            return Err(O2vError::invalid(
                "mask_confidence",
                format!("expected {m} values (one per candidate), got {}", mask_confidence.len()),
            ));
        }
        if let Some(i) = mask_confidence.iter().position(|c| !(c.is_finite() && *c >= 0.0)) {
            return Err(O2vError::invalid(
                "mask_confidence",
                format!("expected finite values >= 0, got {} at index {i}", mask_confidence[i]),
            ));
        }
        for (i, b) in boxes.iter().enumerate() {
            if !b.centroid.is_finite() {
                return Err(O2vError::invalid(
                    "centroids",
                    format!("expected finite values, row {i} is {:?}", b.centroid),
                ));
            }
            if !(b.extent_min.is_finite() && b.extent_max.is_finite()) {
                return Err(O2vError::invalid(
                    "extents",
                    format!("expected finite values, row {i} is not"),
                ));
            }
            if b.extent_min.cmpgt(b.extent_max).any() {
                return Err(O2vError::invalid(
                    "extents",
                    format!(
                        "expected extents_min <= extents_max, row {i} has {:?} > {:?}",
                        b.extent_min, b.extent_max
                    ),
                ));
            }
        }
        normalised_rows("mask_features", mask_features, d)
    }

    /// The merge loop over validated candidates (`features` unit rows from [`RetrievalMap::check_candidates`]).
    pub(crate) fn observe_checked(
        &mut self,
        features: &[f32],
        mask_confidence: &[f32],
        boxes: &[CandidateBox],
        frame_index: u32,
        max_new: usize,
    ) -> Vec<ObservationResult> {
        let d = self.dim;
        let min_points = (self.config.min_points as u64).max(1);
        let mut created = 0usize;
        let mut out = Vec::with_capacity(boxes.len());
        for (j, b) in boxes.iter().enumerate() {
            if b.point_count < min_points {
                out.push(ObservationResult::Skipped);
                continue;
            }
            let f = &features[j * d..(j + 1) * d];
            let w = b.point_count as f64 * mask_confidence[j] as f64;
            match self.best_match(f, b.centroid) {
                Some((i, s)) => {
                    self.merge(i as usize, f, w, b, frame_index);
                    out.push(ObservationResult::Merged { id: i, score: s });
                }
                _ if created >= max_new => out.push(ObservationResult::Refused),
                _ => {
                    created += 1;
                    out.push(ObservationResult::Created(self.push(f, w, b, frame_index)));
                }
            }
        }
        out
    }

    /// The instance a candidate with unit feature `f` (`dim` values) at centroid `c` merges into, with its merge
    /// score: the instance of highest score (ties: lowest id) when that score is `> alpha`, else `None` (the
    /// candidate opens a new instance). Only instances within `1.01 / alpha` of `c` can score above `alpha`, so
    /// for maps of 64 instances and more (and `alpha > 0`) only those are scored, found through a BVH of the
    /// centroids (parry3d); the result is that of scoring all of them ([`RetrievalMap::scores`]).
    ///
    /// ```
    /// let mut r = o2v_core::RetrievalMap::new(o2v_core::RetrievalConfig { min_points: 1, ..Default::default() }, 2);
    /// let b = o2v_core::retrieval::candidate_box(&[glam::Vec3::ZERO]);
    /// r.observe_instance_boxes(&[1.0, 0.0], &[1.0], &[b], 0).unwrap();
    /// assert_eq!(r.best_match(&[1.0, 0.0], glam::Vec3::new(0.05, 0.0, 0.0)), Some((0, 10.0)));
    /// assert_eq!(r.best_match(&[1.0, 0.0], glam::Vec3::new(2.0, 0.0, 0.0)), None); // score 0.5 < alpha = 3
    /// ```
    pub fn best_match(&self, f: &[f32], c: Vec3) -> Option<(u32, f32)> {
        let alpha = self.config.alpha;
        if !(alpha > 0.0 && self.len() >= INDEX_MIN_INSTANCES) {
            return self.best_match_by_scan(f, c);
        }
        let mut near = Vec::new();
        self.index.near(c, MERGE_RADIUS_SLACK / alpha, &mut near);
        let (d, eps, t) = (self.dim, self.config.distance_eps, &self.table);
        let score = |i: u32| {
            let row = &t.features[i as usize * d..(i as usize + 1) * d];
            dot(row, f) / t.centroids[i as usize].distance(c).max(eps)
        };
        // highest score, ties: lowest id (the BVH yields ids in any order)
        near.into_iter()
            .map(|i| (i, score(i)))
            .fold(None, |acc: Option<(u32, f32)>, (i, s)| match acc {
                Some((bi, bs)) if bs > s || (bs == s && bi < i) => acc,
                _ => Some((i, s)),
            })
            .filter(|&(_, s)| s > alpha)
    }

    /// [`RetrievalMap::best_match`] by scoring every instance ([`RetrievalMap::scores`]): the merge rule as
    /// written, what `best_match` computes for small maps, and its reference for larger ones.
    ///
    /// ```
    /// let mut r = o2v_core::RetrievalMap::new(o2v_core::RetrievalConfig { min_points: 1, ..Default::default() }, 2);
    /// let b = o2v_core::retrieval::candidate_box(&[glam::Vec3::ZERO]);
    /// r.observe_instance_boxes(&[1.0, 0.0, 1.0, 0.0], &[1.0, 1.0], &[b, b], 0).unwrap(); // the second merges
    /// assert_eq!(r.best_match_by_scan(&[1.0, 0.0], glam::Vec3::ZERO), Some((0, 10.0)));
    /// ```
    pub fn best_match_by_scan(&self, f: &[f32], c: Vec3) -> Option<(u32, f32)> {
        self.scores(f, c)
            .into_iter()
            .enumerate()
            .fold(None, |acc: Option<(u32, f32)>, (i, s)| match acc {
                Some((_, bs)) if bs >= s => acc,
                _ => Some((i as u32, s)),
            })
            .filter(|&(_, s)| s > self.config.alpha)
    }

    /// Observe one frame's candidates from their 3D points, as CSR: candidate `j` owns
    /// `points[point_offsets[j]..point_offsets[j + 1]]` (`point_offsets` has `M + 1` non-decreasing entries from 0 to
    /// `points.len()`). The centroid is the mean of the points and the extent their per-axis 2nd/98th percentile
    /// box (see the module docs); then as [`RetrievalMap::observe_instance_boxes`].
    ///
    /// ```
    /// let mut r = o2v_core::RetrievalMap::new(Default::default(), 2);
    /// let pts = vec![glam::Vec3::ONE; 30];
    /// let out = r.observe_instances(&[0.6, 0.8], &[0.5], &[0, 30], &pts, 4).unwrap();
    /// assert_eq!(out[0].id(), Some(0));
    /// assert!(r.observe_instances(&[0.6, 0.8], &[0.5], &[0, 29], &pts, 4).is_err()); // offsets miss a point
    /// ```
    pub fn observe_instances(
        &mut self,
        mask_features: &[f32],
        mask_confidence: &[f32],
        point_offsets: &[usize],
        points: &[Vec3],
        frame_index: u32,
    ) -> Result<Vec<ObservationResult>> {
        self.observe_instances_within(
            mask_features,
            mask_confidence,
            point_offsets,
            points,
            frame_index,
            usize::MAX,
        )
    }

    /// [`RetrievalMap::observe_instances`] creating at most `max_new` instances (see
    /// [`RetrievalMap::observe_instance_boxes_within`]).
    ///
    /// ```
    /// let mut r = o2v_core::RetrievalMap::new(Default::default(), 2);
    /// let pts = vec![glam::Vec3::ONE; 30];
    /// let out = r.observe_instances_within(&[0.6, 0.8], &[0.5], &[0, 30], &pts, 4, 0).unwrap();
    /// assert_eq!(out[0], o2v_core::ObservationResult::Refused);
    /// assert!(r.is_empty());
    /// ```
    pub fn observe_instances_within(
        &mut self,
        mask_features: &[f32],
        mask_confidence: &[f32],
        point_offsets: &[usize],
        points: &[Vec3],
        frame_index: u32,
        max_new: usize,
    ) -> Result<Vec<ObservationResult>> {
        check_csr_offsets("point_offsets", point_offsets, mask_confidence.len(), points.len())?;
        require_finite_points("points", points)?;
        let min_points = (self.config.min_points as usize).max(1);
        let m = mask_confidence.len();
        let boxes: Vec<CandidateBox> = (0..m)
            .into_par_iter()
            .map(|j| candidate_box_min(&points[point_offsets[j]..point_offsets[j + 1]], min_points))
            .collect();
        self.observe_instance_boxes_within(mask_features, mask_confidence, &boxes, frame_index, max_new)
    }

    fn push(&mut self, f: &[f32], w: f64, b: &CandidateBox, frame: u32) -> u32 {
        let id = self.len() as u32;
        let t = &mut self.table;
        t.features.extend_from_slice(f);
        t.weights.push(w.min(f32::MAX as f64) as f32); // saturates: a saved weight is finite
        t.centroids.push(b.centroid);
        t.extent_min.push(b.extent_min);
        t.extent_max.push(b.extent_max);
        t.point_counts.push(b.point_count);
        t.first_frame.push(frame);
        t.last_frame.push(frame);
        t.observations.push(1);
        self.index.set(id, b.centroid);
        id
    }

    fn merge(&mut self, i: usize, f: &[f32], w: f64, b: &CandidateBox, frame: u32) {
        let d = self.dim;
        let t = &mut self.table;
        let wi = t.weights[i] as f64;
        let (a, c) = if wi + w > 0.0 { (wi, w) } else { (1.0, 1.0) };
        let row = &mut t.features[i * d..(i + 1) * d];
        let mixed: Vec<f64> = row.iter().zip(f).map(|(&x, &y)| a * x as f64 + c * y as f64).collect();
        let norm = mixed.iter().map(|v| v * v).sum::<f64>().sqrt();
        if norm > 0.0 {
            row.iter_mut().zip(&mixed).for_each(|(r, v)| *r = (v / norm) as f32);
        }
        t.weights[i] = (wi + w).min(f32::MAX as f64) as f32;
        let ni = t.point_counts[i] as f64;
        let nj = b.point_count as f64;
        let ci = t.centroids[i].as_dvec3();
        t.centroids[i] = ((ci * ni + b.centroid.as_dvec3() * nj) / (ni + nj)).as_vec3();
        self.index.set(i as u32, t.centroids[i]);
        t.extent_min[i] = t.extent_min[i].min(b.extent_min);
        t.extent_max[i] = t.extent_max[i].max(b.extent_max);
        t.point_counts[i] = t.point_counts[i].saturating_add(b.point_count);
        t.last_frame[i] = t.last_frame[i].max(frame);
        t.first_frame[i] = t.first_frame[i].min(frame);
        t.observations[i] = t.observations[i].saturating_add(1);
    }

    /// Top-`top_k` instances for each of `T` text features (`text_features` is `T x D`, each row normalised here):
    /// score = cosine with the instance feature, sorted descending, ties by ascending id. Each result holds
    /// `min(top_k, len)` hits, with the LERF relevancy of each hit against `negative_features` (`Nn x D`, at least
    /// one row, normalised here): `min_j sigmoid(10 (c - c_j))` with `c` the score and `c_j` the cosine of the
    /// instance feature with negative `j` ([`crate::relevance::lerf_relevancy`]); NaN when `negative_features` is
    /// `None`. Cost: `O(I x D)` per text for the scores, `O(top_k x Nn x D)` for the relevancy.
    ///
    /// ```
    /// let mut r = o2v_core::RetrievalMap::new(o2v_core::RetrievalConfig { min_points: 1, ..Default::default() }, 2);
    /// let b = o2v_core::retrieval::candidate_box(&[glam::Vec3::ZERO]);
    /// let far = o2v_core::retrieval::CandidateBox { centroid: glam::Vec3::X * 5.0, ..b };
    /// r.observe_instance_boxes(&[1.0, 0.0, 0.0, 1.0], &[1.0, 1.0], &[b, far], 0).unwrap();
    /// let hits = r.query(&[0.0, 2.0], Some(&[1.0, 0.0]), 5).unwrap();
    /// assert_eq!(hits[0].ids, vec![1, 0]);
    /// assert_eq!(hits[0].scores, vec![1.0, 0.0]);
    /// // instance 1 is the text (cos 1) and orthogonal to the negative (cos 0): sigmoid(10)
    /// assert!((hits[0].relevancy[0] - o2v_core::relevance::sigmoid(10.0)).abs() < 1e-6);
    /// assert!(r.query(&[0.0, 2.0], None, 1).unwrap()[0].relevancy[0].is_nan());
    /// ```
    pub fn query(
        &self,
        text_features: &[f32],
        negative_features: Option<&[f32]>,
        top_k: usize,
    ) -> Result<Vec<QueryHits>> {
        let d = self.dim;
        if d == 0 || text_features.len() % d != 0 {
            return Err(O2vError::invalid(
                "text_features",
                format!("expected T x {d} values, got {}", text_features.len()),
            ));
        }
        let texts = normalised_rows("text_features", text_features, d)?;
        let negatives = match negative_features {
            None => None,
            Some([]) => {
                return Err(O2vError::invalid(
                    "negative_features",
                    "expected at least one canonical negative (or none at all)",
                ));
            }
            Some(n) if n.len() % d != 0 => {
                return Err(O2vError::invalid(
                    "negative_features",
                    format!("expected Nn x {d} values, got {}", n.len()),
                ));
            }
            Some(n) => Some(normalised_rows("negative_features", n, d)?),
        };
        let t = &self.table;
        let k = top_k.min(self.len());
        Ok(texts
            .par_chunks_exact(d)
            .map(|q| {
                let scores: Vec<f32> = if t.features.len() >= PARALLEL_WORK {
                    t.features.par_chunks_exact(d).map(|row| dot(row, q)).collect()
                } else {
                    t.features.chunks_exact(d).map(|row| dot(row, q)).collect()
                };
                let mut order: Vec<u32> = (0..self.len() as u32).collect();
                let cmp = |a: &u32, b: &u32| scores[*b as usize].total_cmp(&scores[*a as usize]).then(a.cmp(b));
                if k < order.len() && k > 0 {
                    order.select_nth_unstable_by(k - 1, cmp);
                }
                order.truncate(k);
                order.sort_unstable_by(cmp);
                let relevancy = order
                    .iter()
                    .map(|&i| match &negatives {
                        None => f32::NAN,
                        Some(neg) => {
                            let row = &t.features[i as usize * d..(i as usize + 1) * d];
                            let cos_neg: Vec<f32> = neg.chunks_exact(d).map(|n| dot(row, n)).collect();
                            crate::relevance::lerf_relevancy(scores[i as usize], &cos_neg)
                        }
                    })
                    .collect();
                QueryHits {
                    scores: order.iter().map(|&i| scores[i as usize]).collect(),
                    relevancy,
                    centroids: order.iter().map(|&i| t.centroids[i as usize]).collect(),
                    extent_min: order.iter().map(|&i| t.extent_min[i as usize]).collect(),
                    extent_max: order.iter().map(|&i| t.extent_max[i as usize]).collect(),
                    ids: order,
                }
            })
            .collect())
    }
}

/// Error naming `name` unless every point lies in the map's grid range (the rule of
/// [`crate::key::voxel_key`]: `|p| / voxel_size < 1e7` per axis, the rule by which frame integration rejects
/// points as out of range).
fn require_in_grid(name: &'static str, points: impl Iterator<Item = Vec3>, voxel_size: f32) -> Result<()> {
    for (i, p) in points.enumerate() {
        if crate::key::voxel_key(p, voxel_size).is_none() {
            return Err(O2vError::invalid(
                name,
                format!(
                    "expected points within the map's grid range (|x|, |y|, |z| < {:.3e} m = 1e7 voxels), row {i} \
                     is {p}",
                    crate::key::MAX_GRID_COORD as f64 * voxel_size as f64
                ),
            ));
        }
    }
    Ok(())
}

impl VoxelMap {
    /// New instances the feature budget still admits (`usize::MAX` when unbounded), see [`crate::budget`].
    ///
    /// ```
    /// let config = o2v_core::MapConfig { feature_dim: 4, max_feature_bytes: Some(40), ..Default::default() };
    /// assert_eq!(o2v_core::VoxelMap::new(config).unwrap().instance_room(), 2); // 16 bytes each
    /// ```
    pub fn instance_room(&self) -> usize {
        match self.config.max_feature_bytes {
            None => usize::MAX,
            Some(_) => self.feature_bytes_left() / (self.config.feature_dim * 4).max(1),
        }
    }

    /// [`RetrievalMap::observe_instances`] on this map's instances, within the memory budget; points must also lie
    /// in the map's grid range (finite points too far out for the grid are an error naming `points`, the rule
    /// by which [`VoxelMap::integrate_points`] rejects them).
    ///
    /// ```
    /// use o2v_core::{MapConfig, VoxelMap};
    /// let mut m = VoxelMap::new(MapConfig { feature_dim: 2, ..Default::default() }).unwrap();
    /// let mut pts = vec![glam::Vec3::ONE; 30];
    /// assert_eq!(m.observe_instances(&[0.6, 0.8], &[0.5], &[0, 30], &pts, 4).unwrap()[0].id(), Some(0));
    /// pts[3].x = 1e9; // finite, but beyond the grid
    /// assert!(m.observe_instances(&[0.6, 0.8], &[0.5], &[0, 30], &pts, 5).is_err());
    /// ```
    pub fn observe_instances(
        &mut self,
        mask_features: &[f32],
        mask_confidence: &[f32],
        point_offsets: &[usize],
        points: &[Vec3],
        frame_index: u32,
    ) -> Result<Vec<ObservationResult>> {
        require_finite_points("points", points)?;
        require_in_grid("points", points.iter().copied(), self.octree.voxel_size())?;
        let room = self.instance_room();
        self.instances.observe_instances_within(
            mask_features,
            mask_confidence,
            point_offsets,
            points,
            frame_index,
            room,
        )
    }

    /// [`RetrievalMap::observe_instance_boxes`] on this map's instances, within the memory budget; centroids and
    /// extents must lie in the map's grid range (see [`VoxelMap::observe_instances`]).
    ///
    /// ```
    /// use o2v_core::{MapConfig, VoxelMap};
    /// let mut m = VoxelMap::new(MapConfig { feature_dim: 2, ..Default::default() }).unwrap();
    /// let b = o2v_core::retrieval::candidate_box(&[glam::Vec3::ONE; 30]);
    /// assert!(m.observe_instance_boxes(&[1.0, 0.0], &[1.0], &[b], 0).is_ok());
    /// let far = o2v_core::retrieval::CandidateBox { extent_max: glam::Vec3::splat(1e9), ..b };
    /// assert!(m.observe_instance_boxes(&[1.0, 0.0], &[1.0], &[far], 0).is_err());
    /// ```
    pub fn observe_instance_boxes(
        &mut self,
        mask_features: &[f32],
        mask_confidence: &[f32],
        boxes: &[CandidateBox],
        frame_index: u32,
    ) -> Result<Vec<ObservationResult>> {
        let vs = self.octree.voxel_size();
        for (name, pick) in [
            (
                "centroids",
                (|b: &CandidateBox| b.centroid) as fn(&CandidateBox) -> Vec3,
            ),
            ("extents_min", |b| b.extent_min),
            ("extents_max", |b| b.extent_max),
        ] {
            require_finite_points(name, &boxes.iter().map(pick).collect::<Vec<_>>())?;
            require_in_grid(name, boxes.iter().map(pick), vs)?;
        }
        let room = self.instance_room();
        self.instances
            .observe_instance_boxes_within(mask_features, mask_confidence, boxes, frame_index, room)
    }

    /// [`RetrievalMap::query`] on this map's instances: the top-k instances per text feature with their cosine,
    /// LERF relevancy against `negative_features`, centroid and extent, in one call.
    ///
    /// ```
    /// use o2v_core::{MapConfig, VoxelMap};
    /// let mut m = VoxelMap::new(MapConfig { feature_dim: 2, ..Default::default() }).unwrap();
    /// m.observe_instances(&[1.0, 0.0], &[1.0], &[0, 30], &[glam::Vec3::ONE; 30], 0).unwrap();
    /// let hits = m.query_instances(&[1.0, 0.0], Some(&[0.0, 1.0]), 3).unwrap();
    /// assert_eq!((hits[0].ids.clone(), hits[0].centroids[0]), (vec![0], glam::Vec3::ONE));
    /// ```
    pub fn query_instances(
        &self,
        text_features: &[f32],
        negative_features: Option<&[f32]>,
        top_k: usize,
    ) -> Result<Vec<QueryHits>> {
        self.instances.query(text_features, negative_features, top_k)
    }
}

use crate::codec::{Decoder, Encoder};

/// Largest deviation from 1 of the norm of a saved instance feature (instance features are renormalised in f64 on
/// every merge, so a map's rows are unit within f32 rounding, far below this).
///
/// ```
/// assert!(o2v_core::retrieval::UNIT_NORM_TOLERANCE < 1e-2);
/// ```
pub const UNIT_NORM_TOLERANCE: f64 = 1e-3;

fn flat(v: &[Vec3]) -> Vec<f32> {
    v.iter().flat_map(|p| p.to_array()).collect()
}

fn unflat(d: &Decoder, v: Vec<f32>, what: &str) -> Result<Vec<Vec3>> {
    if v.len() % 3 != 0 {
        return Err(d.error(what, format!("{} values, not a multiple of 3", v.len())));
    }
    Ok(v.chunks_exact(3).map(|c| Vec3::new(c[0], c[1], c[2])).collect())
}

/// The value checks of [`RetrievalMap::decode`] on a table whose lengths already agree.
/// A decoded instance's centroid and extents must lie in the map's grid range, as
/// [`VoxelMap::observe_instance_boxes`] requires of every box it is given: a map file cannot hold an instance the
/// API would refuse (found by the map decoder fuzz: an extent at 1e30 m loaded, then observing it again failed).
fn check_instance_boxes_in_grid(d: &Decoder, t: &InstanceTable, voxel_size: f32) -> Result<()> {
    for (name, column) in [
        ("centroids", &t.centroids),
        ("extent_min", &t.extent_min),
        ("extent_max", &t.extent_max),
    ] {
        require_in_grid(name, column.iter().copied(), voxel_size).map_err(|e| d.error(name, e.to_string()))?;
    }
    Ok(())
}

fn check_instance_values(d: &Decoder, t: &InstanceTable, dim: usize) -> Result<()> {
    for (i, row) in t.features.chunks_exact(dim.max(1)).enumerate() {
        let norm = row.iter().map(|&v| v as f64 * v as f64).sum::<f64>().sqrt();
        if (norm - 1.0).abs() > UNIT_NORM_TOLERANCE {
            return Err(d.error(
                "features",
                format!("instance {i} has a feature of norm {norm} (expected 1 within {UNIT_NORM_TOLERANCE})"),
            ));
        }
    }
    for i in 0..t.len() {
        if t.extent_min[i].cmpgt(t.extent_max[i]).any() {
            return Err(d.error(
                "extent",
                format!(
                    "instance {i} has extent_min {:?} > extent_max {:?}",
                    t.extent_min[i], t.extent_max[i]
                ),
            ));
        }
        if t.point_counts[i] == 0 || t.observations[i] == 0 {
            return Err(d.error(
                "point_counts/observations",
                format!(
                    "instance {i} has {} points and {} observations (expected >= 1 each)",
                    t.point_counts[i], t.observations[i]
                ),
            ));
        }
        if t.first_frame[i] > t.last_frame[i] {
            return Err(d.error(
                "first_frame/last_frame",
                format!(
                    "instance {i} was first seen in frame {} after its last frame {}",
                    t.first_frame[i], t.last_frame[i]
                ),
            ));
        }
    }
    Ok(())
}

impl RetrievalMap {
    /// Write the instances section of a saved map (tag `INST`, the count, then every column of the
    /// [`InstanceTable`]; floats keep their bit patterns, so save -> load is bit for bit; `u64` point counts as
    /// (low, high) `u32` pairs).
    ///
    /// ```
    /// use o2v_core::{RetrievalMap, codec::{Decoder, Encoder}};
    /// let mut r = RetrievalMap::new(o2v_core::RetrievalConfig { min_points: 1, ..Default::default() }, 2);
    /// let b = o2v_core::retrieval::candidate_box(&[glam::Vec3::ONE]);
    /// r.observe_instance_boxes(&[3.0, 4.0], &[1.0], &[b], 0).unwrap();
    /// let mut e = Encoder::default();
    /// r.encode(&mut e);
    /// let config = o2v_core::MapConfig { feature_dim: 2, retrieval: r.config.clone(), ..Default::default() };
    /// assert_eq!(RetrievalMap::decode(&mut Decoder::new(&e.buf), &config).unwrap().table(), r.table());
    /// ```
    pub fn encode(&self, e: &mut Encoder) {
        let t = &self.table;
        e.tag(b"INST");
        e.u64(t.len() as u64);
        e.f32s(&t.features);
        e.f32s(&t.weights);
        e.f32s(&flat(&t.centroids));
        e.f32s(&flat(&t.extent_min));
        e.f32s(&flat(&t.extent_max));
        let counts: Vec<u32> = t
            .point_counts
            .iter()
            .flat_map(|&c| [c as u32, (c >> 32) as u32])
            .collect();
        e.u32s(&counts);
        e.u32s(&t.first_frame);
        e.u32s(&t.last_frame);
        e.u32s(&t.observations);
    }

    /// Read the instances section written by [`RetrievalMap::encode`] for a map of settings `config`. Inconsistent
    /// lengths and values the format does not allow (a non-finite float, a feature that is not unit, a negative
    /// weight, `extent_min > extent_max`, zero points or observations, `first_frame > last_frame`) are an
    /// [`O2vError::Format`] naming the field.
    ///
    /// ```
    /// use o2v_core::{MapConfig, VoxelMap};
    /// let mut m = VoxelMap::new(MapConfig { feature_dim: 2, ..Default::default() }).unwrap();
    /// let pts = vec![glam::Vec3::ONE; 30];
    /// m.observe_instances(&[0.6, 0.8], &[0.5], &[0, 30], &pts, 4).unwrap();
    /// let back = VoxelMap::from_bytes(&m.to_bytes()).unwrap();
    /// assert_eq!(back.instances.table(), m.instances.table());
    /// ```
    pub fn decode(d: &mut Decoder, config: &crate::MapConfig) -> Result<Self> {
        d.tag(b"INST")?;
        let n = d.u64("count")?;
        let finite_non_negative = |w: f32| w.is_finite() && w >= 0.0;
        let features = d.finite_f32s("features")?;
        let weights = d.f32s_where("weights", "finite and >= 0", finite_non_negative)?;
        let centroids = d.finite_f32s("centroids")?;
        let centroids = unflat(d, centroids, "centroids")?;
        let extent_min = d.finite_f32s("extent_min")?;
        let extent_min = unflat(d, extent_min, "extent_min")?;
        let extent_max = d.finite_f32s("extent_max")?;
        let extent_max = unflat(d, extent_max, "extent_max")?;
        let counts = d.u32s("point_counts")?;
        if counts.len() % 2 != 0 {
            return Err(d.error("point_counts", "an odd number of words (expected (low, high) pairs)"));
        }
        let point_counts = counts
            .chunks_exact(2)
            .map(|c| c[0] as u64 | ((c[1] as u64) << 32))
            .collect();
        let table = InstanceTable {
            features,
            weights,
            centroids,
            extent_min,
            extent_max,
            point_counts,
            first_frame: d.u32s("first_frame")?,
            last_frame: d.u32s("last_frame")?,
            observations: d.u32s("observations")?,
        };
        if table.len() as u64 != n {
            return Err(d.error(
                "count",
                format!("the header says {n} instances, the columns hold {}", table.len()),
            ));
        }
        let map = RetrievalMap::from_table(config.retrieval.clone(), config.feature_dim, table)
            .map_err(|e| d.error("columns", format!("inconsistent lengths ({e})")))?;
        check_instance_values(d, &map.table, map.dim)?;
        check_instance_boxes_in_grid(d, &map.table, config.voxel_size)?;
        Ok(map)
    }
}
