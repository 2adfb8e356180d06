//! Text relevance of the leaf voxels: cosine against the fused features and LERF relevancy.
//!
//! For text feature `t` (normalised here) and the fused feature `F` of a (leaf, scale) queue
//! ([`crate::features::FeatureQueues::fused_into`], unit length), the cosine is `c = t . F`. LERF relevancy against
//! canonical negatives `n_j` (normalised) is
//! `rel = min_j exp(10 c) / (exp(10 c) + exp(10 c_j)) = min_j sigmoid(10 (c - c_j)) = sigmoid(10 (c - max_j c_j))`,
//! computed in the overflow-free sigmoid form. A leaf's score is the maximum over the scales it has data at, and its
//! best scale is the argmax (lowest scale on ties).
//!
//! Leaves and scales without any observation are **unobserved**: cosine `-inf`, `observed = false`; a leaf with no
//! observed scale gets relevancy `0` and best scale `-1`. Nothing is ever NaN. Leaves come in ascending id order,
//! the order of [`crate::Octree::leaf_ids`].

use crate::error::{O2vError, Result};
use crate::features::dot;
use crate::fusion::normalize_feature;
use crate::map::VoxelMap;
use rayon::prelude::*;

/// Cosines of text features against the fused feature of every leaf and scale.
///
/// ```
/// let config = o2v_core::MapConfig { feature_dim: 2, num_scales: 2, ..Default::default() };
/// let mut map = o2v_core::VoxelMap::new(config).unwrap();
/// map.octree.allocate_points(&[glam::Vec3::ZERO]);
/// map.queues.observe(0, 1, &[1.0, 0.0], 1.0, 0).unwrap(); // only scale 1 is observed
/// let s = map.leaf_scores(&[1.0, 0.0, 0.0, 1.0]).unwrap(); // T = 2 texts
/// assert_eq!((s.leaf_ids.clone(), s.observed.clone()), (vec![0], vec![false, true]));
/// let (l, sc) = (s.leaf_ids.len(), 2);
/// let cos = |text: usize, leaf: usize, scale: usize| s.cosine[(text * l + leaf) * sc + scale];
/// assert_eq!((cos(0, 0, 1), cos(1, 0, 1)), (1.0, 0.0));
/// assert_eq!(cos(0, 0, 0), f32::NEG_INFINITY);
/// ```
#[derive(Clone, Debug, Default, PartialEq)]
pub struct LeafScores {
    /// `(L,)` leaf node ids, ascending.
    pub leaf_ids: Vec<u32>,
    /// `(T, L, S)` cosines; `-inf` where unobserved.
    pub cosine: Vec<f32>,
    /// `(L, S)` whether the (leaf, scale) queue holds any observation.
    pub observed: Vec<bool>,
}

/// LERF relevancy of text features for every leaf.
///
/// ```
/// let config = o2v_core::MapConfig { feature_dim: 2, num_scales: 1, ..Default::default() };
/// let mut map = o2v_core::VoxelMap::new(config).unwrap();
/// map.octree.allocate_points(&[glam::Vec3::ZERO, glam::Vec3::ONE]); // leaves 0 and 1
/// map.queues.observe(0, 0, &[1.0, 0.0], 1.0, 0).unwrap(); // only leaf 0 is observed
/// let r = map.leaf_relevance(&[1.0, 0.0], &[0.0, 1.0]).unwrap();
/// assert_eq!(r.leaf_ids, vec![0, 1]);
/// assert_eq!(r.relevancy[0], o2v_core::relevance::sigmoid(10.0)); // cos 1 against a negative at cos 0
/// assert_eq!((r.relevancy[1], r.best_scale.clone()), (0.0, vec![0, -1]));
/// ```
#[derive(Clone, Debug, Default, PartialEq)]
pub struct LeafRelevance {
    /// `(L,)` leaf node ids, ascending.
    pub leaf_ids: Vec<u32>,
    /// `(T, L)` relevancy in `[0, 1]` at the best scale; 0 where no scale is observed.
    pub relevancy: Vec<f32>,
    /// `(T, L)` the scale giving the relevancy, -1 where no scale is observed.
    pub best_scale: Vec<i32>,
}

/// Fused features of the leaves.
///
/// ```
/// let config = o2v_core::MapConfig { feature_dim: 2, num_scales: 2, ..Default::default() };
/// let mut map = o2v_core::VoxelMap::new(config).unwrap();
/// map.octree.allocate_points(&[glam::Vec3::ZERO, glam::Vec3::ONE]);
/// map.queues.observe(1, 0, &[0.0, 5.0], 1.0, 0).unwrap();
/// let f = map.fused_features(Some(0)).unwrap(); // one scale: (L, D) and (L,)
/// assert_eq!(f.leaf_ids, vec![0, 1]);
/// assert_eq!(f.features, vec![0.0, 0.0, 0.0, 1.0]); // a zero row for the unobserved leaf, unit rows otherwise
/// assert_eq!(f.observed, vec![false, true]);
/// ```
#[derive(Clone, Debug, Default, PartialEq)]
pub struct FusedFeatures {
    /// `(L,)` leaf node ids, ascending.
    pub leaf_ids: Vec<u32>,
    /// `(L, S, D)` (all scales) or `(L, D)` (one scale) unit features, zero rows where unobserved.
    pub features: Vec<f32>,
    /// `(L, S)` or `(L,)` whether observed.
    pub observed: Vec<bool>,
}

/// `1 / (1 + exp(-x))` without overflow.
///
/// ```
/// use o2v_core::relevance::sigmoid;
/// assert_eq!(sigmoid(0.0), 0.5);
/// assert!(sigmoid(-200.0) >= 0.0 && sigmoid(200.0) == 1.0); // no overflow
/// ```
#[inline]
pub fn sigmoid(x: f32) -> f32 {
    if x >= 0.0 {
        1.0 / (1.0 + (-x).exp())
    } else {
        let e = x.exp();
        e / (1.0 + e)
    }
}

/// LERF relevancy of a positive cosine against negative cosines: `min_j softmax(10 [c, c_j])[0]` (1 if none).
///
/// ```
/// let r = o2v_core::relevance::lerf_relevancy(0.3, &[0.2, 0.25]);
/// let direct = (10.0f32 * 0.3).exp() / ((10.0f32 * 0.3).exp() + (10.0f32 * 0.25).exp());
/// assert!((r - direct).abs() < 1e-6);
/// ```
#[inline]
pub fn lerf_relevancy(c: f32, negatives: &[f32]) -> f32 {
    let worst = negatives.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    if worst == f32::NEG_INFINITY {
        1.0
    } else {
        sigmoid(10.0 * (c - worst))
    }
}

/// Normalise the rows of a `(T, D)` buffer; errors name `name` for a wrong size, NaN/inf or a zero row.
fn unit_rows(name: &'static str, data: &[f32], dim: usize) -> Result<Vec<f32>> {
    if dim == 0 || data.len() % dim != 0 {
        return Err(O2vError::invalid(
            name,
            format!("expected (T, {dim}) values, got {}", data.len()),
        ));
    }
    let mut v = data.to_vec();
    for (i, row) in v.chunks_mut(dim).enumerate() {
        if row.iter().any(|x| !x.is_finite()) {
            return Err(O2vError::invalid(
                name,
                format!("expected finite values, row {i} has a NaN or inf"),
            ));
        }
        if !normalize_feature(row) {
            return Err(O2vError::invalid(name, format!("row {i} has zero norm")));
        }
    }
    Ok(v)
}

impl VoxelMap {
    /// Fused features of all current leaves: at every scale (`scale = None`, `(L, S, D)`) or one (`(L, D)`).
    ///
    /// ```
    /// let config = o2v_core::MapConfig { feature_dim: 2, num_scales: 2, ..Default::default() };
    /// let mut map = o2v_core::VoxelMap::new(config).unwrap();
    /// map.octree.allocate_points(&[glam::Vec3::ZERO]);
    /// map.queues.observe(0, 1, &[0.0, 3.0], 1.0, 0).unwrap();
    /// let f = map.fused_features(None).unwrap();
    /// assert_eq!(f.observed, vec![false, true]);
    /// assert_eq!(f.features, vec![0.0, 0.0, 0.0, 1.0]);
    /// ```
    pub fn fused_features(&self, scale: Option<usize>) -> Result<FusedFeatures> {
        let s_count = self.config.num_scales;
        if let Some(s) = scale {
            if s >= s_count {
                return Err(O2vError::invalid(
                    "scale",
                    format!("expected 0..{s_count} or None, got {s}"),
                ));
            }
        }
        let leaf_ids = self.octree.leaf_ids();
        let d = self.config.feature_dim;
        let scales: Vec<usize> = scale.map_or((0..s_count).collect(), |s| vec![s]);
        let per = scales.len();
        let mut features = vec![0.0f32; leaf_ids.len() * per * d];
        let mut observed = vec![false; leaf_ids.len() * per];
        if d > 0 {
            features
                .par_chunks_mut(per * d)
                .zip(observed.par_chunks_mut(per))
                .zip(leaf_ids.par_iter())
                .for_each_init(Vec::new, |tmp, ((f, o), &leaf)| {
                    for (j, &s) in scales.iter().enumerate() {
                        o[j] = self.queues.fused_into(leaf, s, &mut f[j * d..(j + 1) * d], tmp);
                    }
                });
        }
        Ok(FusedFeatures {
            leaf_ids,
            features,
            observed,
        })
    }

    /// Cosines `(T, L, S)` of the text features `text` (`(T, D)`, normalised here) against every leaf's fused
    /// features (rayon over leaves). Unobserved (leaf, scale) pairs get `-inf`.
    ///
    /// ```
    /// let config = o2v_core::MapConfig { feature_dim: 2, num_scales: 1, ..Default::default() };
    /// let mut map = o2v_core::VoxelMap::new(config).unwrap();
    /// map.octree.allocate_points(&[glam::Vec3::ZERO, glam::Vec3::ONE]);
    /// map.queues.observe(0, 0, &[1.0, 1.0], 1.0, 0).unwrap();
    /// let s = map.leaf_scores(&[2.0, 0.0]).unwrap();
    /// assert!((s.cosine[0] - 0.5f32.sqrt()).abs() < 1e-6);
    /// assert_eq!(s.cosine[1], f32::NEG_INFINITY);
    /// assert_eq!(s.observed, vec![true, false]);
    /// ```
    pub fn leaf_scores(&self, text: &[f32]) -> Result<LeafScores> {
        let d = self.config.feature_dim;
        let text = unit_rows("text_features", text, d)?;
        let t = text.len() / d;
        let s_count = self.config.num_scales;
        let leaf_ids = self.octree.leaf_ids();
        let l = leaf_ids.len();
        // leaf-major (L, S, T) first, transposed to (T, L, S) at the end
        let tt = t.max(1); // stride that keeps one chunk per leaf even for T = 0
        let mut by_leaf = vec![f32::NEG_INFINITY; l * s_count * tt];
        let mut observed = vec![false; l * s_count];
        by_leaf
            .par_chunks_mut(s_count * tt)
            .zip(observed.par_chunks_mut(s_count))
            .zip(leaf_ids.par_iter())
            .for_each_init(
                || (vec![0f32; d], Vec::new()),
                |(fused, tmp), ((cos, obs), &leaf)| {
                    for s in 0..s_count {
                        if self.queues.fused_into(leaf, s, fused, tmp) {
                            obs[s] = true;
                            for (j, row) in text.chunks_exact(d).enumerate() {
                                cos[s * tt + j] = dot(fused, row);
                            }
                        }
                    }
                },
            );
        let mut cosine = vec![0f32; t * l * s_count];
        cosine
            .par_chunks_mut((l * s_count).max(1))
            .enumerate()
            .for_each(|(j, out)| {
                for (i, o) in out.iter_mut().enumerate() {
                    *o = by_leaf[i * tt + j];
                }
            });
        Ok(LeafScores {
            leaf_ids,
            cosine,
            observed,
        })
    }

    /// LERF relevancy `(T, L)` of `text` (`(T, D)`) against canonical `negatives` (`(Nn, D)`, at least one), at
    /// each leaf's best observed scale (see the module documentation).
    ///
    /// ```
    /// let config = o2v_core::MapConfig { feature_dim: 2, num_scales: 1, ..Default::default() };
    /// let mut map = o2v_core::VoxelMap::new(config).unwrap();
    /// map.octree.allocate_points(&[glam::Vec3::ZERO]);
    /// map.queues.observe(0, 0, &[1.0, 0.0], 1.0, 0).unwrap();
    /// let r = map.leaf_relevance(&[1.0, 0.0], &[0.0, 1.0]).unwrap();
    /// assert!((r.relevancy[0] - 1.0 / (1.0 + (-10.0f32).exp())).abs() < 1e-6);
    /// assert_eq!(r.best_scale, vec![0]);
    /// ```
    pub fn leaf_relevance(&self, text: &[f32], negatives: &[f32]) -> Result<LeafRelevance> {
        let d = self.config.feature_dim;
        let text = unit_rows("text_features", text, d)?;
        let neg = unit_rows("negative_features", negatives, d)?;
        if neg.is_empty() {
            return Err(O2vError::invalid(
                "negative_features",
                "expected at least one canonical negative",
            ));
        }
        let t = text.len() / d;
        let s_count = self.config.num_scales;
        let leaf_ids = self.octree.leaf_ids();
        let l = leaf_ids.len();
        let mut rel_by_leaf = vec![0f32; l * t];
        let mut best_by_leaf = vec![-1i32; l * t];
        rel_by_leaf
            .par_chunks_mut(t.max(1))
            .zip(best_by_leaf.par_chunks_mut(t.max(1)))
            .zip(leaf_ids.par_iter())
            .for_each_init(
                || (vec![0f32; d], Vec::new(), Vec::new()),
                |(fused, tmp, negc), ((rel, best), &leaf)| {
                    for s in 0..s_count {
                        if !self.queues.fused_into(leaf, s, fused, tmp) {
                            continue;
                        }
                        negc.clear();
                        negc.extend(neg.chunks_exact(d).map(|n| dot(fused, n)));
                        for (j, row) in text.chunks_exact(d).enumerate() {
                            let r = lerf_relevancy(dot(fused, row), negc);
                            if best[j] < 0 || r > rel[j] {
                                rel[j] = r;
                                best[j] = s as i32;
                            }
                        }
                    }
                },
            );
        let mut relevancy = vec![0f32; t * l];
        let mut best_scale = vec![-1i32; t * l];
        for i in 0..l {
            for j in 0..t {
                relevancy[j * l + i] = rel_by_leaf[i * t + j];
                best_scale[j * l + i] = best_by_leaf[i * t + j];
            }
        }
        Ok(LeafRelevance {
            leaf_ids,
            relevancy,
            best_scale,
        })
    }
}
