//! Trilinear interpolation weights over the 8 corners of the base voxel that holds a point.

use crate::key::voxel_key;
use crate::octree::Octree;
use glam::Vec3;
use rayon::prelude::*;

/// Corner ids and trilinear weights for a batch of points (row-major `(N, 8)` arrays).
///
/// Corner `i` of a row is at offset [`crate::key::corner_offset`]`(i)` of the voxel. Points outside allocated voxels
/// (or non-finite) have `valid = false`, ids `-1` and weights `0`.
///
/// ```
/// let mut t = o2v_core::Octree::new(1.0, 0).unwrap();
/// t.allocate_points(&[glam::Vec3::splat(0.5)]);
/// let r: o2v_core::TrilinearLookup = t.trilinear(&[glam::Vec3::new(0.0, 0.0, 0.0)]);
/// assert_eq!(r.corner_ids[..8], [0, 1, 2, 3, 4, 5, 6, 7]);
/// assert_eq!(r.weights[0], 1.0); // at corner 0
/// assert_eq!(r.valid, vec![true]);
/// ```
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TrilinearLookup {
    /// `(N, 8)` corner ids, `-1` for invalid points.
    pub corner_ids: Vec<i64>,
    /// `(N, 8)` weights, each valid row sums to 1.
    pub weights: Vec<f32>,
    /// `(N,)` whether the point lies in an allocated base voxel.
    pub valid: Vec<bool>,
}

/// The 8 trilinear weights of local coordinates `f` in `[0, 1]^3`, corner `i` at offset `(i&1, i>>1&1, i>>2&1)`.
///
/// ```
/// let w = o2v_core::corners::trilinear_weights(glam::Vec3::new(0.25, 0.5, 1.0));
/// assert!((w.iter().sum::<f32>() - 1.0).abs() < 1e-6);
/// assert!((w[4] - 0.75 * 0.5).abs() < 1e-6); // corner (0, 0, 1)
/// ```
#[inline]
pub fn trilinear_weights(f: Vec3) -> [f32; 8] {
    let g = Vec3::ONE - f;
    let mut w = [0f32; 8];
    for (i, wi) in w.iter_mut().enumerate() {
        let x = if i & 1 == 1 { f.x } else { g.x };
        let y = if i & 2 == 2 { f.y } else { g.y };
        let z = if i & 4 == 4 { f.z } else { g.z };
        *wi = x * y * z;
    }
    w
}

impl Octree {
    /// Corner ids and trilinear weights for each point (rayon-parallel).
    ///
    /// ```
    /// use glam::Vec3;
    /// let mut t = o2v_core::Octree::new(1.0, 0).unwrap();
    /// t.allocate_points(&[Vec3::splat(0.5)]);
    /// let r = t.trilinear(&[Vec3::new(0.5, 0.5, 0.5), Vec3::new(5.0, 0.0, 0.0)]);
    /// assert_eq!(r.valid, vec![true, false]);
    /// assert!(r.weights[..8].iter().all(|&w| (w - 0.125).abs() < 1e-6));
    /// assert_eq!(r.corner_ids[8], -1);
    /// ```
    pub fn trilinear(&self, points: &[Vec3]) -> TrilinearLookup {
        let n = points.len();
        let mut out = TrilinearLookup {
            corner_ids: vec![-1; n * 8],
            weights: vec![0.0; n * 8],
            valid: vec![false; n],
        };
        let s = self.voxel_size();
        const CHUNK: usize = 4096;
        out.corner_ids
            .par_chunks_mut(CHUNK * 8)
            .zip(out.weights.par_chunks_mut(CHUNK * 8))
            .zip(out.valid.par_chunks_mut(CHUNK))
            .zip(points.par_chunks(CHUNK))
            .for_each(|(((ids, ws), valid), pts)| {
                for (j, &p) in pts.iter().enumerate() {
                    let Some(key) = voxel_key(p, s) else { continue };
                    let Some(base) = self.base_id(key) else { continue };
                    let f = (p / s - key.as_vec3()).clamp(Vec3::ZERO, Vec3::ONE);
                    let w = trilinear_weights(f);
                    let corners = &self.bases()[base as usize].corners;
                    for i in 0..8 {
                        ids[j * 8 + i] = corners[i] as i64;
                        ws[j * 8 + i] = w[i];
                    }
                    valid[j] = true;
                }
            });
        out
    }
}
