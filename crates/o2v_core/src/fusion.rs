//! Frame integration: back-projection, allocation, adaptive splitting and multi-view voting.
//!
//! [`VoxelMap::integrate_frame`] back-projects the valid depth pixels of one frame to world points and hands them to
//! [`VoxelMap::integrate_points`], which
//! 1. allocates the base voxels the points fall in (new ids in the order of their first point);
//! 2. groups the points of each leaf into `(leaf, scale, mask)` pairs with pixel counts (points are sorted by leaf,
//!    then each leaf's `(scale, mask)` labels are sorted and run-length counted: cost O(pixels log pixels), never
//!    pixels x D);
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
use crate::key::{KeyHasher, voxel_key};
use crate::map::VoxelMap;
use glam::{IVec3, Vec3};
use rayon::prelude::*;
use std::hash::BuildHasherDefault;

/// Counters of one integration.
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
}

/// A depth image with its pinhole intrinsics and camera-to-world pose (both row-major).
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
#[derive(Clone, Copy, Debug)]
pub struct MaskObservations<'a> {
    /// `(S, N)` mask ids, scale-major (`N = H * W` for a frame); -1 = no mask.
    pub label_maps: &'a [i32],
    /// `(M, D)` mask features (any non-zero length; normalised here).
    pub features: &'a [f32],
    /// `(M,)` mask confidences (finite, >= 0).
    pub confidence: &'a [f32],
}

/// Validated pinhole intrinsics.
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
pub const MAX_MASKS: usize = 1 << 28;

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
            } else if !normalize_in_place(row) {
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
    let ok = |l: &i32| (*l >= -1) & ((*l as i64) < m as i64);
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

/// One image row after back-projection: world points, their pixel indices and voxel keys, and the rejected
/// counts (invalid, non-positive, out of range).
type BackProjectedRow = (Vec<Vec3>, Vec<u32>, Vec<IVec3>, [u64; 3]);

/// One leaf's grouped labels: `(scale << 28 | mask, count)` sorted by key, and whether the leaf must split.
struct LeafGroup {
    leaf: u32,
    start: usize,
    end: usize,
    pairs: Vec<(u32, u32)>,
    split: bool,
}

const MASK_BITS: u32 = 28;
const MASK_MASK: u32 = (1 << MASK_BITS) - 1;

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
        let (dmin, dmax) = (self.config.depth_min, self.config.depth_max);
        let vs = self.octree.voxel_size();
        let mut stats = IntegrationStats {
            pixels_total: (w * h) as u64,
            ..Default::default()
        };
        // (u - cx) / fx once per column (the same f32 division as per pixel, so results are unchanged)
        let xs: Vec<f32> = (0..w).map(|u| (u as f32 - k.cx) / k.fx).collect();
        let rows: Vec<BackProjectedRow> = if w == 0 {
            Vec::new()
        } else {
            frame
                .depth
                .par_chunks(w)
                .enumerate()
                .map(|(v, row)| {
                    let mut pts = Vec::with_capacity(row.len());
                    let mut cols = Vec::with_capacity(row.len());
                    let mut keys = Vec::with_capacity(row.len());
                    let mut rej = [0u64; 3];
                    let y = (v as f32 - k.cy) / k.fy;
                    for (u, &z) in row.iter().enumerate() {
                        if !z.is_finite() {
                            rej[0] += 1;
                        } else if z <= 0.0 {
                            rej[1] += 1;
                        } else if z < dmin || z > dmax {
                            rej[2] += 1;
                        } else {
                            let p = pose.apply(Vec3::new(xs[u] * z, y * z, z));
                            if let Some(key) = voxel_key(p, vs) {
                                pts.push(p);
                                cols.push((v * w + u) as u32);
                                keys.push(key);
                            } else {
                                rej[2] += 1; // beyond the grid range
                            }
                        }
                    }
                    (pts, cols, keys, rej)
                })
                .collect()
        };
        let n: usize = rows.iter().map(|r| r.0.len()).sum();
        let mut points = Vec::with_capacity(n);
        let mut cols = Vec::with_capacity(n);
        let mut keys = Vec::with_capacity(n);
        for (p, c, kk, rej) in rows {
            points.extend_from_slice(&p);
            cols.extend_from_slice(&c);
            keys.extend_from_slice(&kk);
            stats.rejected_invalid += rej[0];
            stats.rejected_nonpositive += rej[1];
            stats.rejected_out_of_range += rej[2];
        }
        self.integrate_checked(&points, &cols, &keys, w * h, masks, &unit, frame_index, &mut stats);
        Ok(stats)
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
        let mut stats = IntegrationStats {
            pixels_total: n as u64,
            ..Default::default()
        };
        let vs = self.octree.voxel_size();
        let finite = points.par_iter().filter(|p| p.is_finite()).count();
        stats.rejected_invalid = (n - finite) as u64;
        let kept: Vec<(u32, IVec3)> = (0..n as u32)
            .into_par_iter()
            .filter_map(|i| {
                let p = points[i as usize];
                if p.is_finite() {
                    voxel_key(p, vs).map(|k| (i, k))
                } else {
                    None
                }
            })
            .collect();
        stats.rejected_out_of_range = (finite - kept.len()) as u64;
        let cols: Vec<u32> = kept.iter().map(|x| x.0).collect();
        let keys: Vec<IVec3> = kept.iter().map(|x| x.1).collect();
        let pts: Vec<Vec3> = cols.iter().map(|&i| points[i as usize]).collect();
        self.integrate_checked(&pts, &cols, &keys, n, masks, &unit, frame_index, &mut stats);
        Ok(stats)
    }

    /// The shared second half: `points` lie in the grid range, `keys[i]` is the base voxel key of `points[i]` and
    /// `cols[i]` its label column (of `ncols`).
    #[allow(clippy::too_many_arguments)]
    fn integrate_checked(
        &mut self,
        pts: &[Vec3],
        pcols: &[u32],
        keys: &[IVec3],
        ncols: usize,
        masks: &MaskObservations,
        unit: &[f32],
        frame_index: u32,
        stats: &mut IntegrationStats,
    ) {
        let s_count = self.config.num_scales;
        let mut bases = Vec::with_capacity(pts.len());
        let before = self.octree.num_base_voxels();
        let mut prev: Option<(IVec3, u32)> = None;
        for &key in keys {
            let b = match prev {
                Some((pk, pb)) if pk == key => pb,
                _ => {
                    let b = self.octree.allocate_key(key).0;
                    prev = Some((key, b));
                    b
                }
            };
            bases.push(b);
        }
        stats.voxels_allocated = (self.octree.num_base_voxels() - before) as u64;
        stats.pixels_used = pts.len() as u64;
        let labels = masks.label_maps;
        stats.rejected_unlabeled = pcols
            .par_iter()
            .filter(|&&c| (0..s_count).all(|s| labels[s * ncols + c as usize] < 0))
            .count() as u64;

        // group by leaf, split, regroup the points of split leaves
        let mut active: Vec<u32> = (0..pts.len() as u32).collect();
        let mut done: Vec<(u32, Vec<(u32, u32)>)> = Vec::new();
        let min_pixels = self.config.split_min_pixels;
        let threshold = self.config.split_threshold;
        let dim = self.config.feature_dim;
        let n_masks = masks.confidence.len();
        loop {
            let octree = &self.octree;
            let leaves: Vec<u32> = active
                .par_iter()
                .map(|&i| octree.leaf_in_base(bases[i as usize], pts[i as usize]))
                .collect();
            let (order, runs) = group_by_leaf(&leaves, &active);
            let groups: Vec<LeafGroup> = runs
                .par_iter()
                .map_init(LabelCounter::default, |lc: &mut LabelCounter, &(leaf, start, end)| {
                    let pairs = lc.count(&order[start..end], pcols, labels, ncols, s_count, n_masks);
                    let split = octree.can_split(leaf) && disagree(&pairs, unit, dim, min_pixels, threshold);
                    LeafGroup {
                        leaf,
                        start,
                        end,
                        pairs,
                        split,
                    }
                })
                .collect();
            let mut next = Vec::new();
            for g in groups {
                if g.split {
                    self.split_node(g.leaf).expect("can_split was checked");
                    stats.splits += 1;
                    next.extend_from_slice(&order[g.start..g.end]);
                } else if !g.pairs.is_empty() {
                    done.push((g.leaf, g.pairs));
                }
            }
            if next.is_empty() {
                break;
            }
            active = next;
        }

        let mut votes = Vec::new();
        for (leaf, pairs) in &done {
            for &(key, count) in pairs {
                let mask = key & MASK_MASK;
                let k = count as f32 * masks.confidence[mask as usize];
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
        self.queues.apply_votes(&votes, unit, frame_index);
    }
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

impl LabelCounter {
    /// `(scale << 28 | mask, count)` of the labels of the points `items` (columns `pcols[item]`), ascending by key.
    fn count(
        &mut self,
        items: &[u32],
        pcols: &[u32],
        labels: &[i32],
        ncols: usize,
        s_count: usize,
        n_masks: usize,
    ) -> Vec<(u32, u32)> {
        let table = s_count * n_masks;
        self.touched.clear();
        if table <= DENSE_LABELS {
            if self.counts.len() < table {
                self.counts.resize(table, 0);
            }
            for &o in items {
                let c = pcols[o as usize] as usize;
                for s in 0..s_count {
                    let l = labels[s * ncols + c];
                    if l >= 0 {
                        let i = s * n_masks + l as usize;
                        let n = &mut self.counts[i];
                        if *n == 0 {
                            self.touched.push(i as u32);
                        }
                        *n += 1;
                    }
                }
            }
            self.touched.sort_unstable();
            self.touched
                .iter()
                .map(|&i| {
                    let i = i as usize;
                    let n = std::mem::take(&mut self.counts[i]);
                    ((((i / n_masks) as u32) << MASK_BITS) | (i % n_masks) as u32, n)
                })
                .collect()
        } else {
            for &o in items {
                let c = pcols[o as usize] as usize;
                for s in 0..s_count {
                    let l = labels[s * ncols + c];
                    if l >= 0 {
                        self.touched.push(((s as u32) << MASK_BITS) | l as u32);
                    }
                }
            }
            self.touched.sort_unstable();
            let mut pairs: Vec<(u32, u32)> = Vec::new();
            for &k in self.touched.iter() {
                match pairs.last_mut() {
                    Some((pk, c)) if *pk == k => *c += 1,
                    _ => pairs.push((k, 1)),
                }
            }
            pairs
        }
    }
}

/// Group `items` by their `leaves` (same length) with a counting sort over the distinct leaves (O(items), a hash
/// lookup only where the leaf changes from one item to the next): returns the items reordered so that each leaf's
/// items are contiguous (in input order), and `(leaf, start, end)` runs in ascending leaf order.
fn group_by_leaf(leaves: &[u32], items: &[u32]) -> (Vec<u32>, Vec<(u32, usize, usize)>) {
    let mut index: std::collections::HashMap<u64, u32, BuildHasherDefault<KeyHasher>> = Default::default();
    let mut distinct: Vec<u32> = Vec::new();
    let mut dense = Vec::with_capacity(leaves.len());
    let mut prev: Option<(u32, u32)> = None;
    for &leaf in leaves {
        let d = match prev {
            Some((pl, pd)) if pl == leaf => pd,
            _ => {
                let next = distinct.len() as u32;
                let d = *index.entry(leaf as u64).or_insert(next);
                if d == next {
                    distinct.push(leaf);
                }
                prev = Some((leaf, d));
                d
            }
        };
        dense.push(d);
    }
    // dense ids in ascending leaf order -> offsets
    let mut rank: Vec<u32> = (0..distinct.len() as u32).collect();
    rank.sort_unstable_by_key(|&d| distinct[d as usize]);
    let mut start_of = vec![0usize; distinct.len()];
    let mut counts = vec![0usize; distinct.len()];
    for &d in &dense {
        counts[d as usize] += 1;
    }
    let mut runs = Vec::with_capacity(distinct.len());
    let mut offset = 0;
    for &d in &rank {
        start_of[d as usize] = offset;
        runs.push((distinct[d as usize], offset, offset + counts[d as usize]));
        offset += counts[d as usize];
    }
    let mut order = vec![0u32; items.len()];
    for (&d, &item) in dense.iter().zip(items) {
        let slot = &mut start_of[d as usize];
        order[*slot] = item;
        *slot += 1;
    }
    (order, runs)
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
