//! Frame integration: back-projection, allocation, adaptive splitting and multi-view voting.
//!
//! [`VoxelMap::integrate_frame`] back-projects the valid depth pixels of one frame to world points and hands them to
//! [`VoxelMap::integrate_points`], which
//! 1. allocates the base voxels the points fall in (new ids in the order of their first point);
//! 2. groups the points of each leaf into `(leaf, scale, mask)` pairs with pixel counts: points are grouped by base
//!    voxel with a counting sort over runs of consecutive points in one voxel (one hash lookup per run), only the
//!    points of base voxels that have split descend the octree (a counting sort by child per level), and each
//!    leaf's `(scale, mask)` labels are counted in a dense per-worker table: cost O(pixels), never pixels x D;
//! 3. **splits** every leaf that can still split ([`crate::Octree::can_split`]) and that received, at some scale `s`,
//!    two masks `a != b` of that scale, each covering at least `split_min_pixels` of its points, whose features have
//!    `cos(f_a, f_b) < split_threshold` (masks of different scales are not compared: they nest by design). Split
//!    leaves ascend in id order through [`VoxelMap::split_node`] (children inherit the queues), their points are
//!    regrouped into the children, and the test repeats on the children down to `max_depth`;
//! 4. casts one vote per final `(leaf, scale, mask)` pair with weight `k = count x mask_confidence[mask]` (votes of
//!    one queue in ascending mask order; zero-weight votes are skipped), see [`crate::features`].
//!
//! Camera model: OpenCV pinhole (x right, y down, z forward). Pixel `(u, v)` (column, row) has its center at the
//! integer coordinates `(u, v)` as in OpenCV, so a pixel of depth `z` back-projects to
//! `((u - cx) / fx * z, (v - cy) / fy * z, z)` in the camera frame and to `R p + t` in the world
//! (`T_wc = [[R, t], [0, 1]]`, camera to world). The arithmetic is plain f32 in that order (no fused multiply-add),
//! which the numpy reference mirrors exactly.

use crate::error::{O2vError, Result};
use crate::features::{Vote, dot, normalize_in_place};
use crate::key::{KeyMap, grid_floor, voxel_key};
use crate::map::VoxelMap;
use crate::octree::{NO_NODE, Octree};
use crate::retrieval::{CandidateBox, ObservationResult};
use glam::{IVec3, Vec3};
use rayon::prelude::*;

/// Counters of one integration.
///
/// ```
/// use glam::Vec3;
/// use o2v_core::fusion::MaskObservations;
/// let config = o2v_core::MapConfig { feature_dim: 2, num_scales: 1, ..Default::default() };
/// let mut map = o2v_core::VoxelMap::new(config).unwrap();
/// let points = [Vec3::splat(0.05), Vec3::splat(f32::NAN), Vec3::new(1e9, 0.0, 0.0), Vec3::splat(0.06)];
/// let masks = MaskObservations { label_maps: &[0, 0, 0, -1], features: &[1.0, 0.0], confidence: &[1.0] };
/// let s = map.integrate_points(&points, &masks, 0).unwrap();
/// assert_eq!((s.pixels_total, s.pixels_used), (4, 2));
/// assert_eq!((s.rejected_invalid, s.rejected_out_of_range, s.rejected_unlabeled), (1, 1, 1));
/// assert_eq!((s.voxels_allocated, s.pairs, s.votes, s.splits), (1, 1, 1, 0));
/// assert!(!s.budget_reached());
/// ```
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct IntegrationStats {
    /// Input pixels (`H * W`) or points.
    pub pixels_total: u64,
    /// Pixels that landed in a voxel (used for allocation; includes unlabeled ones).
    pub pixels_used: u64,
    /// Pixels with NaN or infinite depth (points with a non-finite coordinate).
    pub rejected_invalid: u64,
    /// Pixels with depth <= 0 (no measurement).
    pub rejected_nonpositive: u64,
    /// Pixels with depth outside `[depth_min, depth_max]`, or points too far from the origin for the grid.
    pub rejected_out_of_range: u64,
    /// Used pixels with label -1 at every scale (they still allocate voxels, but cast no vote).
    pub rejected_unlabeled: u64,
    /// Base voxels newly allocated.
    pub voxels_allocated: u64,
    /// Leaves split.
    pub splits: u64,
    /// Votes cast (pairs with positive weight).
    pub votes: u64,
    /// `(leaf, scale, mask)` pairs after splitting.
    pub pairs: u64,
    /// New base voxels refused by the leaf budget ([`crate::budget`]).
    pub budget_refused_voxels: u64,
    /// Pixels (points) dropped because their base voxel was refused (not counted in `pixels_used`).
    pub budget_refused_points: u64,
    /// Splits refused by the leaf or feature budget (the leaf stays whole and takes the votes).
    pub budget_refused_splits: u64,
    /// Votes dropped because their (leaf, scale) queue could not be opened within the feature budget.
    pub budget_refused_votes: u64,
}

impl IntegrationStats {
    /// Whether this integration refused any growth for the memory budget.
    ///
    /// ```
    /// let mut s = o2v_core::fusion::IntegrationStats::default();
    /// assert!(!s.budget_reached());
    /// s.budget_refused_splits = 1;
    /// assert!(s.budget_reached());
    /// ```
    pub fn budget_reached(&self) -> bool {
        self.budget_refused_voxels + self.budget_refused_points + self.budget_refused_splits + self.budget_refused_votes
            > 0
    }
}

/// A depth image with its pinhole intrinsics and camera-to-world pose (both row-major).
///
/// ```
/// use o2v_core::fusion::{DepthFrame, MaskObservations};
/// let mut map = o2v_core::VoxelMap::new(o2v_core::MapConfig { num_scales: 1, ..Default::default() }).unwrap();
/// // a 2 x 1 image at depth 2 m, fx = fy = 10, principal point (0, 0), the camera 1 m up the world z axis
/// let frame = DepthFrame {
///     depth: &[2.0, 2.0], width: 2, height: 1,
///     intrinsics: [10.0, 0.0, 0.0, 0.0, 10.0, 0.0, 0.0, 0.0, 1.0],
///     pose: [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 1.0],
/// };
/// let no_masks = MaskObservations { label_maps: &[-1, -1], features: &[], confidence: &[] };
/// let stats = map.integrate_frame(&frame, &no_masks, 0).unwrap();
/// assert_eq!(stats.voxels_allocated, 2);
/// // pixel (1, 0) back-projects to ((1 - 0) / 10 * 2, 0, 2) + (0, 0, 1)
/// assert_eq!(map.octree.base_of_point(glam::Vec3::new(0.2, 0.0, 3.0)), Some(1));
/// ```
#[derive(Clone, Copy, Debug)]
pub struct DepthFrame<'a> {
    /// `(H, W)` depth in meters, row-major.
    pub depth: &'a [f32],
    /// Image width W.
    pub width: usize,
    /// Image height H.
    pub height: usize,
    /// `K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`, row-major.
    pub intrinsics: [f32; 9],
    /// `T_wc`, camera to world, row-major 4x4.
    pub pose: [f32; 16],
}

/// The masks of one frame: per-pixel (or per-point) labels at each scale, and per-mask features and confidences.
///
/// ```
/// use glam::Vec3;
/// use o2v_core::fusion::MaskObservations;
/// let config = o2v_core::MapConfig { feature_dim: 2, num_scales: 2, ..Default::default() };
/// let mut map = o2v_core::VoxelMap::new(config).unwrap();
/// let points = [Vec3::splat(0.05), Vec3::splat(0.06)]; // one voxel
/// // scale 0: both points in mask 0; scale 1: the first point in mask 0, the second in none
/// let masks = MaskObservations { label_maps: &[0, 0, 0, -1], features: &[3.0, 4.0], confidence: &[0.5] };
/// let stats = map.integrate_points(&points, &masks, 0).unwrap();
/// assert_eq!(stats.votes, 2);
/// assert_eq!(map.queues.entries(0, 0).weights, vec![1.0]); // 2 points x confidence 0.5
/// assert_eq!(map.queues.entries(0, 1).weights, vec![0.5]); // 1 point x 0.5
/// ```
#[derive(Clone, Copy, Debug)]
pub struct MaskObservations<'a> {
    /// `(S, N)` mask ids, scale-major (`N = H * W` for a frame); -1 = no mask.
    pub label_maps: &'a [i32],
    /// `(M, D)` mask features (any non-zero length; normalised here).
    pub features: &'a [f32],
    /// `(M,)` mask confidences (finite, >= 0).
    pub confidence: &'a [f32],
}

/// The pixels of each mask of a frame, as CSR over flat pixel indices `v * W + u` (inputs of
/// [`VoxelMap::integrate_semantic_frame`]).
///
/// ```
/// // mask 0 covers pixels 0 and 1, mask 1 covers pixel 5
/// let p = o2v_core::fusion::MaskPixels { offsets: &[0, 2, 3], pixels: &[0, 1, 5] };
/// assert_eq!(p.offsets.len() - 1, 2);
/// ```
#[derive(Clone, Copy, Debug)]
pub struct MaskPixels<'a> {
    /// `M + 1` non-decreasing offsets from 0 to `pixels.len()`: mask `j` owns `pixels[offsets[j]..offsets[j + 1]]`.
    pub offsets: &'a [usize],
    /// Flat pixel indices `v * W + u`, each below `H x W` (any order; points keep it).
    pub pixels: &'a [u32],
}

/// What [`VoxelMap::integrate_semantic_frame`] did: the voxel counters and what became of each mask's candidate.
///
/// ```
/// use o2v_core::ObservationResult;
/// use o2v_core::fusion::{DepthFrame, MaskObservations, MaskPixels};
/// let config = o2v_core::MapConfig { feature_dim: 2, num_scales: 1, ..Default::default() };
/// let mut map = o2v_core::VoxelMap::new(config).unwrap();
/// let depth = [1.0f32; 64];
/// let frame = DepthFrame {
///     depth: &depth, width: 8, height: 8,
///     intrinsics: [20.0, 0.0, 4.0, 0.0, 20.0, 4.0, 0.0, 0.0, 1.0],
///     pose: [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0],
/// };
/// let masks = MaskObservations { label_maps: &[0; 64], features: &[1.0, 0.0, 0.0, 1.0], confidence: &[1.0, 1.0] };
/// let all: Vec<u32> = (0..64).collect();
/// // mask 0 owns all 64 pixels, mask 1 only 3 (fewer than min_points = 20)
/// let pixels = MaskPixels { offsets: &[0, 64, 67], pixels: &[all.as_slice(), &[0, 1, 2]].concat() };
/// let out = map.integrate_semantic_frame(&frame, &masks, &pixels, 1, 0).unwrap();
/// assert_eq!(out.instances, vec![ObservationResult::Created(0), ObservationResult::Skipped]);
/// assert_eq!(out.instance_counts(), (1, 0, 0));
/// // x and y span -0.2..=0.15 m: 3 x 3 voxels of 0.16 m, each with one vote of mask 0
/// assert_eq!((out.stats.pixels_used, out.stats.voxels_allocated, out.stats.votes), (64, 9, 9));
/// ```
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SemanticFrameResult {
    /// Counters of the voxel integration.
    pub stats: IntegrationStats,
    /// One result per mask, in mask order.
    pub instances: Vec<ObservationResult>,
}

impl SemanticFrameResult {
    /// How many candidates opened an instance, merged into one, and were refused by the memory budget.
    ///
    /// ```
    /// use o2v_core::ObservationResult;
    /// let r = o2v_core::fusion::SemanticFrameResult {
    ///     instances: vec![ObservationResult::Created(0), ObservationResult::Skipped, ObservationResult::Refused],
    ///     ..Default::default()
    /// };
    /// assert_eq!(r.instance_counts(), (1, 0, 1));
    /// ```
    pub fn instance_counts(&self) -> (usize, usize, usize) {
        let count = |f: fn(&ObservationResult) -> bool| self.instances.iter().filter(|o| f(o)).count();
        (
            count(|o| matches!(o, ObservationResult::Created(_))),
            count(|o| o.merged()),
            count(|o| matches!(o, ObservationResult::Refused)),
        )
    }
}

/// Validated pinhole intrinsics.
///
/// ```
/// use o2v_core::fusion::Intrinsics;
/// let k = Intrinsics::from_matrix(&[500.0, 0.0, 320.0, 0.0, 480.0, 240.0, 0.0, 0.0, 1.0]).unwrap();
/// assert_eq!((k.fx, k.fy, k.cx, k.cy), (500.0, 480.0, 320.0, 240.0));
/// // the camera-frame x of pixel column u = 400 at depth 2 m, as integration computes it
/// assert_eq!((400.0 - k.cx) / k.fx * 2.0, 0.32);
/// ```
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Intrinsics {
    /// Focal length in pixels along x.
    pub fx: f32,
    /// Focal length in pixels along y.
    pub fy: f32,
    /// Principal point x (pixels).
    pub cx: f32,
    /// Principal point y (pixels).
    pub cy: f32,
}

impl Intrinsics {
    /// Check a row-major `K`: finite, `fx, fy > 0`, zero skew and the layout `[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`
    /// (off-diagonal zeros within `1e-6 * max(1, fx, fy)`, `K[2][2] = 1` within `1e-6`). Errors name `K`.
    ///
    /// ```
    /// use o2v_core::fusion::Intrinsics;
    /// assert!(Intrinsics::from_matrix(&[500.0, 0.0, 320.0, 0.0, 500.0, 240.0, 0.0, 0.0, 1.0]).is_ok());
    /// assert!(Intrinsics::from_matrix(&[500.0, 0.0, 0.0, 0.0, 500.0, 0.0, 320.0, 240.0, 1.0]).is_err()); // transposed
    /// ```
    pub fn from_matrix(k: &[f32; 9]) -> Result<Self> {
        if k.iter().any(|v| !v.is_finite()) {
            return Err(O2vError::invalid("K", format!("expected finite values, got {k:?}")));
        }
        let (fx, fy) = (k[0], k[4]);
        if !(fx > 0.0 && fy > 0.0) {
            return Err(O2vError::invalid(
                "K",
                format!("expected fx, fy > 0, got fx={fx}, fy={fy}"),
            ));
        }
        let tol = 1e-6 * fx.max(fy).max(1.0);
        if [k[1], k[3], k[6], k[7]].iter().any(|v| v.abs() > tol) || (k[8] - 1.0).abs() > 1e-6 {
            return Err(O2vError::invalid(
                "K",
                format!("expected [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (zero skew, row-major), got {k:?}"),
            ));
        }
        Ok(Intrinsics {
            fx,
            fy,
            cx: k[2],
            cy: k[5],
        })
    }
}

/// A validated rigid camera-to-world transform.
///
/// ```
/// use o2v_core::fusion::RigidPose;
/// let t = [1.0, 0.0, 0.0, 0.5, 0.0, 1.0, 0.0, -1.0, 0.0, 0.0, 1.0, 2.0, 0.0, 0.0, 0.0, 1.0];
/// let pose = RigidPose::from_matrix(&t).unwrap();
/// assert_eq!(pose.translation, [0.5, -1.0, 2.0]);
/// assert_eq!(pose.rotation, [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]);
/// assert_eq!(pose.apply(glam::Vec3::ZERO), glam::Vec3::new(0.5, -1.0, 2.0)); // the camera center
/// ```
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RigidPose {
    /// Rotation, row-major.
    pub rotation: [f32; 9],
    /// Translation.
    pub translation: [f32; 3],
}

impl RigidPose {
    /// Check a row-major 4x4 `T_wc`: finite, last row `0 0 0 1` (within 1e-6), rotation orthonormal
    /// (`|R^T R - I| <= 1e-3` elementwise) with determinant +1. Errors name `T_wc`.
    ///
    /// ```
    /// use o2v_core::fusion::RigidPose;
    /// let mut t = [1.0, 0.0, 0.0, 0.5, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0];
    /// assert!(RigidPose::from_matrix(&t).is_ok());
    /// t[0] = 2.0; // scaled: not rigid
    /// assert!(RigidPose::from_matrix(&t).is_err());
    /// ```
    pub fn from_matrix(t: &[f32; 16]) -> Result<Self> {
        if t.iter().any(|v| !v.is_finite()) {
            return Err(O2vError::invalid("T_wc", "expected finite values"));
        }
        let last = [t[12], t[13], t[14], t[15] - 1.0];
        if last.iter().any(|v| v.abs() > 1e-6) {
            return Err(O2vError::invalid(
                "T_wc",
                format!("expected the last row 0 0 0 1, got {:?}", &t[12..]),
            ));
        }
        let r = [t[0], t[1], t[2], t[4], t[5], t[6], t[8], t[9], t[10]];
        let rd: [f64; 9] = r.map(|x| x as f64);
        let mut err: f64 = 0.0;
        for i in 0..3 {
            for j in 0..3 {
                let s: f64 = (0..3).map(|k| rd[k * 3 + i] * rd[k * 3 + j]).sum();
                err = err.max((s - if i == j { 1.0 } else { 0.0 }).abs());
            }
        }
        let det = rd[0] * (rd[4] * rd[8] - rd[5] * rd[7]) - rd[1] * (rd[3] * rd[8] - rd[5] * rd[6])
            + rd[2] * (rd[3] * rd[7] - rd[4] * rd[6]);
        if err > 1e-3 || det <= 0.0 {
            return Err(O2vError::invalid(
                "T_wc",
                format!(
                    "expected a rigid transform (orthonormal rotation with det +1), got |R^T R - I| = {err:.3e}, det = {det:.4}"
                ),
            ));
        }
        Ok(RigidPose {
            rotation: r,
            translation: [t[3], t[7], t[11]],
        })
    }

    /// `R p + t` (plain f32, left to right).
    ///
    /// ```
    /// use o2v_core::fusion::RigidPose;
    /// let t = [0.0, -1.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]; // 90 deg about z, +1 x
    /// let p = RigidPose::from_matrix(&t).unwrap().apply(glam::Vec3::X);
    /// assert_eq!(p, glam::Vec3::new(1.0, 1.0, 0.0));
    /// ```
    #[inline]
    pub fn apply(&self, p: Vec3) -> Vec3 {
        let (r, t) = (&self.rotation, &self.translation);
        Vec3::new(
            r[0] * p.x + r[1] * p.y + r[2] * p.z + t[0],
            r[3] * p.x + r[4] * p.y + r[5] * p.z + t[1],
            r[6] * p.x + r[7] * p.y + r[8] * p.z + t[2],
        )
    }
}

/// Largest number of masks per frame (mask ids are packed in 28 bits).
///
/// ```
/// use o2v_core::fusion::MAX_MASKS;
/// assert_eq!(MAX_MASKS, 1 << 28);
/// assert!(i32::try_from(MAX_MASKS - 1).is_ok()); // every mask id fits the i32 label maps
/// ```
pub const MAX_MASKS: usize = 1 << 28;

/// Scale a finite feature `v` to unit length and return true; false (and zeros) when it is all zeros or holds a
/// NaN or infinity. Any finite magnitude works: when `|v|^2` leaves the comfortable f32 range (values near
/// `f32::MAX`, e.g. 3e38, overflow it; values below about 1e-19 underflow it), the norm is taken in f64; otherwise
/// this is [`crate::features::normalize_in_place`] exactly (plain f32).
///
/// ```
/// use o2v_core::fusion::normalize_feature;
/// let mut big = [3e38f32, 3e38, 0.0, 0.0];
/// assert!(normalize_feature(&mut big));
/// assert!((big[0] - 0.5f32.sqrt()).abs() < 1e-6);
/// let mut tiny = [1e-30f32, 0.0];
/// assert!(normalize_feature(&mut tiny) && tiny[0] == 1.0);
/// assert!(!normalize_feature(&mut [0.0f32, 0.0]));
/// assert!(!normalize_feature(&mut [f32::NAN, 1.0]));
/// ```
pub fn normalize_feature(v: &mut [f32]) -> bool {
    let n2 = dot(v, v);
    if n2.is_finite() && n2 > 1e-30 {
        return normalize_in_place(v);
    }
    if v.iter().any(|x| !x.is_finite()) {
        v.fill(0.0);
        return false;
    }
    let n = v.iter().map(|&x| x as f64 * x as f64).sum::<f64>().sqrt();
    if n > 0.0 {
        v.iter_mut().for_each(|x| *x = (*x as f64 / n) as f32);
        true
    } else {
        false
    }
}

/// Validate the masks for `n` label columns; returns the unit mask features `(M, D)`.
fn check_masks(masks: &MaskObservations, n: usize, scales: usize, dim: usize) -> Result<Vec<f32>> {
    let m = masks.confidence.len();
    if m >= MAX_MASKS {
        return Err(O2vError::invalid(
            "mask_confidence",
            format!("expected fewer than {MAX_MASKS} masks, got {m}"),
        ));
    }
    if let Some(i) = masks.confidence.iter().position(|c| !(c.is_finite() && *c >= 0.0)) {
        return Err(O2vError::invalid(
            "mask_confidence",
            format!("expected finite values >= 0, got {} at index {i}", masks.confidence[i]),
        ));
    }
    if masks.features.len() != m * dim {
        return Err(O2vError::invalid(
            "mask_features",
            format!(
                "expected ({m}, {dim}) values ({} masks of feature_dim {dim}), got {}",
                m,
                masks.features.len()
            ),
        ));
    }
    if masks.label_maps.len() != scales * n {
        return Err(O2vError::invalid(
            "label_maps",
            format!(
                "expected {scales} x {n} labels (num_scales x pixels), got {}",
                masks.label_maps.len()
            ),
        ));
    }
    let mut unit = masks.features.to_vec();
    if dim > 0 {
        let bad = unit.par_chunks_mut(dim).enumerate().find_map_first(|(i, row)| {
            if row.iter().any(|v| !v.is_finite()) {
                Some(format!("expected finite values, row {i} has a NaN or inf"))
            } else if !normalize_feature(row) {
                Some(format!(
                    "row {i} has zero norm (features must be non-zero to be normalised)"
                ))
            } else {
                None
            }
        });
        if let Some(msg) = bad {
            return Err(O2vError::invalid("mask_features", msg));
        }
    }
    // a branch-free scan per chunk (vectorises); the position is only searched for on error
    let m32 = m as i32; // m < MAX_MASKS < 2^31
    let ok = |l: &i32| (*l >= -1) & (*l < m32);
    let all_ok = masks
        .label_maps
        .par_chunks(1 << 15)
        .all(|c| c.iter().fold(true, |a, l| a & ok(l)));
    let bad = if all_ok {
        None
    } else {
        masks.label_maps.iter().position(|l| !ok(l))
    };
    if let Some(i) = bad {
        return Err(O2vError::invalid(
            "label_maps",
            format!(
                "expected ids in -1..{m} (-1 = none, < number of masks), got {} at flat index {i}",
                masks.label_maps[i]
            ),
        ));
    }
    Ok(unit)
}

const MASK_BITS: u32 = 28;
const MASK_MASK: u32 = (1 << MASK_BITS) - 1;

/// Pixels (or points) per parallel block of the first pass.
const BLOCK_POINTS: usize = 1 << 13;

/// Index of [`KeptPoints::rejected`] for NaN or infinite depths (non-finite points).
const REJECT_INVALID: u8 = 0;
/// Index of [`KeptPoints::rejected`] for depths <= 0.
const REJECT_NONPOSITIVE: u8 = 1;
/// Index of [`KeptPoints::rejected`] for depths outside `[depth_min, depth_max]` or points beyond the grid range.
const REJECT_OUT_OF_RANGE: u8 = 2;
/// Class of a kept pixel (not an index of [`KeptPoints::rejected`]).
const KEPT: u8 = 3;

/// Recomputes the world point of a kept label column with the same f32 arithmetic as the first pass (so the point is
/// bit for bit the one that was keyed). Only the points of split nodes are recomputed, to descend the octree.
trait PointSource: Sync {
    /// The world point of label column `col`.
    fn point(&self, col: u32) -> Vec3;
}

impl PointSource for [Vec3] {
    #[inline]
    fn point(&self, col: u32) -> Vec3 {
        self[col as usize]
    }
}

/// The pinhole back-projection of one depth frame, with the per-column and per-row factors `(u - cx) / fx` and
/// `(v - cy) / fy` computed once (the same f32 divisions as per pixel, so results are unchanged).
struct Projection<'a> {
    depth: &'a [f32],
    width: usize,
    xs: Vec<f32>,
    ys: Vec<f32>,
    pose: RigidPose,
}

/// Per-pixel results of [`Projection::key_row`]: base voxel key coordinates and the class of each pixel of a row.
#[derive(Default)]
struct RowScratch {
    kx: Vec<i32>,
    ky: Vec<i32>,
    kz: Vec<i32>,
    class: Vec<u8>,
}

impl<'a> Projection<'a> {
    fn new(frame: &DepthFrame<'a>, k: &Intrinsics, pose: RigidPose) -> Self {
        Projection {
            depth: frame.depth,
            width: frame.width,
            xs: (0..frame.width).map(|u| (u as f32 - k.cx) / k.fx).collect(),
            ys: (0..frame.height).map(|v| (v as f32 - k.cy) / k.fy).collect(),
            pose,
        }
    }

    /// `R (xf z, yf z, z) + t` for a pixel with factors `(xf, yf)` and depth `z`.
    #[inline(always)]
    fn world(&self, xf: f32, yf: f32, z: f32) -> Vec3 {
        self.pose.apply(Vec3::new(xf * z, yf * z, z))
    }

    /// Key and classify the pixels of row `v` (depths `z`) into `out`. Branch-free over plain arrays, so it
    /// vectorises (a pixel's class: [`KEPT`] or the first rejection reason, in the order of [`KeptPoints::rejected`]).
    fn key_row(&self, v: usize, z: &[f32], voxel_size: f32, depth_range: (f32, f32), out: &mut RowScratch) {
        let n = z.len();
        for a in [&mut out.kx, &mut out.ky, &mut out.kz] {
            a.resize(n, 0);
        }
        out.class.resize(n, 0);
        let (xs, kx, ky, kz, class) = (
            &self.xs[..n],
            &mut out.kx[..n],
            &mut out.ky[..n],
            &mut out.kz[..n],
            &mut out.class[..n],
        );
        let (yf, (dmin, dmax)) = (self.ys[v], depth_range);
        for u in 0..n {
            let d = z[u];
            let p = self.world(xs[u], yf, d);
            let q = p / voxel_size; // as voxel_key
            let ((ox, x), (oy, y), (oz, z)) = (grid_floor(q.x), grid_floor(q.y), grid_floor(q.z));
            (kx[u], ky[u], kz[u]) = (x, y, z);
            let in_range = (d >= dmin) & (d <= dmax) & ox & oy & oz;
            let c = if in_range { KEPT } else { REJECT_OUT_OF_RANGE };
            let c = if d > 0.0 { c } else { REJECT_NONPOSITIVE };
            class[u] = if d.is_finite() { c } else { REJECT_INVALID };
        }
    }

    /// The world point of pixel `col` when it lies on the `stride` grid and the voxel half keeps it (the class
    /// [`KEPT`] of [`Projection::key_row`]: finite depth `> 0` in `depth_range`, in the grid range), else `None`.
    #[inline]
    fn kept_point(&self, col: u32, stride: usize, voxel_size: f32, depth_range: (f32, f32)) -> Option<Vec3> {
        let w = self.width as u32;
        let (u, v) = ((col % w) as usize, (col / w) as usize);
        if u % stride != 0 || v % stride != 0 {
            return None;
        }
        let d = self.depth[col as usize];
        let (dmin, dmax) = depth_range;
        if !(d.is_finite() && d > 0.0 && d >= dmin && d <= dmax) {
            return None;
        }
        let p = self.world(self.xs[u], self.ys[v], d);
        voxel_key(p, voxel_size).map(|_| p)
    }

    /// Back-project and key every pixel, in parallel blocks of whole rows.
    fn keep_points(&self, voxel_size: f32, depth_range: (f32, f32)) -> Vec<KeptPoints> {
        let w = self.width;
        if w == 0 || self.depth.is_empty() {
            return Vec::new();
        }
        let rows = (BLOCK_POINTS / w).max(1);
        self.depth
            .par_chunks(rows * w)
            .enumerate()
            .map_init(RowScratch::default, |scratch, (i, block)| {
                let mut kept = KeptPoints::with_capacity(block.len());
                for (r, z) in block.chunks(w).enumerate() {
                    let v = i * rows + r;
                    self.key_row(v, z, voxel_size, depth_range, scratch);
                    kept.extend_row((v * w) as u32, scratch);
                }
                kept
            })
            .collect()
    }
}

impl PointSource for Projection<'_> {
    #[inline]
    fn point(&self, col: u32) -> Vec3 {
        let w = self.width as u32; // fewer than 2^32 pixels: a 32-bit division
        self.world(
            self.xs[(col % w) as usize],
            self.ys[(col / w) as usize],
            self.depth[col as usize],
        )
    }
}

/// The kept points of one block of pixels (or points), in input order: their label columns, split into runs of
/// consecutive points in one base voxel, and the counts of rejected ones.
#[derive(Debug, Default, PartialEq)]
struct KeptPoints {
    cols: Vec<u32>,
    /// `(base voxel key, number of points)`, covering `cols` in order.
    runs: Vec<(IVec3, u32)>,
    /// Rejected as invalid, non-positive, out of range (see [`REJECT_INVALID`] ...).
    rejected: [u64; 3],
}

impl KeptPoints {
    fn with_capacity(n: usize) -> Self {
        KeptPoints {
            cols: Vec::with_capacity(n),
            ..Default::default()
        }
    }

    /// Keep the point of label column `col`, in the base voxel `key`.
    #[inline]
    fn push(&mut self, col: u32, key: IVec3) {
        self.cols.push(col);
        match self.runs.last_mut() {
            Some((k, n)) if *k == key => *n += 1,
            _ => self.runs.push((key, 1)),
        }
    }

    /// Keep or count the pixels of a row keyed by [`Projection::key_row`]; `first` is the row's first label column.
    fn extend_row(&mut self, first: u32, row: &RowScratch) {
        for (u, &c) in row.class.iter().enumerate() {
            if c == KEPT {
                self.push(first + u as u32, IVec3::new(row.kx[u], row.ky[u], row.kz[u]));
            } else {
                self.rejected[c as usize] += 1;
            }
        }
    }

    /// Key the points `points` (label columns from `first`): non-finite ones are invalid, those beyond the grid range
    /// out of range.
    fn from_points(first: u32, points: &[Vec3], voxel_size: f32) -> Self {
        let mut kept = KeptPoints::with_capacity(points.len());
        for (i, &p) in points.iter().enumerate() {
            if !p.is_finite() {
                kept.rejected[REJECT_INVALID as usize] += 1;
            } else if let Some(key) = voxel_key(p, voxel_size) {
                kept.push(first + i as u32, key);
            } else {
                kept.rejected[REJECT_OUT_OF_RANGE as usize] += 1;
            }
        }
        kept
    }
}

/// A leaf and the range of the grouped label columns that holds its points.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct LeafRange {
    leaf: u32,
    start: usize,
    end: usize,
}

/// One leaf's labels: `(scale << 28 | mask, count)` ascending by key, whether the leaf splits, and how many of its
/// points have no label at any scale.
struct LeafCount {
    pairs: Vec<(u32, u32)>,
    split: bool,
    unlabeled: u64,
}

/// The kept points grouped by base voxel: the label columns of `bases[i]` are `order[starts[i]..starts[i + 1]]`, in
/// input order; base voxels in the order of their first point.
struct BaseGroups {
    order: Vec<u32>,
    bases: Vec<u32>,
    starts: Vec<usize>,
}

/// Per-worker scratch of [`descend`]: child indices and a copy of the columns being partitioned.
#[derive(Default)]
struct Partition {
    child: Vec<u8>,
    tmp: Vec<u32>,
}

impl VoxelMap {
    /// Integrate one RGB-D frame's depth and masks (see the module documentation for the steps and the camera
    /// model). Bad depth pixels are skipped and counted; a wrong `K`, non-rigid `T_wc`, mis-sized or out-of-range
    /// `label_maps`, non-finite `mask_features` or negative `mask_confidence` is an error and leaves the map unchanged.
    ///
    /// ```
    /// use o2v_core::fusion::{DepthFrame, MaskObservations};
    /// let config = o2v_core::MapConfig { feature_dim: 2, num_scales: 1, ..Default::default() };
    /// let mut map = o2v_core::VoxelMap::new(config).unwrap();
    /// let depth = [1.0, 1.0, f32::NAN, 0.0];
    /// let frame = DepthFrame {
    ///     depth: &depth, width: 2, height: 2,
    ///     intrinsics: [100.0, 0.0, 0.0, 0.0, 100.0, 0.0, 0.0, 0.0, 1.0],
    ///     pose: [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0],
    /// };
    /// let masks = MaskObservations { label_maps: &[0, -1, 0, 0], features: &[1.0, 0.0], confidence: &[0.5] };
    /// let stats = map.integrate_frame(&frame, &masks, 0).unwrap();
    /// assert_eq!((stats.pixels_used, stats.rejected_invalid, stats.rejected_nonpositive), (2, 1, 1));
    /// assert_eq!((stats.voxels_allocated, stats.votes, stats.rejected_unlabeled), (1, 1, 1));
    /// ```
    pub fn integrate_frame(
        &mut self,
        frame: &DepthFrame,
        masks: &MaskObservations,
        frame_index: u32,
    ) -> Result<IntegrationStats> {
        let (projection, unit) = self.check_frame(frame, masks)?;
        Ok(self.integrate_projection(&projection, masks, &unit, frame_index))
    }

    /// Validate a frame and its masks (see [`VoxelMap::integrate_frame`]); returns its back-projection and the unit
    /// mask features.
    fn check_frame<'a>(&self, frame: &DepthFrame<'a>, masks: &MaskObservations) -> Result<(Projection<'a>, Vec<f32>)> {
        let (w, h) = (frame.width, frame.height);
        if frame.depth.len() != w * h {
            return Err(O2vError::invalid(
                "depth",
                format!("expected {h} x {w} = {} values, got {}", w * h, frame.depth.len()),
            ));
        }
        if w * h >= u32::MAX as usize {
            return Err(O2vError::invalid("depth", "expected fewer than 2^32 pixels"));
        }
        let k = Intrinsics::from_matrix(&frame.intrinsics)?;
        let pose = RigidPose::from_matrix(&frame.pose)?;
        let unit = check_masks(masks, w * h, self.config.num_scales, self.config.feature_dim)?;
        Ok((Projection::new(frame, &k, pose), unit))
    }

    /// Integrate a validated frame (the voxel half of [`VoxelMap::integrate_frame`]).
    fn integrate_projection(
        &mut self,
        projection: &Projection,
        masks: &MaskObservations,
        unit: &[f32],
        frame_index: u32,
    ) -> IntegrationStats {
        let n = projection.depth.len();
        let kept = projection.keep_points(self.octree.voxel_size(), self.depth_range());
        let mut stats = IntegrationStats {
            pixels_total: n as u64,
            ..Default::default()
        };
        let camera = Some(Vec3::from_array(projection.pose.translation));
        self.integrate_kept(&kept, projection, n, masks, unit, frame_index, camera, &mut stats);
        stats
    }

    fn depth_range(&self) -> (f32, f32) {
        (self.config.depth_min, self.config.depth_max)
    }

    /// Integrate one frame's depth and masks into the voxels **and** observe its masks as instance candidates, in
    /// one call and from one back-projection: the voxel half is [`VoxelMap::integrate_frame`]; the candidate of
    /// mask `j` has the 3D points of its pixels `pixels.pixels[pixels.offsets[j]..pixels.offsets[j + 1]]` that lie
    /// on the `point_stride` grid (`u % point_stride == 0` and `v % point_stride == 0`) and that the voxel half
    /// keeps (finite depth in `[depth_min, depth_max]`, `> 0`, in the grid range), each back-projected exactly as
    /// the voxel half does (bit for bit the same f32 point), in the order given; then as
    /// [`VoxelMap::observe_instances`]. With no memory budget the map ends exactly as after `integrate_frame`
    /// followed by `observe_instances` with those points; under a budget the instances are observed first (see
    /// [`crate::budget`]). Every input is checked before anything changes: a bad frame, label map, feature,
    /// confidence, pixel CSR (offsets not `M + 1` non-decreasing from 0 to the pixel count, a pixel `>= H x W`) or
    /// `point_stride == 0` is an error and leaves the map unchanged.
    ///
    /// ```
    /// use o2v_core::fusion::{DepthFrame, MaskObservations, MaskPixels};
    /// let config = o2v_core::MapConfig { feature_dim: 2, num_scales: 1, ..Default::default() };
    /// let mut map = o2v_core::VoxelMap::new(config).unwrap();
    /// let depth = vec![1.0f32; 64 * 48];
    /// let frame = DepthFrame {
    ///     depth: &depth, width: 64, height: 48,
    ///     intrinsics: [50.0, 0.0, 32.0, 0.0, 50.0, 24.0, 0.0, 0.0, 1.0],
    ///     pose: [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0],
    /// };
    /// let labels = vec![0; 64 * 48]; // one mask over the whole image
    /// let masks = MaskObservations { label_maps: &labels, features: &[1.0, 0.0], confidence: &[0.9] };
    /// let all: Vec<u32> = (0..64 * 48).collect();
    /// let pixels = MaskPixels { offsets: &[0, all.len()], pixels: &all };
    /// let out = map.integrate_semantic_frame(&frame, &masks, &pixels, 2, 0).unwrap();
    /// assert_eq!(out.stats.pixels_used, 64 * 48);
    /// assert_eq!(out.instances[0].id(), Some(0));
    /// assert_eq!(map.instances.instance(0).unwrap().point_count, 32 * 24); // every 2nd pixel in u and v
    /// ```
    pub fn integrate_semantic_frame(
        &mut self,
        frame: &DepthFrame,
        masks: &MaskObservations,
        pixels: &MaskPixels,
        point_stride: usize,
        frame_index: u32,
    ) -> Result<SemanticFrameResult> {
        let (projection, unit) = self.check_frame(frame, masks)?;
        let m = masks.confidence.len();
        crate::retrieval::check_csr_offsets("mask_pixel_offsets", pixels.offsets, m, pixels.pixels.len())?;
        let n = projection.depth.len();
        if let Some(i) = pixels.pixels.iter().position(|&p| p as usize >= n) {
            return Err(O2vError::invalid(
                "mask_pixels",
                format!(
                    "expected flat pixel indices v * W + u below H x W = {n}, got {} at index {i}",
                    pixels.pixels[i]
                ),
            ));
        }
        if point_stride == 0 {
            return Err(O2vError::invalid("point_stride", "expected a pixel step >= 1, got 0"));
        }
        let (vs, range) = (self.octree.voxel_size(), self.depth_range());
        let min_points = (self.config.retrieval.min_points as usize).max(1);
        let boxes: Vec<CandidateBox> = (0..m)
            .into_par_iter()
            .map_init(Vec::new, |points, j| {
                points.clear();
                for &p in &pixels.pixels[pixels.offsets[j]..pixels.offsets[j + 1]] {
                    if let Some(x) = projection.kept_point(p, point_stride, vs, range) {
                        points.push(x);
                    }
                }
                crate::retrieval::candidate_box_min(points, min_points)
            })
            .collect();
        let instance_features = self
            .instances
            .check_candidates(masks.features, masks.confidence, &boxes)?;
        // everything is checked: from here on the map changes
        let room = self.instance_room();
        let instances = self
            .instances
            .observe_checked(&instance_features, masks.confidence, &boxes, frame_index, room);
        let stats = self.integrate_projection(&projection, masks, &unit, frame_index);
        Ok(SemanticFrameResult { stats, instances })
    }

    /// Integrate world points with their labels directly (the path [`VoxelMap::integrate_frame`] takes after
    /// back-projection). `masks.label_maps` is `(S, N)` scale-major for the `N` points. Non-finite points count as
    /// `rejected_invalid`, points beyond the grid range as `rejected_out_of_range`.
    ///
    /// ```
    /// use glam::Vec3;
    /// use o2v_core::fusion::MaskObservations;
    /// let config = o2v_core::MapConfig { feature_dim: 2, num_scales: 1, split_min_pixels: 1, ..Default::default() };
    /// let mut map = o2v_core::VoxelMap::new(config).unwrap();
    /// let points = [Vec3::new(0.01, 0.01, 0.01), Vec3::new(0.1, 0.1, 0.1)];
    /// // two orthogonal masks in one voxel: it splits, each child gets one vote
    /// let masks = MaskObservations { label_maps: &[0, 1], features: &[1.0, 0.0, 0.0, 1.0], confidence: &[1.0, 1.0] };
    /// let stats = map.integrate_points(&points, &masks, 0).unwrap();
    /// assert_eq!((stats.splits, stats.votes, map.octree.num_leaves()), (1, 2, 8));
    /// ```
    pub fn integrate_points(
        &mut self,
        points: &[Vec3],
        masks: &MaskObservations,
        frame_index: u32,
    ) -> Result<IntegrationStats> {
        let n = points.len();
        if n >= u32::MAX as usize {
            return Err(O2vError::invalid("points", "expected fewer than 2^32 points"));
        }
        let unit = check_masks(masks, n, self.config.num_scales, self.config.feature_dim)?;
        let vs = self.octree.voxel_size();
        let kept: Vec<KeptPoints> = points
            .par_chunks(BLOCK_POINTS)
            .enumerate()
            .map(|(i, chunk)| KeptPoints::from_points((i * BLOCK_POINTS) as u32, chunk, vs))
            .collect();
        let mut stats = IntegrationStats {
            pixels_total: n as u64,
            ..Default::default()
        };
        self.integrate_kept(&kept, points, n, masks, &unit, frame_index, None, &mut stats);
        Ok(stats)
    }

    /// The shared second half: `kept` holds the blocks of kept points in input order, `src` recomputes their points
    /// from their label columns (of `ncols`); `camera` (the camera center, if any) ranks new voxels for the budget.
    #[allow(clippy::too_many_arguments)]
    fn integrate_kept<P: PointSource + ?Sized>(
        &mut self,
        kept: &[KeptPoints],
        src: &P,
        ncols: usize,
        masks: &MaskObservations,
        unit: &[f32],
        frame_index: u32,
        camera: Option<Vec3>,
        stats: &mut IntegrationStats,
    ) {
        for k in kept {
            stats.rejected_invalid += k.rejected[REJECT_INVALID as usize];
            stats.rejected_nonpositive += k.rejected[REJECT_NONPOSITIVE as usize];
            stats.rejected_out_of_range += k.rejected[REJECT_OUT_OF_RANGE as usize];
            stats.pixels_used += k.cols.len() as u64;
        }
        let before = self.octree.num_base_voxels();
        let mut groups = self.group_by_base(kept, camera, stats);
        stats.pixels_used -= stats.budget_refused_points;
        stats.voxels_allocated = (self.octree.num_base_voxels() - before) as u64;
        let ranges = leaf_ranges(&self.octree, &mut groups, src);
        let labels = LabelMaps::new(masks.label_maps, ncols, self.config.num_scales, masks.confidence.len());
        let done = self.count_and_split(&mut groups.order, ranges, src, &labels, unit, stats);
        let votes = leaf_votes(&done, masks.confidence, stats);
        let votes = self.votes_within_budget(votes, stats);
        self.queues.apply_votes(&votes, unit, frame_index);
    }

    /// The votes whose queue exists or can be opened within the feature budget: new (leaf, scale) queues are
    /// admitted by descending total weight (ties: vote order); the votes of the others are dropped and counted.
    fn votes_within_budget(&self, votes: Vec<Vote>, stats: &mut IntegrationStats) -> Vec<Vote> {
        if self.config.max_feature_bytes.is_none() {
            return votes;
        }
        // the votes of one (leaf, scale) queue are contiguous
        let runs: Vec<&[Vote]> = votes.chunk_by(|a, b| (a.node, a.scale) == (b.node, b.scale)).collect();
        let fresh: Vec<usize> = (0..runs.len())
            .filter(|&r| {
                self.queues
                    .block_of(runs[r][0].node, runs[r][0].scale as usize)
                    .is_none()
            })
            .collect();
        let room = self.feature_bytes_left() / crate::budget::block_bytes(&self.config).max(1);
        if fresh.len() <= room {
            return votes;
        }
        let weight = |r: usize| runs[r].iter().map(|v| v.k as f64).sum::<f64>();
        let mut ranked: Vec<(usize, f64)> = fresh.iter().map(|&r| (r, weight(r))).collect();
        ranked.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
        let mut refused = vec![false; runs.len()];
        for &(r, _) in &ranked[room..] {
            refused[r] = true;
        }
        let mut kept = Vec::with_capacity(votes.len());
        for (run, refuse) in runs.iter().zip(refused) {
            if refuse {
                stats.budget_refused_votes += run.len() as u64;
                stats.votes -= run.len() as u64;
            } else {
                kept.extend_from_slice(run);
            }
        }
        kept
    }

    /// Count the labels of each leaf in `ranges` (of the grouped label columns `order`), split the leaves whose
    /// masks disagree and regroup their points into the children, level by level; returns the final leaves with
    /// their `(scale << 28 | mask, count)` pairs, in vote order. Counts splits and unlabeled points into `stats`.
    fn count_and_split<P: PointSource + ?Sized>(
        &mut self,
        order: &mut [u32],
        mut ranges: Vec<LeafRange>,
        src: &P,
        labels: &LabelMaps,
        unit: &[f32],
        stats: &mut IntegrationStats,
    ) -> Vec<(u32, Vec<(u32, u32)>)> {
        let (min_pixels, threshold, dim) = (
            self.config.split_min_pixels,
            self.config.split_threshold,
            self.config.feature_dim,
        );
        let mut done: Vec<(u32, Vec<(u32, u32)>)> = Vec::new();
        let mut first = true;
        loop {
            let octree = &self.octree;
            let grouped: &[u32] = order;
            let counted: Vec<LeafCount> = ranges
                .par_iter()
                .map_init(LabelCounter::default, |lc: &mut LabelCounter, r| {
                    let cols = &grouped[r.start..r.end];
                    let pairs = lc.count(cols, labels);
                    let split = octree.can_split(r.leaf) && disagree(&pairs, unit, dim, min_pixels, threshold);
                    // every kept point lies in exactly one leaf of the first round
                    let unlabeled = if first { labels.unlabeled(cols) } else { 0 };
                    LeafCount {
                        pairs,
                        split,
                        unlabeled,
                    }
                })
                .collect();
            stats.rejected_unlabeled += counted.iter().map(|c| c.unlabeled).sum::<u64>();
            first = false;
            let mut parents = Vec::new();
            for (r, c) in ranges.iter().zip(counted) {
                if c.split && !self.split_fits_budget(r.leaf) {
                    stats.budget_refused_splits += 1;
                    done.push((r.leaf, c.pairs));
                } else if c.split {
                    self.split_node(r.leaf).expect("can_split was checked");
                    stats.splits += 1;
                    parents.push(*r);
                } else if !c.pairs.is_empty() {
                    done.push((r.leaf, c.pairs));
                }
            }
            if parents.is_empty() {
                return done;
            }
            // parents ascend and split in that order, so their children's ids ascend too
            ranges = descend_ranges(&self.octree, order, &parents, src);
        }
    }

    /// Allocate the base voxels of the kept points (new ids in the order of their first point) and group the points'
    /// label columns by base voxel: a counting sort over the runs, with one hash lookup per run, not per point.
    /// New voxels beyond the leaf budget are refused (nearest to `camera` first admitted, see [`crate::budget`]);
    /// their points are left out of the groups and counted in `stats`.
    fn group_by_base(&mut self, kept: &[KeptPoints], camera: Option<Vec3>, stats: &mut IntegrationStats) -> BaseGroups {
        let mut local: KeyMap<u32> = KeyMap::default();
        let mut keys: Vec<IVec3> = Vec::new();
        let mut counts: Vec<usize> = Vec::new();
        let mut run_group = Vec::with_capacity(kept.iter().map(|k| k.runs.len()).sum());
        let mut prev: Option<(IVec3, u32)> = None;
        for &(key, len) in kept.iter().flat_map(|k| &k.runs) {
            let g = match prev {
                Some((pk, pg)) if pk == key => pg,
                _ => {
                    let next = keys.len() as u32;
                    let g = *local.entry(key).or_insert(next);
                    if g == next {
                        keys.push(key);
                        counts.push(0);
                    }
                    prev = Some((key, g));
                    g
                }
            };
            counts[g as usize] += len as usize;
            run_group.push(g);
        }
        // base ids of the groups: existing voxels, then the new ones the budget admits, in first-point order
        let mut ids: Vec<u32> = keys
            .iter()
            .map(|&k| self.octree.base_id(k).unwrap_or(NO_NODE))
            .collect();
        let fresh: Vec<usize> = (0..keys.len()).filter(|&g| ids[g] == NO_NODE).collect();
        let fresh_keys: Vec<IVec3> = fresh.iter().map(|&g| keys[g]).collect();
        let admit = self.admit_new_voxels(&fresh_keys, camera);
        for (&g, ok) in fresh.iter().zip(admit) {
            if ok {
                ids[g] = self.octree.allocate_key(keys[g]).0;
            } else {
                stats.budget_refused_voxels += 1;
                stats.budget_refused_points += counts[g] as u64;
            }
        }
        // compact group index of each kept group (NO_NODE for refused ones)
        let mut slot = vec![NO_NODE; keys.len()];
        let mut bases: Vec<u32> = Vec::with_capacity(keys.len());
        let mut starts = Vec::with_capacity(keys.len() + 1);
        starts.push(0);
        for g in 0..keys.len() {
            if ids[g] != NO_NODE {
                slot[g] = bases.len() as u32;
                bases.push(ids[g]);
                starts.push(starts.last().unwrap() + counts[g]);
            }
        }
        let mut next = starts.clone();
        let mut order = vec![0u32; *starts.last().unwrap()];
        let mut groups = run_group.iter();
        for k in kept {
            let mut pos = 0;
            for &(_, len) in &k.runs {
                let g = slot[*groups.next().expect("one group per run") as usize];
                let len = len as usize;
                if g != NO_NODE {
                    let g = g as usize;
                    order[next[g]..next[g] + len].copy_from_slice(&k.cols[pos..pos + len]);
                    next[g] += len;
                }
                pos += len;
            }
        }
        BaseGroups { order, bases, starts }
    }
}

/// One vote per `(leaf, scale, mask)` pair of `done` with weight `count x confidence[mask]`, skipping zero weights
/// (counted into `stats.pairs` and `stats.votes`).
fn leaf_votes(done: &[(u32, Vec<(u32, u32)>)], confidence: &[f32], stats: &mut IntegrationStats) -> Vec<Vote> {
    let mut votes = Vec::new();
    for (leaf, pairs) in done {
        for &(key, count) in pairs {
            let mask = key & MASK_MASK;
            let k = count as f32 * confidence[mask as usize];
            stats.pairs += 1;
            if k > 0.0 {
                stats.votes += 1;
                votes.push(Vote {
                    node: *leaf,
                    scale: key >> MASK_BITS,
                    feature: mask,
                    k,
                });
            }
        }
    }
    votes
}

/// The leaves that hold the grouped points, ascending by id, each with its range of `groups.order` (reordered so that
/// every leaf's points are contiguous). Only the points of base voxels whose root has split descend the octree.
fn leaf_ranges<P: PointSource + ?Sized>(octree: &Octree, groups: &mut BaseGroups, src: &P) -> Vec<LeafRange> {
    let spans: Vec<(usize, usize)> = groups.starts.windows(2).map(|s| (s[0], s[1])).collect();
    let roots: Vec<LeafRange> = groups
        .bases
        .iter()
        .zip(&spans)
        .map(|(&b, &(start, end))| LeafRange {
            leaf: octree.bases()[b as usize].root,
            start,
            end,
        })
        .collect();
    let mut ranges = descend_ranges(octree, &mut groups.order, &roots, src);
    ranges.sort_unstable_by_key(|r| r.leaf);
    ranges
}

/// The leaves under each of `nodes` that hold its points, each node's points partitioned in place in `order`, in
/// the order of `nodes` (children ascending by id under each node). Nodes are processed in parallel.
fn descend_ranges<P: PointSource + ?Sized>(
    octree: &Octree,
    order: &mut [u32],
    nodes: &[LeafRange],
    src: &P,
) -> Vec<LeafRange> {
    let spans: Vec<(usize, usize)> = nodes.iter().map(|r| (r.start, r.end)).collect();
    disjoint_ranges(order, &spans)
        .into_par_iter()
        .zip(nodes)
        .map_init(Partition::default, |scratch, (cols, r)| {
            let mut out = Vec::new();
            descend(octree, r.leaf, cols, r.start, src, scratch, &mut out);
            out
        })
        .flatten_iter()
        .collect()
}

/// Append to `out` the leaves under `node` that hold the points of `cols` (which lie in `node` and start at offset
/// `start` of the grouped columns), partitioning `cols` in place by child (a counting sort) level by level.
fn descend<P: PointSource + ?Sized>(
    octree: &Octree,
    node: u32,
    cols: &mut [u32],
    start: usize,
    src: &P,
    scratch: &mut Partition,
    out: &mut Vec<LeafRange>,
) {
    if cols.is_empty() {
        return;
    }
    let n = &octree.nodes()[node as usize];
    if n.is_leaf() {
        out.push(LeafRange {
            leaf: node,
            start,
            end: start + cols.len(),
        });
        return;
    }
    let locator = octree.child_locator(node);
    scratch.child.clear();
    let mut counts = [0usize; 8];
    for &c in cols.iter() {
        let i = locator.index(src.point(c)) as u8;
        counts[i as usize] += 1;
        scratch.child.push(i);
    }
    let mut offsets = [0usize; 9];
    for i in 0..8 {
        offsets[i + 1] = offsets[i] + counts[i];
    }
    scratch.tmp.clear();
    scratch.tmp.extend_from_slice(cols);
    let mut next = offsets;
    for (&c, &i) in scratch.tmp.iter().zip(&scratch.child) {
        cols[next[i as usize]] = c;
        next[i as usize] += 1;
    }
    for i in 0..8 {
        let (a, b) = (offsets[i], offsets[i + 1]);
        descend(
            octree,
            locator.first_child + i as u32,
            &mut cols[a..b],
            start + a,
            src,
            scratch,
            out,
        );
    }
}

/// Mutable views of the non-overlapping `spans` (`(start, end)`, in any order) of `data`, in the order of `spans`.
/// Panics when two spans overlap or one exceeds `data`.
fn disjoint_ranges<'a, T>(data: &'a mut [T], spans: &[(usize, usize)]) -> Vec<&'a mut [T]> {
    let mut by_start: Vec<usize> = (0..spans.len()).collect();
    by_start.sort_unstable_by_key(|&i| spans[i].0);
    let mut out: Vec<Option<&'a mut [T]>> = (0..spans.len()).map(|_| None).collect();
    let mut rest = data;
    let mut offset = 0;
    for i in by_start {
        let (start, end) = spans[i];
        let tail = std::mem::take(&mut rest);
        let (_, tail) = tail.split_at_mut(start - offset);
        let (chunk, tail) = tail.split_at_mut(end - start);
        out[i] = Some(chunk);
        rest = tail;
        offset = end;
    }
    out.into_iter().map(|c| c.expect("every span is visited")).collect()
}

/// Largest `S x M` label table counted densely per leaf (larger ones are sorted).
const DENSE_LABELS: usize = 1 << 16;

/// Per-worker scratch for counting the `(scale, mask)` labels of one leaf's points.
#[derive(Default)]
struct LabelCounter {
    /// Dense counts indexed by `scale * M + mask` (all zero between calls).
    counts: Vec<u32>,
    /// Dense indices (or, for large tables, packed keys) seen in this call.
    touched: Vec<u32>,
}

/// The `(S, N)` label maps of one integration, one row per scale.
struct LabelMaps<'a> {
    scales: Vec<&'a [i32]>,
    /// Number of masks M (labels are -1 or < M).
    masks: usize,
}

impl<'a> LabelMaps<'a> {
    fn new(labels: &'a [i32], ncols: usize, s_count: usize, masks: usize) -> Self {
        LabelMaps {
            scales: (0..s_count).map(|s| &labels[s * ncols..(s + 1) * ncols]).collect(),
            masks,
        }
    }

    /// How many of the label columns `cols` have no label at any scale.
    fn unlabeled(&self, cols: &[u32]) -> u64 {
        let none = |c: u32| self.scales.iter().all(|lab| lab[c as usize] < 0);
        cols.iter().filter(|&&c| none(c)).count() as u64
    }
}

impl LabelCounter {
    /// `(scale << 28 | mask, count)` of the labels of the label columns `cols`, ascending by key.
    fn count(&mut self, cols: &[u32], labels: &LabelMaps) -> Vec<(u32, u32)> {
        let (s_count, n_masks) = (labels.scales.len(), labels.masks);
        let table = s_count * n_masks;
        self.touched.clear();
        if table > DENSE_LABELS {
            for (s, lab) in labels.scales.iter().enumerate() {
                let high = (s as u32) << MASK_BITS;
                let present = cols.iter().map(|&c| lab[c as usize]).filter(|&l| l >= 0);
                self.touched.extend(present.map(|l| high | l as u32));
            }
            self.touched.sort_unstable();
            let mut pairs: Vec<(u32, u32)> = Vec::new();
            for &k in self.touched.iter() {
                match pairs.last_mut() {
                    Some((pk, c)) if *pk == k => *c += 1,
                    _ => pairs.push((k, 1)),
                }
            }
            return pairs;
        }
        if self.counts.len() < table {
            self.counts.resize(table, 0);
        }
        // few labels for the table size: remember the entries touched (then sort them), else scan the table
        let track = table > cols.len() * s_count;
        for (s, lab) in labels.scales.iter().enumerate() {
            let counts = &mut self.counts[s * n_masks..(s + 1) * n_masks];
            let touched = &mut self.touched;
            let mut add = |l: i32, k: u32| {
                if l >= 0 {
                    let n = &mut counts[l as usize];
                    if track && *n == 0 {
                        touched.push((s * n_masks + l as usize) as u32);
                    }
                    *n += k;
                }
            };
            // neighbouring points mostly share a label: count runs in a register, not one increment per point
            let (mut run, mut len) = (-1, 0);
            for &c in cols {
                let l = lab[c as usize];
                if l == run {
                    len += 1;
                } else {
                    add(run, len);
                    (run, len) = (l, 1);
                }
            }
            add(run, len);
        }
        let key = |i: usize| (((i / n_masks) as u32) << MASK_BITS) | (i % n_masks) as u32;
        if track {
            self.touched.sort_unstable();
            let counts = &mut self.counts;
            self.touched
                .iter()
                .map(|&i| (key(i as usize), std::mem::take(&mut counts[i as usize])))
                .collect()
        } else {
            let mut pairs = Vec::new();
            for (i, n) in self.counts[..table].iter_mut().enumerate() {
                if *n > 0 {
                    pairs.push((key(i), std::mem::take(n)));
                }
            }
            pairs
        }
    }
}

/// Whether some scale has two masks with >= `min_pixels` pixels each whose unit features have cosine < `threshold`.
fn disagree(pairs: &[(u32, u32)], unit: &[f32], dim: usize, min_pixels: u32, threshold: f32) -> bool {
    let strong: Vec<u32> = pairs.iter().filter(|p| p.1 >= min_pixels).map(|p| p.0).collect();
    for (i, &a) in strong.iter().enumerate() {
        let fa = &unit[(a & MASK_MASK) as usize * dim..][..dim];
        for &b in &strong[i + 1..] {
            if b >> MASK_BITS != a >> MASK_BITS {
                break; // sorted by scale first
            }
            let fb = &unit[(b & MASK_MASK) as usize * dim..][..dim];
            if dot(fa, fb) < threshold {
                return true;
            }
        }
    }
    false
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn disjoint_ranges_follow_the_given_order() {
        let mut data: Vec<u32> = (0..10).collect();
        let views = disjoint_ranges(&mut data, &[(6, 9), (0, 2), (2, 2), (3, 6)]);
        let got: Vec<Vec<u32>> = views.iter().map(|v| v.to_vec()).collect();
        assert_eq!(got, vec![vec![6, 7, 8], vec![0, 1], vec![], vec![3, 4, 5]]);
    }

    #[test]
    #[should_panic]
    fn disjoint_ranges_reject_overlaps() {
        let mut data = [0u8; 4];
        disjoint_ranges(&mut data, &[(0, 3), (2, 4)]);
    }

    #[test]
    fn label_counts_agree_for_every_table_strategy() {
        // 2 scales x 5 columns, counted over columns 0, 1, 2, 4 with a table that is scanned (4 masks), tracked
        // (40 masks) or too large to be dense (sorted)
        let labels = [0, 3, 3, -1, 1, 2, -1, 2, 2, 0];
        let cols = [0, 1, 2, 4];
        let s1 = 1 << MASK_BITS;
        let want = vec![(0, 1), (1, 1), (3, 2), (s1, 1), (s1 | 2, 2)];
        let mut lc = LabelCounter::default();
        for masks in [4, 40, DENSE_LABELS] {
            let maps = LabelMaps::new(&labels, 5, 2, masks);
            assert_eq!(lc.count(&cols, &maps), want, "{masks} masks");
            assert!(lc.counts.iter().all(|&n| n == 0), "the dense table is left zeroed");
            assert_eq!(maps.unlabeled(&[0, 1, 2, 3, 4]), 0);
        }
        let maps = LabelMaps::new(&[-1, -1, 0, -1], 2, 2, 1);
        assert_eq!(maps.unlabeled(&[0, 1]), 1);
    }

    #[test]
    fn kept_points_run_by_voxel_and_count_rejections() {
        let p = |x: f32| Vec3::new(x, 0.5, 0.5);
        let points = [p(0.1), p(0.2), p(f32::NAN), p(0.3), p(1.5), p(1e9), p(0.4)];
        let kept = KeptPoints::from_points(10, &points, 1.0);
        assert_eq!(kept.cols, vec![10, 11, 13, 14, 16]);
        let key = |x: i32| IVec3::new(x, 0, 0);
        assert_eq!(kept.runs, vec![(key(0), 3), (key(1), 1), (key(0), 1)]);
        assert_eq!(kept.rejected, [1, 0, 1]);
    }

    #[test]
    fn row_keys_match_the_per_pixel_point() {
        // the vectorised row kernel and the per-column recomputation agree bit for bit with voxel_key
        let depth: Vec<f32> = (0..64).map(|i| 0.3 + 0.137 * i as f32).collect();
        let frame = DepthFrame {
            depth: &depth,
            width: 16,
            height: 4,
            intrinsics: [51.3, 0.0, 7.7, 0.0, 49.1, 1.9, 0.0, 0.0, 1.0],
            pose: [
                0.0, -1.0, 0.0, 0.31, 1.0, 0.0, 0.0, -2.7, 0.0, 0.0, 1.0, 0.05, 0.0, 0.0, 0.0, 1.0,
            ],
        };
        let k = Intrinsics::from_matrix(&frame.intrinsics).unwrap();
        let proj = Projection::new(&frame, &k, RigidPose::from_matrix(&frame.pose).unwrap());
        let kept = proj.keep_points(0.16, (0.5, 8.0));
        let mut keys = Vec::new();
        for k in &kept {
            for &(key, n) in &k.runs {
                keys.extend(std::iter::repeat_n(key, n as usize));
            }
        }
        let cols: Vec<u32> = kept.iter().flat_map(|k| k.cols.iter().copied()).collect();
        let want: Vec<u32> = (0..64).filter(|&i| (0.5..=8.0).contains(&depth[i as usize])).collect();
        assert_eq!(cols, want);
        for (&c, key) in cols.iter().zip(keys) {
            let z = depth[c as usize];
            let (u, v) = ((c % 16) as f32, (c / 16) as f32);
            let p = RigidPose::from_matrix(&frame.pose).unwrap().apply(Vec3::new(
                (u - k.cx) / k.fx * z,
                (v - k.cy) / k.fy * z,
                z,
            ));
            assert_eq!(proj.point(c), p);
            assert_eq!(voxel_key(p, 0.16), Some(key));
        }
    }
}
