//! Ray traversal of the sparse base grid (3D-DDA, Amanatides & Woo) and the ray sampling helpers of the renderer.
//!
//! A ray is `p(t) = o + t d` for `t` in `[0, t_max]`; `d` need not be unit length, so `t` is measured in units of `|d|`
//! (pass unit directions to get meters). A ray *crosses* a base voxel when the set of `t` in `[0, t_max]` with `p(t)`
//! inside the voxel's box has positive length; rays that only touch an edge or a corner are not counted.
//!
//! **Exactness.** Every entry / exit parameter is computed with one formula, `(k * voxel_size - o) * (1 / d)` for grid
//! plane `k` (f32, no fused operations), and neighbouring voxels share their planes. So the traversal gives bit for bit
//! the same voxels and `t` values as a slab test of every allocated voxel's box (the brute force of the tests and of
//! `python/o2vmap/reference/raycast.py`), independent of accumulated rounding.
//!
//! **Ties.** A zero direction component makes the ray parallel to that axis: the ray lies in cell `k` of the axis when
//! `k * s <= o < (k + 1) * s` (cells are half-open, as in [`crate::key::voxel_key`]). Components whose reciprocal is
//! not finite (`|d_i| < ~3e-39`) count as zero. A ray through an edge or a corner steps the lower axis (x, then y,
//! then z) first; the zero-length cells in between are not reported.
//!
//! **Cost.** Each ray is first clipped to the bounding box of the allocated voxels (computed per call, `O(voxels)`), so
//! empty space outside the map costs nothing; inside it, every grid cell on the ray is one *step*: one load from a
//! per-call dense table of voxel ids of the box (when the box has at most 2^22 cells), else a bit test in a per-call
//! occupancy bitmap (at most 2^27 cells; a hash lookup otherwise) plus a hash lookup for allocated cells.
//! At most [`MAX_STEPS_PER_RAY`] steps are taken per ray (65,536 cells: about 10 km at 16 cm along one axis); a longer
//! ray is cut there and counted in [`RayHits::truncated_rays`].

use crate::error::{O2vError, Result};
use crate::map::VoxelMap;
use crate::octree::Octree;
use glam::{IVec3, Vec3};
use rayon::prelude::*;

/// Most grid cells visited per ray; a ray that would visit more is cut after this many (see the module docs).
///
/// ```
/// use glam::{IVec3, Vec3};
/// use o2v_core::raycast::MAX_STEPS_PER_RAY;
/// let mut t = o2v_core::Octree::new(1.0, 0).unwrap();
/// t.allocate_keys([IVec3::ZERO, IVec3::new(70_000, 0, 0)]); // 70,001 cells apart along x
/// let hits = t.raycast(&[Vec3::new(0.5, 0.5, 0.5)], &[Vec3::X], &[80_000.0]).unwrap();
/// assert_eq!((hits.steps, hits.truncated_rays), (MAX_STEPS_PER_RAY as u64, 1));
/// assert_eq!(hits.voxel_ids, vec![0]); // the far voxel lies beyond the cut
/// ```
pub const MAX_STEPS_PER_RAY: usize = 1 << 16;

/// Rays per parallel work item.
const CHUNK: usize = 1024;

/// Largest bounding box (in grid cells) for which a call builds a dense occupancy bitmap (16 MiB); larger maps
/// look every step up in the hash map.
const MAX_BITMAP_CELLS: u64 = 1 << 27;

/// The allocated base voxels crossed by each ray, as CSR.
///
/// Ray `r` crossed `voxel_ids[offsets[r]..offsets[r + 1]]`, ordered by `t`, with entry / exit parameters in
/// `t_near` / `t_far` (clipped to `[0, t_max]`, `t_near < t_far`).
///
/// ```
/// use glam::Vec3;
/// let mut t = o2v_core::Octree::new(1.0, 0).unwrap();
/// t.allocate_points(&[Vec3::splat(0.5), Vec3::new(1.5, 0.5, 0.5)]);
/// // ray 0 crosses both voxels along +x, ray 1 passes above them
/// let origins = [Vec3::new(-1.0, 0.5, 0.5), Vec3::new(-1.0, 5.0, 0.5)];
/// let hits = t.raycast(&origins, &[Vec3::X, Vec3::X], &[10.0, 10.0]).unwrap();
/// assert_eq!(hits.offsets, vec![0, 2, 2]);
/// let r0 = hits.offsets[0] as usize..hits.offsets[1] as usize;
/// assert_eq!(hits.voxel_ids[r0.clone()], [0, 1]);
/// assert_eq!((&hits.t_near[r0.clone()], &hits.t_far[r0]), (&[1.0, 2.0][..], &[2.0, 3.0][..]));
/// assert_eq!((hits.num_rays(), hits.len(), hits.truncated_rays), (2, 2, 0));
/// ```
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RayHits {
    /// `R + 1` offsets into the flat arrays (`offsets[0] = 0`).
    pub offsets: Vec<i64>,
    /// Base voxel id of each hit.
    pub voxel_ids: Vec<i64>,
    /// Ray parameter where the ray enters the voxel (or 0 when it starts inside).
    pub t_near: Vec<f32>,
    /// Ray parameter where the ray leaves the voxel (or `t_max` when it ends inside).
    pub t_far: Vec<f32>,
    /// Grid cells visited in total, allocated or not, inside the map's bounding box (for cost measurements).
    pub steps: u64,
    /// Rays cut at [`MAX_STEPS_PER_RAY`] steps.
    pub truncated_rays: usize,
}

impl RayHits {
    /// Number of rays.
    ///
    /// ```
    /// let hits = o2v_core::RayHits { offsets: vec![0, 2, 2], ..Default::default() };
    /// assert_eq!(hits.num_rays(), 2);
    /// ```
    #[inline]
    pub fn num_rays(&self) -> usize {
        self.offsets.len().saturating_sub(1)
    }

    /// Number of hits of all rays together.
    ///
    /// ```
    /// let hits = o2v_core::RayHits { voxel_ids: vec![3, 4], ..Default::default() };
    /// assert_eq!(hits.len(), 2);
    /// ```
    #[inline]
    pub fn len(&self) -> usize {
        self.voxel_ids.len()
    }

    /// Whether no ray crossed any allocated voxel.
    ///
    /// ```
    /// assert!(o2v_core::RayHits::default().is_empty());
    /// ```
    #[inline]
    pub fn is_empty(&self) -> bool {
        self.voxel_ids.is_empty()
    }
}

/// Settings of [`Octree::sample_rays`].
///
/// ```
/// let s = o2v_core::raycast::RaySampling::default();
/// assert_eq!((s.n_stratified, s.n_surface, s.surface_band, s.jitter), (32, 8, 0.05, true));
/// ```
#[derive(Clone, Debug, PartialEq)]
pub struct RaySampling {
    /// `k`: samples spread over the crossed voxels, one per bin of equal crossed length.
    pub n_stratified: usize,
    /// `j`: samples in `[(1 - surface_band) d, (1 + surface_band) d]` around the given depth `d`.
    pub n_surface: usize,
    /// Relative half-width of the surface band, in `[0, 1)`.
    pub surface_band: f32,
    /// Seed of the counter-based generator: samples depend only on `(seed, ray index, sample slot)`.
    pub seed: u64,
    /// Uniform jitter inside each bin; `false` puts every sample at its bin's center.
    pub jitter: bool,
}

impl Default for RaySampling {
    fn default() -> Self {
        RaySampling {
            n_stratified: 32,
            n_surface: 8,
            surface_band: 0.05,
            seed: 0,
            jitter: true,
        }
    }
}

/// Most samples per ray (`n_stratified + n_surface`) accepted by [`Octree::sample_rays`].
///
/// ```
/// use o2v_core::raycast::{MAX_SAMPLES_PER_RAY, RaySampling};
/// let t = o2v_core::Octree::new(1.0, 0).unwrap();
/// let cfg = |n_stratified| RaySampling { n_stratified, n_surface: 0, ..Default::default() };
/// assert!(t.sample_rays(&[], &[], &[], &[], &cfg(MAX_SAMPLES_PER_RAY)).is_ok());
/// let err = t.sample_rays(&[], &[], &[], &[], &cfg(MAX_SAMPLES_PER_RAY + 1)).unwrap_err();
/// assert!(err.to_string().contains("samples per ray"));
/// ```
pub const MAX_SAMPLES_PER_RAY: usize = 1 << 16;

/// Dense samples along rays: row `r` of the row-major `(R, k + j)` arrays belongs to ray `r`.
///
/// Valid samples come first in each row, ascending in `t`; invalid ones follow with `t = t_max` of the ray (a renderer
/// that composites front to back and ignores them gets the same weights for the valid ones).
///
/// ```
/// use glam::Vec3;
/// use o2v_core::raycast::RaySampling;
/// let mut t = o2v_core::Octree::new(1.0, 0).unwrap();
/// t.allocate_points(&[Vec3::splat(0.5)]);
/// let cfg = RaySampling { n_stratified: 2, n_surface: 1, surface_band: 0.1, jitter: false, ..Default::default() };
/// // ray 0 crosses the voxel (depth 1.5 m), ray 1 misses it (no depth)
/// let origins = [Vec3::new(-1.0, 0.5, 0.5), Vec3::new(-1.0, 5.0, 0.5)];
/// let s = t.sample_rays(&origins, &[Vec3::X, Vec3::X], &[4.0, 4.0], &[1.5, f32::NAN], &cfg).unwrap();
/// assert_eq!(s.samples_per_ray, 3);
/// let n = s.samples_per_ray;
/// assert_eq!(s.t[..n], [1.25, 1.5, 1.75]); // row 0: bins of [1, 2] and the surface sample, ascending
/// assert_eq!((&s.t[n..], &s.valid[n..]), (&[4.0; 3][..], &[false; 3][..])); // row 1: invalid, at t_max
/// ```
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RaySamples {
    /// `(R, k + j)` ray parameters.
    pub t: Vec<f32>,
    /// `(R, k + j)` whether each sample is real.
    pub valid: Vec<bool>,
    /// Samples per ray, `k + j`.
    pub samples_per_ray: usize,
}

/// splitmix64 (Steele, Lea & Flood 2014): a bijective 64-bit mixer.
///
/// ```
/// assert_eq!(o2v_core::raycast::splitmix64(0), 0xe220_a839_7b1d_cdaf);
/// ```
#[inline]
pub fn splitmix64(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The counter-based uniform number in `[0, 1)` (24 random bits) of sample `slot` on ray `ray` under `seed`:
/// `splitmix64(splitmix64(seed + splitmix64(ray)) + slot) >> 40` scaled by `2^-24` (wrapping additions).
/// Stratified bin `b` uses slot `b`, surface bin `b` uses slot `n_stratified + b`.
///
/// ```
/// use o2v_core::raycast::uniform01;
/// let u = uniform01(7, 3, 1);
/// assert!((0.0..1.0).contains(&u));
/// assert_eq!(u, uniform01(7, 3, 1));
/// assert_ne!(u, uniform01(7, 3, 2));
/// ```
#[inline]
pub fn uniform01(seed: u64, ray: u64, slot: u64) -> f32 {
    let key = splitmix64(seed.wrapping_add(splitmix64(ray)));
    (splitmix64(key.wrapping_add(slot)) >> 40) as f32 * (1.0 / 16_777_216.0)
}

/// World coordinate of grid plane `k` (the one formula every entry / exit parameter is derived from).
#[inline(always)]
fn plane(k: i32, s: f32) -> f32 {
    k as f32 * s
}

/// Inclusive key range of the allocated voxels, or `None` for an empty map.
fn key_bounds(octree: &Octree) -> Option<(IVec3, IVec3)> {
    octree
        .bases()
        .par_iter()
        .map(|b| (b.key, b.key))
        .reduce_with(|a, b| (a.0.min(b.0), a.1.max(b.1)))
}

/// Per-axis traversal constants of one ray.
#[derive(Clone, Copy)]
struct Axis {
    o: f32,
    /// `1 / d`, or 0 for a parallel axis.
    inv: f32,
    /// +1, -1, or 0 (parallel).
    dir: i32,
}

impl Axis {
    fn new(o: f32, d: f32) -> Self {
        let inv = 1.0 / d;
        if d == 0.0 || !inv.is_finite() {
            Axis { o, inv: 0.0, dir: 0 }
        } else {
            Axis {
                o,
                inv,
                dir: if d > 0.0 { 1 } else { -1 },
            }
        }
    }

    /// Ray parameter at grid plane `k`.
    #[inline(always)]
    fn t_at(&self, k: i32, s: f32) -> f32 {
        (plane(k, s) - self.o) * self.inv
    }

    /// `(entry, exit)` parameters of cell `k` along this axis (`(-inf, inf)` for a parallel axis).
    #[inline(always)]
    fn cell(&self, k: i32, s: f32) -> (f32, f32) {
        match self.dir {
            1 => (self.t_at(k, s), self.t_at(k + 1, s)),
            -1 => (self.t_at(k + 1, s), self.t_at(k, s)),
            _ => (f32::NEG_INFINITY, f32::INFINITY),
        }
    }

    /// `(entry, exit)` parameters of the slab of cells `lo..=hi`, or `None` when a parallel ray lies outside it.
    fn slab(&self, lo: i32, hi: i32, s: f32) -> Option<(f32, f32)> {
        match self.dir {
            1 => Some((self.t_at(lo, s), self.t_at(hi + 1, s))),
            -1 => Some((self.t_at(hi + 1, s), self.t_at(lo, s))),
            _ => (plane(lo, s) <= self.o && self.o < plane(hi + 1, s)).then_some((f32::NEG_INFINITY, f32::INFINITY)),
        }
    }

    /// The cell `k` in `lo..=hi` with `entry(k) <= t < exit(k)` (for a parallel axis: `plane(k) <= o < plane(k+1)`).
    fn start_cell(&self, t: f32, d: f32, lo: i32, hi: i32, s: f32) -> i32 {
        let guess = if self.dir == 0 { self.o } else { self.o + t * d };
        let mut k = ((guess / s).floor() as i32).clamp(lo, hi);
        if self.dir == 0 {
            while k > lo && plane(k, s) > self.o {
                k -= 1;
            }
            while k < hi && plane(k + 1, s) <= self.o {
                k += 1;
            }
            return k;
        }
        let step = self.dir;
        // move against the ray while the cell starts after t, then along it while the cell ends at or before t
        loop {
            let back = k - step;
            if (lo..=hi).contains(&back) && self.cell(k, s).0 > t {
                k = back;
            } else {
                break;
            }
        }
        loop {
            let fwd = k + step;
            if (lo..=hi).contains(&fwd) && self.cell(k, s).1 <= t {
                k = fwd;
            } else {
                break;
            }
        }
        k
    }
}

/// Shared, validated inputs of one traversal call.
struct Grid<'a> {
    octree: &'a Octree,
    s: f32,
    lo: IVec3,
    hi: IVec3,
    /// Cell index strides of the bounding box (x slowest), for the bitmap.
    stride: [i64; 3],
    /// One bit per bounding-box cell, set where a voxel is allocated (empty cells then skip the hash lookup).
    occupied: Option<Vec<u64>>,
    /// For boxes of at most [`MAX_DENSE_CELLS`] cells: the base voxel id of every cell ([`NO_ID`] where none), so a
    /// step is one load and no hash lookup.
    dense: Option<Vec<u32>>,
}

/// Largest bounding box (in grid cells) for which a call builds a dense cell -> voxel id table (16 MiB).
const MAX_DENSE_CELLS: u64 = 1 << 22;

/// Marker for "no voxel" in the dense table.
const NO_ID: u32 = u32::MAX;

impl<'a> Grid<'a> {
    fn new(octree: &'a Octree) -> Option<Self> {
        let (lo, hi) = key_bounds(octree)?;
        let ext = (hi - lo).as_i64vec3() + glam::I64Vec3::ONE;
        let stride = [ext.y * ext.z, ext.z, 1];
        let cells = (ext.x as u64).saturating_mul(ext.y as u64).saturating_mul(ext.z as u64);
        let cell_of = |k: IVec3| {
            let r = (k - lo).as_i64vec3();
            (r.x * stride[0] + r.y * stride[1] + r.z) as usize
        };
        let dense = (cells <= MAX_DENSE_CELLS).then(|| {
            let mut ids = vec![NO_ID; cells as usize];
            for (i, b) in octree.bases().iter().enumerate() {
                ids[cell_of(b.key)] = i as u32;
            }
            ids
        });
        let occupied = (dense.is_none() && cells <= MAX_BITMAP_CELLS).then(|| {
            let mut bits = vec![0u64; cells.div_ceil(64) as usize];
            for b in octree.bases() {
                let r = (b.key - lo).as_i64vec3();
                let i = (r.x * stride[0] + r.y * stride[1] + r.z) as usize;
                bits[i >> 6] |= 1 << (i & 63);
            }
            bits
        });
        Some(Grid {
            octree,
            s: octree.voxel_size(),
            lo,
            hi,
            stride,
            occupied,
            dense,
        })
    }

    /// The base voxel id at `key` (inside the bounding box), whose bounding-box cell index is `cell`.
    #[inline(always)]
    fn lookup(&self, key: [i32; 3], cell: i64) -> Option<u32> {
        if let Some(ids) = &self.dense {
            let id = ids[cell as usize];
            return (id != NO_ID).then_some(id);
        }
        if let Some(bits) = &self.occupied {
            let i = cell as usize;
            if bits[i >> 6] & (1 << (i & 63)) == 0 {
                return None;
            }
        }
        self.octree.base_id(IVec3::from_array(key))
    }

    /// Walk ray `(o, d)` over `[0, t_max]`, calling `emit(base_id, t_near, t_far)` for each crossed allocated voxel in
    /// order. Returns `(steps, truncated)`.
    #[inline]
    fn traverse(&self, o: Vec3, d: Vec3, t_max: f32, mut emit: impl FnMut(u32, f32, f32)) -> (u64, bool) {
        let s = self.s;
        let ax = [Axis::new(o.x, d.x), Axis::new(o.y, d.y), Axis::new(o.z, d.z)];
        let (lo, hi) = (self.lo.to_array(), self.hi.to_array());
        // clip to the bounding box of the allocated voxels
        let mut t0 = 0.0f32;
        let mut t1 = t_max;
        for i in 0..3 {
            let Some((a, b)) = ax[i].slab(lo[i], hi[i], s) else {
                return (0, false);
            };
            t0 = t0.max(a);
            t1 = t1.min(b);
        }
        if t0 >= t1 {
            return (0, false);
        }
        let dd = d.to_array();
        let mut key = [0i32; 3];
        let mut entry = [0f32; 3];
        let mut exit = [0f32; 3];
        for i in 0..3 {
            key[i] = ax[i].start_cell(t0, dd[i], lo[i], hi[i], s);
            (entry[i], exit[i]) = ax[i].cell(key[i], s);
        }
        let mut cell: i64 = (0..3).map(|i| (key[i] - lo[i]) as i64 * self.stride[i]).sum();
        // per-axis state in scalars (no indexed stores, so no store-forwarding stalls): key, entry, exit
        let [mut k0, mut k1, mut k2] = key;
        let [mut n0, mut n1, mut n2] = entry;
        let [mut x0, mut x1, mut x2] = exit;
        let [a0, a1, a2] = ax;
        // per-axis step constants: key step, cell-index step, and which plane of the next cell is its exit
        let [d0, d1, d2] = ax.map(|x| x.dir);
        let [c0, c1, c2] = [0, 1, 2].map(|i| ax[i].dir as i64 * self.stride[i]);
        let [p0, p1, p2] = ax.map(|x| (x.dir > 0) as i32);
        let mut steps = 0u64;
        loop {
            if steps as usize >= MAX_STEPS_PER_RAY {
                return (steps, true);
            }
            steps += 1;
            if let Some(id) = self.lookup([k0, k1, k2], cell) {
                let t_near = n0.max(n1).max(n2).max(0.0);
                let t_far = x0.min(x1).min(x2).min(t_max);
                if t_near < t_far {
                    emit(id, t_near, t_far);
                }
            }
            // step the axis that is left first (ties: x, then y, then z); the new cell is entered through the plane
            // the old one was left by (same value, bit for bit)
            if x0 <= x1 && x0 <= x2 {
                k0 += d0;
                if x0 >= t1 || k0 < lo[0] || k0 > hi[0] {
                    return (steps, false);
                }
                cell += c0;
                n0 = x0;
                x0 = a0.t_at(k0 + p0, s);
            } else if x1 <= x2 {
                k1 += d1;
                if x1 >= t1 || k1 < lo[1] || k1 > hi[1] {
                    return (steps, false);
                }
                cell += c1;
                n1 = x1;
                x1 = a1.t_at(k1 + p1, s);
            } else {
                k2 += d2;
                if x2 >= t1 || k2 < lo[2] || k2 > hi[2] {
                    return (steps, false);
                }
                cell += c2;
                n2 = x2;
                x2 = a2.t_at(k2 + p2, s);
            }
        }
    }
}

/// Check the ray arrays: equal lengths, finite origins, finite non-zero directions, finite `t_max >= 0`.
fn validate_rays(origins: &[Vec3], directions: &[Vec3], t_max: &[f32]) -> Result<()> {
    let r = origins.len();
    if directions.len() != r {
        return Err(O2vError::invalid(
            "directions",
            format!("expected {r} rays (as origins), got {}", directions.len()),
        ));
    }
    if t_max.len() != r {
        return Err(O2vError::invalid(
            "t_max",
            format!("expected {r} values (one per ray), got {}", t_max.len()),
        ));
    }
    if let Some(i) = origins.iter().position(|o| !o.is_finite()) {
        return Err(O2vError::invalid(
            "origins",
            format!("expected finite values, ray {i} has {}", origins[i]),
        ));
    }
    if let Some(i) = directions.iter().position(|d| !d.is_finite() || *d == Vec3::ZERO) {
        return Err(O2vError::invalid(
            "directions",
            format!("expected finite non-zero directions, ray {i} has {}", directions[i]),
        ));
    }
    if let Some(i) = t_max.iter().position(|t| !(t.is_finite() && *t >= 0.0)) {
        return Err(O2vError::invalid(
            "t_max",
            format!("expected finite values >= 0, ray {i} has {}", t_max[i]),
        ));
    }
    Ok(())
}

impl Octree {
    fn grid(&self) -> Option<Grid<'_>> {
        Grid::new(self)
    }

    /// The allocated base voxels each ray `origins[r] + t * directions[r]`, `t` in `[0, t_max[r]]`, crosses, in order,
    /// with entry and exit parameters (see the module docs for units, ties and the step limit). Rayon-parallel over
    /// rays. Errors name the argument: lengths differ, a non-finite origin, a zero or non-finite direction, a
    /// non-finite or negative `t_max`.
    ///
    /// ```
    /// use glam::Vec3;
    /// let mut t = o2v_core::Octree::new(1.0, 0).unwrap();
    /// t.allocate_points(&[Vec3::new(0.5, 0.5, 0.5), Vec3::new(2.5, 0.5, 0.5)]);
    /// // along +x from x = -1 through voxels 0 (x in [0, 1)) and 1 (x in [2, 3)); direction of length 2
    /// let hits = t.raycast(&[Vec3::new(-1.0, 0.5, 0.5)], &[Vec3::new(2.0, 0.0, 0.0)], &[10.0]).unwrap();
    /// assert_eq!(hits.offsets, vec![0, 2]);
    /// assert_eq!(hits.voxel_ids, vec![0, 1]);
    /// assert_eq!(hits.t_near, vec![0.5, 1.5]);
    /// assert_eq!(hits.t_far, vec![1.0, 2.0]);
    /// assert!(t.raycast(&[Vec3::ZERO], &[Vec3::ZERO], &[1.0]).unwrap_err().to_string().contains("directions"));
    /// ```
    pub fn raycast(&self, origins: &[Vec3], directions: &[Vec3], t_max: &[f32]) -> Result<RayHits> {
        validate_rays(origins, directions, t_max)?;
        let r = origins.len();
        let Some(grid) = self.grid() else {
            return Ok(RayHits {
                offsets: vec![0; r + 1],
                ..RayHits::default()
            });
        };
        struct Part {
            counts: Vec<i64>,
            ids: Vec<i64>,
            t_near: Vec<f32>,
            t_far: Vec<f32>,
            steps: u64,
            truncated: usize,
        }
        let parts: Vec<Part> = (0..r.div_ceil(CHUNK))
            .into_par_iter()
            .map(|c| {
                let range = c * CHUNK..((c + 1) * CHUNK).min(r);
                let mut p = Part {
                    counts: Vec::with_capacity(range.len()),
                    ids: Vec::new(),
                    t_near: Vec::new(),
                    t_far: Vec::new(),
                    steps: 0,
                    truncated: 0,
                };
                for i in range {
                    let before = p.ids.len();
                    let (steps, cut) = grid.traverse(origins[i], directions[i], t_max[i], |id, a, b| {
                        p.ids.push(id as i64);
                        p.t_near.push(a);
                        p.t_far.push(b);
                    });
                    p.counts.push((p.ids.len() - before) as i64);
                    p.steps += steps;
                    p.truncated += cut as usize;
                }
                p
            })
            .collect();
        let total: usize = parts.iter().map(|p| p.ids.len()).sum();
        let mut out = RayHits {
            offsets: Vec::with_capacity(r + 1),
            voxel_ids: Vec::with_capacity(total),
            t_near: Vec::with_capacity(total),
            t_far: Vec::with_capacity(total),
            steps: 0,
            truncated_rays: 0,
        };
        out.offsets.push(0);
        let mut acc = 0i64;
        for p in parts {
            for c in p.counts {
                acc += c;
                out.offsets.push(acc);
            }
            out.voxel_ids.extend_from_slice(&p.ids);
            out.t_near.extend_from_slice(&p.t_near);
            out.t_far.extend_from_slice(&p.t_far);
            out.steps += p.steps;
            out.truncated_rays += p.truncated;
        }
        Ok(out)
    }

    /// Sample each ray for rendering: `k = n_stratified` samples over the allocated voxels it crosses and
    /// `j = n_surface` samples around its measured depth.
    ///
    /// - Stratified: the crossed intervals of [`Octree::raycast`] are laid end to end (total length `L`, gaps
    ///   skipped) and cut into `k` bins of length `L / k`; bin `b` gets one sample at cumulative length
    ///   `(b + u) L / k`, with `u` uniform in `[0, 1)` when `jitter` and `0.5` otherwise, mapped back to its voxel.
    ///   Rays that cross no allocated voxel get `k` invalid samples.
    /// - Surface: for `depth[r]` finite and `> 0`, the band `[(1 - band) d, (1 + band) d]` is cut into `j` equal
    ///   bins, one sample each (jittered likewise); otherwise the `j` samples are invalid. `depth` is in ray
    ///   parameter units; surface samples are not clipped to `t_max` (pass `t_max >= (1 + band) d` to keep every
    ///   row within `[0, t_max]`).
    ///
    /// Valid samples are sorted ascending per row; invalid ones follow with `t = t_max[r]`. The jitter of sample
    /// slot `q` of ray `r` is [`uniform01`]`(seed, r, q)`, so results do not depend on threads or batching.
    /// Errors as [`Octree::raycast`], plus `depth` of another length, `surface_band` outside `[0, 1)`, and more
    /// than [`MAX_SAMPLES_PER_RAY`] samples per ray.
    ///
    /// ```
    /// use glam::Vec3;
    /// use o2v_core::raycast::RaySampling;
    /// let mut t = o2v_core::Octree::new(1.0, 0).unwrap();
    /// t.allocate_points(&[Vec3::new(0.5, 0.5, 0.5), Vec3::new(2.5, 0.5, 0.5)]);
    /// let cfg = RaySampling { n_stratified: 4, n_surface: 2, surface_band: 0.1, seed: 0, jitter: false };
    /// let o = [Vec3::new(0.0, 0.5, 0.5)];
    /// let x = Vec3::X;
    /// let s = t.sample_rays(&o, &[x], &[5.0], &[2.0], &cfg).unwrap();
    /// // crossed [0, 1] and [2, 3]: bins of length 0.5 centred at 0.25, 0.75 | 2.25, 2.75; band [1.8, 2.2]
    /// assert_eq!(s.t, vec![0.25, 0.75, 1.9, 2.1, 2.25, 2.75]);
    /// assert!(s.valid.iter().all(|&v| v));
    /// let s = t.sample_rays(&o, &[x], &[5.0], &[f32::NAN], &cfg).unwrap();
    /// assert_eq!(s.t[4..], [5.0, 5.0]);
    /// assert_eq!(s.valid, vec![true, true, true, true, false, false]);
    /// ```
    pub fn sample_rays(
        &self,
        origins: &[Vec3],
        directions: &[Vec3],
        t_max: &[f32],
        depth: &[f32],
        sampling: &RaySampling,
    ) -> Result<RaySamples> {
        validate_rays(origins, directions, t_max)?;
        let r = origins.len();
        if depth.len() != r {
            return Err(O2vError::invalid(
                "depth",
                format!("expected {r} values (one per ray), got {}", depth.len()),
            ));
        }
        let band = sampling.surface_band;
        if !(band.is_finite() && (0.0..1.0).contains(&band)) {
            return Err(O2vError::invalid(
                "surface_band",
                format!("expected a value in [0, 1), got {band}"),
            ));
        }
        let (k, j) = (sampling.n_stratified, sampling.n_surface);
        let n = k.saturating_add(j);
        if n > MAX_SAMPLES_PER_RAY {
            return Err(O2vError::invalid(
                "n_stratified/n_surface",
                format!("expected at most {MAX_SAMPLES_PER_RAY} samples per ray, got {k} + {j}"),
            ));
        }
        let mut out = RaySamples {
            t: vec![0.0; r * n],
            valid: vec![false; r * n],
            samples_per_ray: n,
        };
        if n == 0 {
            return Ok(out);
        }
        let grid = self.grid();
        let seed = sampling.seed;
        let jitter = sampling.jitter;
        let u = move |ray: usize, slot: usize| -> f64 {
            if jitter {
                uniform01(seed, ray as u64, slot as u64) as f64
            } else {
                0.5
            }
        };
        out.t
            .par_chunks_mut(CHUNK * n)
            .zip(out.valid.par_chunks_mut(CHUNK * n))
            .enumerate()
            .for_each(|(c, (ts, valid))| {
                let mut hits: Vec<(f32, f32)> = Vec::new();
                let mut row: Vec<f32> = Vec::with_capacity(n);
                for (q, (ts, valid)) in ts.chunks_mut(n).zip(valid.chunks_mut(n)).enumerate() {
                    let i = c * CHUNK + q;
                    row.clear();
                    if k > 0 {
                        hits.clear();
                        if let Some(g) = &grid {
                            g.traverse(origins[i], directions[i], t_max[i], |_, a, b| hits.push((a, b)));
                        }
                        let total: f64 = hits.iter().map(|&(a, b)| b as f64 - a as f64).sum();
                        if !hits.is_empty() {
                            let mut v = 0; // voxel of the current sample
                            let mut cum = 0f64; // crossed length before voxel v
                            for b in 0..k {
                                let x = (b as f64 + u(i, b)) / k as f64 * total;
                                while v + 1 < hits.len() {
                                    let len = hits[v].1 as f64 - hits[v].0 as f64;
                                    if cum + len <= x {
                                        cum += len;
                                        v += 1;
                                    } else {
                                        break;
                                    }
                                }
                                let (a, bb) = hits[v];
                                row.push(((a as f64 + (x - cum)) as f32).clamp(a, bb));
                            }
                        }
                    }
                    let d = depth[i];
                    if j > 0 && d.is_finite() && d > 0.0 {
                        let lo = (1.0 - band as f64) * d as f64;
                        let hi = (1.0 + band as f64) * d as f64;
                        for b in 0..j {
                            row.push((lo + (b as f64 + u(i, k + b)) / j as f64 * (hi - lo)) as f32);
                        }
                    }
                    row.sort_unstable_by(f32::total_cmp);
                    let m = row.len();
                    ts[..m].copy_from_slice(&row);
                    ts[m..].fill(t_max[i]);
                    valid[..m].fill(true);
                }
            });
        Ok(out)
    }
}

impl VoxelMap {
    /// [`Octree::raycast`] on this map's base grid.
    ///
    /// ```
    /// use glam::Vec3;
    /// let mut map = o2v_core::VoxelMap::new(o2v_core::MapConfig::default()).unwrap();
    /// map.octree.allocate_points(&[Vec3::new(0.05, 0.05, 0.05)]);
    /// let hits = map.raycast(&[Vec3::new(0.05, 0.05, -1.0)], &[Vec3::Z], &[2.0]).unwrap();
    /// assert_eq!(hits.voxel_ids, vec![0]);
    /// ```
    pub fn raycast(&self, origins: &[Vec3], directions: &[Vec3], t_max: &[f32]) -> Result<RayHits> {
        self.octree.raycast(origins, directions, t_max)
    }

    /// [`Octree::sample_rays`] on this map's base grid.
    ///
    /// ```
    /// use o2v_core::raycast::RaySampling;
    /// let mut map = o2v_core::VoxelMap::new(o2v_core::MapConfig::default()).unwrap();
    /// map.octree.allocate_points(&[glam::Vec3::new(0.05, 0.05, 0.05)]);
    /// let cfg = RaySampling { n_stratified: 2, n_surface: 0, jitter: false, ..Default::default() };
    /// let s = map.sample_rays(&[glam::Vec3::new(0.05, 0.05, -1.0)], &[glam::Vec3::Z], &[2.0], &[0.0], &cfg).unwrap();
    /// assert_eq!(s.valid, vec![true, true]);
    /// ```
    pub fn sample_rays(
        &self,
        origins: &[Vec3],
        directions: &[Vec3],
        t_max: &[f32],
        depth: &[f32],
        sampling: &RaySampling,
    ) -> Result<RaySamples> {
        self.octree.sample_rays(origins, directions, t_max, depth, sampling)
    }
}
