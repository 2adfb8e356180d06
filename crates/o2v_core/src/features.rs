//! Per-leaf, per-scale language feature queues in one contiguous arena, and the multi-view voting rule.
//!
//! # The voting rule
//!
//! A queue holds up to `Q = queue_capacity` entries `(M_q, K_q, last_seen_q)`. An observation `f` (any non-zero
//! vector; it is normalised to `f^ = f / |f|`) with weight `k > 0` in frame `t`:
//! - finds the entry most similar to it, `q* = argmax_q cos(M_q, f^)` (ties: lowest index);
//! - if `cos(M_q*, f^) >= merge_threshold` it **merges**: `M <- (K M + k f^) / (K + k)`, `K <- K + k`,
//!   `last_seen <- t`;
//! - else it **opens** a new entry `(f^, k, t)`, appended while the queue has room, otherwise replacing the entry of
//!   lowest `K` (ties: lowest index).
//!
//! `M_q` is kept as the exact weighted mean of the unit observations merged into it (it is **not** rescaled to unit
//! length after a merge; the "renormalisation" of the paper is applied whenever a direction is read: cosines, fused
//! and strongest features are computed from `M_q / |M_q|`). This makes the closed form exact: an entry that absorbed
//! observations `(f_i, k_i)` holds `M = sum_i k_i f^_i / sum_i k_i` and `K = sum_i k_i`, and
//! the **fused feature** of a queue, `normalise(sum_q K_q M_q)`, equals `normalise(sum_i k_i f^_i)` over every
//! observation still held (i.e. not evicted). Zero-weight observations are ignored.
//!
//! # Memory layout
//!
//! - `slots: Vec<u32>` of length `num_nodes * S`: entry `node * S + scale` is the block id of that queue or
//!   [`NO_BLOCK`]. Blocks are allocated lazily on the first observation of a (node, scale) pair and never freed
//!   (ids are append-only; the table grows with the node count).
//! - Block `b` owns `Q` consecutive feature rows: values `[b * Q * D, (b + 1) * Q * D)` of one contiguous arena
//!   ([`FeatureRows`], f16 or f32 by [`MapConfig::feature_precision`]), weights and last-seen frames
//!   `[b * Q, (b + 1) * Q)` of `weights: Vec<f32>` and `last_seen: Vec<u32>`, and `lens[b]` (entries in use, the
//!   first `lens[b]` rows). So one queue is one cache-friendly `Q x D` tile, and memory is `Q * D * (2 or 4) + 8 Q + 1`
//!   bytes per observed (node, scale) pair, nothing for unobserved ones.
//! - Saved maps store each distinct row once and only the entries in use (`queue_codec`, the `QUEU` section).

use crate::config::{FeaturePrecision, MapConfig};
use crate::error::{O2vError, Result};
use half::f16;
use half::slice::HalfFloatSliceExt;
use rayon::prelude::*;

mod queue_codec;

/// Marker for "no block" in the slot table.
///
/// ```
/// let q = o2v_core::features::FeatureQueues::new(&Default::default());
/// assert_eq!(q.block_of(0, 0), None); // a slot of NO_BLOCK, or no slot at all
/// assert_eq!(o2v_core::features::NO_BLOCK, u32::MAX);
/// ```
pub const NO_BLOCK: u32 = u32::MAX;

/// Largest norm a queue row in use may have in a saved map. A row is a weighted mean of unit vectors (norm `<= 1`
/// in exact arithmetic); rounding of the f32 merges and of f16 storage lifts it a little above 1 (under `1e-4` over
/// 4000 merges, `long_runs_keep_rows_unit_ish` in `tests/features.rs`), so the decoder allows a wide margin and
/// refuses anything larger as corrupt.
///
/// ```
/// assert!(o2v_core::features::MAX_ROW_NORM > 1.0 && o2v_core::features::MAX_ROW_NORM < 1.1);
/// ```
pub const MAX_ROW_NORM: f64 = 1.05;

/// The contiguous arena of queue feature rows, in the storage precision of the map.
///
/// ```
/// use o2v_core::features::{FeatureQueues, FeatureRows};
/// let q = FeatureQueues::new(&Default::default()); // f16 by default
/// assert!(matches!(q.to_parts().rows, FeatureRows::F16(ref v) if v.is_empty()));
/// ```
#[derive(Clone, Debug, PartialEq)]
pub enum FeatureRows {
    /// Half-precision rows.
    F16(Vec<f16>),
    /// Single-precision rows.
    F32(Vec<f32>),
}

impl FeatureRows {
    /// Number of stored values.
    ///
    /// ```
    /// let rows = o2v_core::features::FeatureRows::F32(vec![0.5; 6]);
    /// assert_eq!(rows.len(), 6);
    /// ```
    pub fn len(&self) -> usize {
        match self {
            FeatureRows::F16(v) => v.len(),
            FeatureRows::F32(v) => v.len(),
        }
    }

    /// Whether no values are stored.
    ///
    /// ```
    /// assert!(o2v_core::features::FeatureRows::F16(Vec::new()).is_empty());
    /// ```
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Make at least `n` values available (zeros), growing geometrically. The f32 arena grows into a freshly
    /// zero-allocated buffer (untouched pages stay unmapped until a row is written), so opening a block costs no
    /// memset; values past the blocks in use are zero.
    fn grow(&mut self, n: usize) {
        match self {
            FeatureRows::F16(v) => {
                if v.len() < n {
                    v.resize(n.max(v.len() * 2), f16::ZERO)
                }
            }
            FeatureRows::F32(v) => {
                if v.len() < n {
                    let mut w = vec![0f32; n.max(v.len() * 2)];
                    w[..v.len()].copy_from_slice(v);
                    *v = w;
                }
            }
        }
    }

    /// A copy of the first `n` values.
    fn prefix(&self, n: usize) -> FeatureRows {
        match self {
            FeatureRows::F16(v) => FeatureRows::F16(v[..n].to_vec()),
            FeatureRows::F32(v) => FeatureRows::F32(v[..n].to_vec()),
        }
    }

    /// Convert values `[start, start + out.len())` into `out`.
    fn load(&self, start: usize, out: &mut [f32]) {
        match self {
            FeatureRows::F16(v) => v[start..start + out.len()].convert_to_f32_slice(out),
            FeatureRows::F32(v) => out.copy_from_slice(&v[start..start + out.len()]),
        }
    }

    fn copy_within(&mut self, src: std::ops::Range<usize>, dest: usize) {
        match self {
            FeatureRows::F16(v) => v.copy_within(src, dest),
            FeatureRows::F32(v) => v.copy_within(src, dest),
        }
    }
}

/// Storage element of the arena (f16 or f32), converted to and from f32 in bulk.
trait Elem: Copy + Send + Sync {
    fn load(src: &[Self], dst: &mut [f32]);
    fn store(src: &[f32], dst: &mut [Self]);
}

impl Elem for f32 {
    fn load(src: &[f32], dst: &mut [f32]) {
        dst.copy_from_slice(src)
    }
    fn store(src: &[f32], dst: &mut [f32]) {
        dst.copy_from_slice(src)
    }
}

impl Elem for f16 {
    fn load(src: &[f16], dst: &mut [f32]) {
        src.convert_to_f32_slice(dst)
    }
    fn store(src: &[f32], dst: &mut [f16]) {
        dst.convert_from_f32_slice(src)
    }
}

/// One vote of a batch: observation `feature` (an index into the batch's unit feature table) with weight `k` for the
/// queue of (`node`, `scale`).
///
/// ```
/// use o2v_core::features::{FeatureQueues, Vote};
/// let config = o2v_core::MapConfig { feature_dim: 2, num_scales: 2, queue_capacity: 3, ..Default::default() };
/// let mut q = FeatureQueues::new(&config);
/// let vote = Vote { node: 4, scale: 1, feature: 0, k: 2.0 };
/// q.apply_votes(&[vote], &[1.0, 0.0], 9);
/// assert_eq!(q.entries(4, 1).weights, vec![2.0]);
/// ```
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Vote {
    /// Node id (a leaf).
    pub node: u32,
    /// Scale index.
    pub scale: u32,
    /// Row of the batch's unit feature table.
    pub feature: u32,
    /// Weight (> 0; zero-weight votes are skipped).
    pub k: f32,
}

/// The entries of one queue, as returned by [`FeatureQueues::entries`].
///
/// ```
/// let config = o2v_core::MapConfig { feature_dim: 2, num_scales: 2, queue_capacity: 3, ..Default::default() };
/// let mut q = o2v_core::features::FeatureQueues::new(&config);
/// q.observe(0, 0, &[0.0, 2.0], 1.5, 3).unwrap();
/// let e = q.entries(0, 0);
/// assert_eq!((e.features, e.weights, e.last_seen), (vec![0.0, 1.0], vec![1.5], vec![3]));
/// ```
#[derive(Clone, Debug, Default, PartialEq)]
pub struct QueueEntries {
    /// `(q, D)` row-major stored rows `M_q` (weighted means of unit observations, norm <= 1).
    pub features: Vec<f32>,
    /// `(q,)` weights `K_q`.
    pub weights: Vec<f32>,
    /// `(q,)` frame index of the last merge into each entry.
    pub last_seen: Vec<u32>,
}

/// Feature queues of all (node, scale) pairs (see the module documentation for the rule and the layout).
///
/// ```
/// let config = o2v_core::MapConfig { feature_dim: 2, num_scales: 1, ..Default::default() };
/// let mut q = o2v_core::features::FeatureQueues::new(&config);
/// q.observe(0, 0, &[1.0, 0.0], 2.0, 0).unwrap();
/// q.observe(0, 0, &[3.0, 0.3], 1.0, 1).unwrap(); // cosine 0.995 >= 0.85: merges
/// let e = q.entries(0, 0);
/// assert_eq!(e.weights, vec![3.0]);
/// assert_eq!(e.last_seen, vec![1]);
/// q.observe(0, 0, &[0.0, 1.0], 1.0, 2).unwrap(); // orthogonal: a second entry
/// assert_eq!(q.entries(0, 0).weights, vec![3.0, 1.0]);
/// let fused = q.fused(0, 0).unwrap();
/// assert!((fused[0] * fused[0] + fused[1] * fused[1] - 1.0).abs() < 1e-6);
/// ```
#[derive(Clone, Debug)]
pub struct FeatureQueues {
    dim: usize,
    num_scales: usize,
    capacity: usize,
    merge_threshold: f32,
    slots: Vec<u32>,
    rows: FeatureRows,
    weights: Vec<f32>,
    last_seen: Vec<u32>,
    lens: Vec<u8>,
}

/// The raw parts of [`FeatureQueues`] (for persistence), see the module documentation for their layout.
///
/// ```
/// let config = o2v_core::MapConfig { feature_dim: 2, num_scales: 2, queue_capacity: 3, ..Default::default() };
/// let mut q = o2v_core::features::FeatureQueues::new(&config);
/// q.observe(1, 1, &[1.0, 0.0], 1.0, 0).unwrap();
/// let parts = q.to_parts();
/// assert_eq!((parts.slots.len(), parts.lens.clone(), parts.weights.len()), (4, vec![1], 3));
/// assert_eq!(parts.slots[3], 0); // node 1, scale 1 -> block 0
/// ```
#[derive(Clone, Debug, PartialEq)]
pub struct QueueParts {
    /// `node * S + scale -> block id` or [`NO_BLOCK`].
    pub slots: Vec<u32>,
    /// `blocks * Q * D` feature values.
    pub rows: FeatureRows,
    /// `blocks * Q` weights.
    pub weights: Vec<f32>,
    /// `blocks * Q` last-seen frames.
    pub last_seen: Vec<u32>,
    /// `blocks` entries in use per block.
    pub lens: Vec<u8>,
}

impl FeatureQueues {
    /// Empty queues for the given map settings.
    ///
    /// ```
    /// let q = o2v_core::features::FeatureQueues::new(&o2v_core::MapConfig::default());
    /// assert_eq!((q.dim(), q.num_scales(), q.capacity(), q.num_blocks()), (512, 3, 4, 0));
    /// ```
    pub fn new(config: &MapConfig) -> Self {
        FeatureQueues {
            dim: config.feature_dim,
            num_scales: config.num_scales,
            capacity: config.queue_capacity,
            merge_threshold: config.merge_threshold,
            slots: Vec::new(),
            rows: match config.feature_precision {
                FeaturePrecision::F16 => FeatureRows::F16(Vec::new()),
                FeaturePrecision::F32 => FeatureRows::F32(Vec::new()),
            },
            weights: Vec::new(),
            last_seen: Vec::new(),
            lens: Vec::new(),
        }
    }

    /// Rebuild queues from their parts (persistence); checks that the parts fit `config` and each other.
    ///
    /// ```
    /// use o2v_core::features::FeatureQueues;
    /// let config = o2v_core::MapConfig { feature_dim: 2, num_scales: 2, queue_capacity: 3, ..Default::default() };
    /// let mut q = FeatureQueues::new(&config);
    /// q.observe(0, 1, &[1.0, 1.0], 1.0, 0).unwrap();
    /// let back = FeatureQueues::from_parts(&config, q.to_parts()).unwrap();
    /// assert_eq!(back.entries(0, 1), q.entries(0, 1));
    /// let mut bad = q.to_parts();
    /// bad.lens[0] = 9; // more entries than queue_capacity
    /// assert!(FeatureQueues::from_parts(&config, bad).is_err());
    /// ```
    pub fn from_parts(config: &MapConfig, parts: QueueParts) -> Result<Self> {
        let mut q = FeatureQueues::new(config);
        let blocks = parts.lens.len();
        let bad = |m: String| Err(O2vError::Format(m));
        let precision_ok = matches!(
            (&parts.rows, config.feature_precision),
            (FeatureRows::F16(_), FeaturePrecision::F16) | (FeatureRows::F32(_), FeaturePrecision::F32)
        );
        if !precision_ok {
            return bad("queue rows are stored in another precision than the config says".into());
        }
        if parts.rows.len() != blocks * q.capacity * q.dim
            || parts.weights.len() != blocks * q.capacity
            || parts.last_seen.len() != blocks * q.capacity
            || parts.slots.len() % q.num_scales != 0
        {
            return bad("queue arena sizes do not match the block count".into());
        }
        if parts.lens.iter().any(|&l| l as usize > q.capacity) {
            return bad("a queue holds more entries than queue_capacity".into());
        }
        let mut owned = vec![false; blocks];
        for &b in &parts.slots {
            if b != NO_BLOCK {
                if b as usize >= blocks || owned[b as usize] {
                    return bad(format!("queue slot refers to a missing or shared block {b}"));
                }
                owned[b as usize] = true;
            }
        }
        q.slots = parts.slots;
        q.rows = parts.rows;
        q.weights = parts.weights;
        q.last_seen = parts.last_seen;
        q.lens = parts.lens;
        Ok(q)
    }

    /// The raw parts (for persistence).
    ///
    /// ```
    /// let config = o2v_core::MapConfig { feature_dim: 2, num_scales: 2, queue_capacity: 3, ..Default::default() };
    /// let mut q = o2v_core::features::FeatureQueues::new(&config);
    /// q.observe(0, 0, &[1.0, 0.0], 1.0, 0).unwrap();
    /// assert_eq!(q.to_parts().rows.len(), 3 * 2); // one block of Q x D values
    /// ```
    pub fn to_parts(&self) -> QueueParts {
        QueueParts {
            slots: self.slots.clone(),
            rows: self.rows.prefix(self.rows_in_use()),
            weights: self.weights.clone(),
            last_seen: self.last_seen.clone(),
            lens: self.lens.clone(),
        }
    }

    /// Feature dimension D.
    ///
    /// ```
    /// let config = o2v_core::MapConfig { feature_dim: 8, ..Default::default() };
    /// assert_eq!(o2v_core::features::FeatureQueues::new(&config).dim(), 8);
    /// ```
    #[inline]
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Number of scales S.
    ///
    /// ```
    /// let config = o2v_core::MapConfig { num_scales: 2, ..Default::default() };
    /// assert_eq!(o2v_core::features::FeatureQueues::new(&config).num_scales(), 2);
    /// ```
    #[inline]
    pub fn num_scales(&self) -> usize {
        self.num_scales
    }

    /// Entries per queue Q.
    ///
    /// ```
    /// let config = o2v_core::MapConfig { queue_capacity: 6, ..Default::default() };
    /// assert_eq!(o2v_core::features::FeatureQueues::new(&config).capacity(), 6);
    /// ```
    #[inline]
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Number of allocated blocks (observed (node, scale) pairs).
    ///
    /// ```
    /// let config = o2v_core::MapConfig { feature_dim: 2, num_scales: 2, queue_capacity: 3, ..Default::default() };
    /// let mut q = o2v_core::features::FeatureQueues::new(&config);
    /// q.observe(0, 0, &[1.0, 0.0], 1.0, 0).unwrap();
    /// q.observe(0, 1, &[1.0, 0.0], 1.0, 0).unwrap();
    /// assert_eq!(q.num_blocks(), 2);
    /// ```
    #[inline]
    pub fn num_blocks(&self) -> usize {
        self.lens.len()
    }

    /// Bytes held by the arena, weights, frames, lengths and slot table.
    ///
    /// ```
    /// let config = o2v_core::MapConfig { feature_dim: 2, num_scales: 2, queue_capacity: 3, ..Default::default() };
    /// let mut q = o2v_core::features::FeatureQueues::new(&config);
    /// q.observe(0, 0, &[1.0, 0.0], 1.0, 0).unwrap();
    /// // 3 x 2 f16 values, 3 weights, 3 frames, 1 length, 2 slots
    /// assert_eq!(q.memory_bytes(), 3 * 2 * 2 + 3 * 4 + 3 * 4 + 1 + 2 * 4);
    /// ```
    pub fn memory_bytes(&self) -> usize {
        let row_bytes = match &self.rows {
            FeatureRows::F16(_) => self.rows_in_use() * 2,
            FeatureRows::F32(_) => self.rows_in_use() * 4,
        };
        row_bytes + self.weights.len() * 4 + self.last_seen.len() * 4 + self.lens.len() + self.slots.len() * 4
    }

    /// Values of the row arena that belong to allocated blocks (the arena may hold zeros past them).
    #[inline]
    fn rows_in_use(&self) -> usize {
        self.lens.len() * self.capacity * self.dim
    }

    /// The block id of (`node`, `scale`), if it was ever observed.
    ///
    /// ```
    /// let config = o2v_core::MapConfig { feature_dim: 2, num_scales: 2, queue_capacity: 3, ..Default::default() };
    /// let mut q = o2v_core::features::FeatureQueues::new(&config);
    /// q.observe(5, 1, &[1.0, 0.0], 1.0, 0).unwrap();
    /// assert_eq!((q.block_of(5, 1), q.block_of(5, 0), q.block_of(5, 7)), (Some(0), None, None));
    /// ```
    #[inline]
    pub fn block_of(&self, node: u32, scale: usize) -> Option<u32> {
        if scale >= self.num_scales {
            return None;
        }
        let i = node as usize * self.num_scales + scale;
        self.slots.get(i).copied().filter(|&b| b != NO_BLOCK)
    }

    /// Number of entries in use in the queue of (`node`, `scale`) (0 if never observed).
    ///
    /// ```
    /// let config = o2v_core::MapConfig { feature_dim: 2, num_scales: 2, queue_capacity: 3, ..Default::default() };
    /// let mut q = o2v_core::features::FeatureQueues::new(&config);
    /// q.observe(0, 0, &[1.0, 0.0], 1.0, 0).unwrap();
    /// q.observe(0, 0, &[0.0, 1.0], 1.0, 1).unwrap();
    /// assert_eq!((q.len_of(0, 0), q.len_of(1, 0)), (2, 0));
    /// ```
    pub fn len_of(&self, node: u32, scale: usize) -> usize {
        self.block_of(node, scale).map_or(0, |b| self.lens[b as usize] as usize)
    }

    fn ensure_block(&mut self, node: u32, scale: usize) -> u32 {
        let i = node as usize * self.num_scales + scale;
        if i >= self.slots.len() {
            let n = (node as usize + 1) * self.num_scales;
            // grow by 3/2 in whole nodes: the slot table stays a multiple of S (persistence checks it)
            let grown = (self.slots.len() * 3 / 2).div_ceil(self.num_scales) * self.num_scales;
            self.slots.resize(n.max(grown), NO_BLOCK);
        }
        if self.slots[i] == NO_BLOCK {
            let b = self.lens.len();
            self.lens.push(0);
            self.weights.resize((b + 1) * self.capacity, 0.0);
            self.last_seen.resize((b + 1) * self.capacity, 0);
            self.rows.grow((b + 1) * self.capacity * self.dim);
            self.slots[i] = b as u32;
        }
        self.slots[i]
    }

    fn check_scale(&self, scale: usize) -> Result<()> {
        if scale >= self.num_scales {
            return Err(O2vError::invalid(
                "scale",
                format!("expected 0..{}, got {scale}", self.num_scales),
            ));
        }
        Ok(())
    }

    /// Vote one observation `f` (normalised here; must be finite and non-zero, length D) with weight `k >= 0` into the
    /// queue of (`node`, `scale`) in frame `frame` (rule in the module documentation). `k == 0` changes nothing.
    ///
    /// ```
    /// let config = o2v_core::MapConfig { feature_dim: 2, num_scales: 2, queue_capacity: 3, ..Default::default() };
    /// let mut q = o2v_core::features::FeatureQueues::new(&config);
    /// q.observe(0, 0, &[2.0, 0.0], 1.0, 0).unwrap(); // normalised to (1, 0)
    /// q.observe(0, 0, &[1.0, 0.1], 3.0, 1).unwrap(); // cosine 0.995: merges
    /// assert_eq!(q.entries(0, 0).weights, vec![4.0]);
    /// assert!(q.observe(0, 0, &[f32::NAN, 0.0], 1.0, 2).is_err());
    /// assert!(q.observe(0, 0, &[1.0, 0.0], -1.0, 2).is_err());
    /// ```
    pub fn observe(&mut self, node: u32, scale: usize, f: &[f32], k: f32, frame: u32) -> Result<()> {
        self.check_scale(scale)?;
        if f.len() != self.dim {
            return Err(O2vError::invalid(
                "f",
                format!("expected {} values, got {}", self.dim, f.len()),
            ));
        }
        if !(k.is_finite() && k >= 0.0) {
            return Err(O2vError::invalid(
                "k",
                format!("expected a finite weight >= 0, got {k}"),
            ));
        }
        let unit = normalized(f).ok_or_else(|| O2vError::invalid("f", "expected a finite, non-zero feature"))?;
        if k == 0.0 {
            return Ok(());
        }
        let vote = Vote {
            node,
            scale: scale as u32,
            feature: 0,
            k,
        };
        self.apply_votes(&[vote], &unit, frame);
        Ok(())
    }

    /// Apply a batch of votes whose features are rows of `unit_features` (`(F, D)`, unit length). Votes of the same
    /// (node, scale) must be contiguous in `votes`; they are applied in order. Different queues are updated in
    /// parallel; rows are converted to f32 once per queue and rounded back to the storage precision once.
    ///
    /// ```
    /// use o2v_core::features::{FeatureQueues, Vote};
    /// let config = o2v_core::MapConfig { feature_dim: 2, num_scales: 2, queue_capacity: 3, ..Default::default() };
    /// let mut q = FeatureQueues::new(&config);
    /// let unit = [1.0, 0.0, 0.0, 1.0]; // two unit features
    /// let votes = [
    ///     Vote { node: 0, scale: 0, feature: 0, k: 1.0 },
    ///     Vote { node: 0, scale: 0, feature: 1, k: 2.0 }, // same queue, contiguous
    ///     Vote { node: 3, scale: 1, feature: 1, k: 1.0 },
    /// ];
    /// q.apply_votes(&votes, &unit, 7);
    /// assert_eq!(q.entries(0, 0).weights, vec![1.0, 2.0]);
    /// assert_eq!(q.entries(3, 1).last_seen, vec![7]);
    /// ```
    pub fn apply_votes(&mut self, votes: &[Vote], unit_features: &[f32], frame: u32) {
        // size the arena once for the blocks this batch opens (no repeated geometric growth and copies)
        let mut opening = 0usize;
        let mut start = 0;
        while start < votes.len() {
            let (node, scale) = (votes[start].node, votes[start].scale);
            let mut end = start + 1;
            while end < votes.len() && votes[end].node == node && votes[end].scale == scale {
                end += 1;
            }
            let i = node as usize * self.num_scales + scale as usize;
            let open = i < self.slots.len() && self.slots[i] != NO_BLOCK;
            if !open && votes[start..end].iter().any(|v| v.k > 0.0) {
                opening += 1;
            }
            start = end;
        }
        if opening > 0 {
            let blocks = self.lens.len() + opening;
            self.rows.grow(blocks * self.capacity * self.dim);
            self.weights.reserve(opening * self.capacity);
            self.last_seen.reserve(opening * self.capacity);
            self.lens.reserve(opening);
        }
        // group contiguous votes of one queue, allocate blocks
        let mut groups: Vec<(u32, usize, usize)> = Vec::new();
        let mut start = 0;
        while start < votes.len() {
            let (node, scale) = (votes[start].node, votes[start].scale);
            let mut end = start + 1;
            while end < votes.len() && votes[end].node == node && votes[end].scale == scale {
                end += 1;
            }
            if votes[start..end].iter().any(|v| v.k > 0.0) {
                let b = self.ensure_block(node, scale as usize);
                groups.push((b, start, end));
            }
            start = end;
        }
        groups.sort_unstable_by_key(|g| g.0);
        let ids: Vec<u32> = groups.iter().map(|g| g.0).collect();
        let ctx = BatchContext {
            dim: self.dim,
            capacity: self.capacity,
            merge_threshold: self.merge_threshold,
            votes,
            unit_features,
            frame,
        };
        let (q, d) = (self.capacity, self.dim);
        let weights = disjoint_chunks(&mut self.weights, q, &ids);
        let seen = disjoint_chunks(&mut self.last_seen, q, &ids);
        let lens = disjoint_chunks(&mut self.lens, 1, &ids);
        match &mut self.rows {
            FeatureRows::F16(v) => ctx.run(disjoint_chunks(v, q * d, &ids), weights, seen, lens, &groups),
            FeatureRows::F32(v) => ctx.run(disjoint_chunks(v, q * d, &ids), weights, seen, lens, &groups),
        }
    }

    /// The entries of the queue of (`node`, `scale`), empty if it was never observed.
    ///
    /// ```
    /// let config = o2v_core::MapConfig { feature_dim: 2, num_scales: 2, queue_capacity: 3, ..Default::default() };
    /// let q = o2v_core::features::FeatureQueues::new(&config);
    /// assert_eq!(q.entries(0, 0), Default::default()); // never observed
    /// ```
    pub fn entries(&self, node: u32, scale: usize) -> QueueEntries {
        let Some(b) = self.block_of(node, scale) else {
            return QueueEntries::default();
        };
        let (b, q, d) = (b as usize, self.capacity, self.dim);
        let len = self.lens[b] as usize;
        let mut features = vec![0.0; len * d];
        self.rows.load(b * q * d, &mut features);
        QueueEntries {
            features,
            weights: self.weights[b * q..b * q + len].to_vec(),
            last_seen: self.last_seen[b * q..b * q + len].to_vec(),
        }
    }

    /// Write the fused feature `normalise(sum_q K_q M_q)` of (`node`, `scale`) into `out` (length D) and return true,
    /// or write zeros and return false when the queue is empty (or its sum vanishes). `tmp` is scratch space.
    ///
    /// ```
    /// let config = o2v_core::MapConfig { feature_dim: 2, num_scales: 2, queue_capacity: 3, ..Default::default() };
    /// let mut q = o2v_core::features::FeatureQueues::new(&config);
    /// q.observe(0, 0, &[1.0, 0.0], 1.0, 0).unwrap();
    /// q.observe(0, 0, &[0.0, 1.0], 1.0, 0).unwrap();
    /// let (mut out, mut tmp) = (vec![0.0; 2], Vec::new());
    /// assert!(q.fused_into(0, 0, &mut out, &mut tmp));
    /// assert!((out[0] - 0.5f32.sqrt()).abs() < 1e-3 && (out[1] - 0.5f32.sqrt()).abs() < 1e-3);
    /// assert!(!q.fused_into(1, 0, &mut out, &mut tmp) && out == [0.0, 0.0]);
    /// ```
    pub fn fused_into(&self, node: u32, scale: usize, out: &mut [f32], tmp: &mut Vec<f32>) -> bool {
        out.fill(0.0);
        let Some(b) = self.block_of(node, scale) else {
            return false;
        };
        let (b, q, d) = (b as usize, self.capacity, self.dim);
        let len = self.lens[b] as usize;
        tmp.resize(d, 0.0);
        for e in 0..len {
            let k = self.weights[b * q + e];
            self.rows.load((b * q + e) * d, tmp);
            for (o, &x) in out.iter_mut().zip(tmp.iter()) {
                *o += k * x;
            }
        }
        normalize_in_place(out)
    }

    /// The fused feature of (`node`, `scale`) (unit length), or `None` if never observed.
    ///
    /// ```
    /// let config = o2v_core::MapConfig { feature_dim: 2, num_scales: 2, queue_capacity: 3, ..Default::default() };
    /// let mut q = o2v_core::features::FeatureQueues::new(&config);
    /// q.observe(0, 1, &[0.0, 3.0], 1.0, 0).unwrap();
    /// assert_eq!(q.fused(0, 1), Some(vec![0.0, 1.0]));
    /// assert_eq!(q.fused(0, 0), None);
    /// ```
    pub fn fused(&self, node: u32, scale: usize) -> Option<Vec<f32>> {
        let mut out = vec![0.0; self.dim];
        let mut tmp = Vec::new();
        self.fused_into(node, scale, &mut out, &mut tmp).then_some(out)
    }

    /// The strongest entry (largest `K`, ties: lowest index) of (`node`, `scale`): its unit direction and weight.
    ///
    /// ```
    /// let config = o2v_core::MapConfig { feature_dim: 2, num_scales: 2, queue_capacity: 3, ..Default::default() };
    /// let mut q = o2v_core::features::FeatureQueues::new(&config);
    /// q.observe(0, 0, &[1.0, 0.0], 1.0, 0).unwrap();
    /// q.observe(0, 0, &[0.0, 1.0], 5.0, 1).unwrap();
    /// assert_eq!(q.strongest(0, 0), Some((vec![0.0, 1.0], 5.0)));
    /// ```
    pub fn strongest(&self, node: u32, scale: usize) -> Option<(Vec<f32>, f32)> {
        let e = self.entries(node, scale);
        let mut best: Option<usize> = None;
        for (i, &w) in e.weights.iter().enumerate() {
            if best.is_none_or(|b| w > e.weights[b]) {
                best = Some(i);
            }
        }
        let i = best?;
        let mut f = e.features[i * self.dim..(i + 1) * self.dim].to_vec();
        normalize_in_place(&mut f).then_some((f, e.weights[i]))
    }

    /// Copy the queues of `parent` (every scale it has one) into each of `children`, so the children start from the
    /// parent's multi-view history after a split. The parent keeps its own copy.
    ///
    /// ```
    /// let config = o2v_core::MapConfig { feature_dim: 2, num_scales: 2, queue_capacity: 3, ..Default::default() };
    /// let mut q = o2v_core::features::FeatureQueues::new(&config);
    /// q.observe(0, 1, &[1.0, 0.0], 2.0, 0).unwrap();
    /// let children = [1, 2, 3, 4, 5, 6, 7, 8];
    /// q.inherit(0, &children);
    /// assert!(children.iter().all(|&c| q.entries(c, 1) == q.entries(0, 1)));
    /// assert_eq!(q.num_blocks(), 9);
    /// ```
    pub fn inherit(&mut self, parent: u32, children: &[u32; 8]) {
        let (q, d) = (self.capacity, self.dim);
        for s in 0..self.num_scales {
            let Some(src) = self.block_of(parent, s) else { continue };
            let src = src as usize;
            for &c in children {
                let dst = self.ensure_block(c, s) as usize;
                self.rows.copy_within(src * q * d..(src + 1) * q * d, dst * q * d);
                self.weights.copy_within(src * q..(src + 1) * q, dst * q);
                self.last_seen.copy_within(src * q..(src + 1) * q, dst * q);
                self.lens[dst] = self.lens[src];
            }
        }
    }
}

/// `f / |f|`, or `None` for a zero or non-finite vector.
///
/// ```
/// assert_eq!(o2v_core::features::normalized(&[3.0, 4.0]), Some(vec![0.6, 0.8]));
/// assert_eq!(o2v_core::features::normalized(&[0.0, 0.0]), None);
/// ```
pub fn normalized(f: &[f32]) -> Option<Vec<f32>> {
    let mut v = f.to_vec();
    normalize_in_place(&mut v).then_some(v)
}

/// Scale `v` to unit length; returns false (and zeroes `v`) when its norm is zero or not finite.
///
/// ```
/// let mut v = [0.0, 2.0];
/// assert!(o2v_core::features::normalize_in_place(&mut v) && v == [0.0, 1.0]);
/// let mut bad = [f32::INFINITY, 1.0];
/// assert!(!o2v_core::features::normalize_in_place(&mut bad) && bad == [0.0, 0.0]);
/// ```
pub fn normalize_in_place(v: &mut [f32]) -> bool {
    let n = dot(v, v).sqrt();
    if n.is_finite() && n > 0.0 {
        let inv = 1.0 / n;
        v.iter_mut().for_each(|x| *x *= inv);
        true
    } else {
        v.fill(0.0);
        false
    }
}

/// Dot product (8 independent accumulators, so it vectorises).
///
/// ```
/// let a: Vec<f32> = (0..10).map(|i| i as f32).collect();
/// assert_eq!(o2v_core::features::dot(&a, &a), 285.0);
/// ```
#[inline]
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let ca = a.chunks_exact(8);
    let cb = b.chunks_exact(8);
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for i in 0..8 {
            acc[i] += x[i] * y[i];
        }
    }
    let mut s: f32 = acc.iter().sum();
    for (x, y) in ra.iter().zip(rb) {
        s += x * y;
    }
    s
}

/// Split `data` into the chunks `[id * stride, (id + 1) * stride)` for strictly ascending `ids` (O(ids), safe).
fn disjoint_chunks<'a, T>(data: &'a mut [T], stride: usize, ids: &[u32]) -> Vec<&'a mut [T]> {
    let mut out = Vec::with_capacity(ids.len());
    let mut rest = data;
    let mut offset = 0;
    for &id in ids {
        let start = id as usize * stride;
        let tail = std::mem::take(&mut rest);
        let (_, tail) = tail.split_at_mut(start - offset);
        let (chunk, tail) = tail.split_at_mut(stride);
        out.push(chunk);
        rest = tail;
        offset = start + stride;
    }
    out
}

struct BatchContext<'v> {
    dim: usize,
    capacity: usize,
    merge_threshold: f32,
    votes: &'v [Vote],
    unit_features: &'v [f32],
    frame: u32,
}

impl BatchContext<'_> {
    fn run<E: Elem>(
        &self,
        rows: Vec<&mut [E]>,
        weights: Vec<&mut [f32]>,
        seen: Vec<&mut [u32]>,
        lens: Vec<&mut [u8]>,
        groups: &[(u32, usize, usize)],
    ) {
        let d = self.dim;
        rows.into_par_iter()
            .zip(weights)
            .zip(seen)
            .zip(lens)
            .zip(groups)
            .for_each_init(
                || vec![0f32; self.capacity * d],
                |scratch, ((((rows, w), seen), len), &(_, start, end))| {
                    let n0 = len[0] as usize;
                    E::load(&rows[..n0 * d], &mut scratch[..n0 * d]);
                    let mut n = n0;
                    let mut dirty = 0u64; // capacity <= 64 (MapConfig::validate)
                    for v in &self.votes[start..end] {
                        if v.k > 0.0 {
                            let f = &self.unit_features[v.feature as usize * d..(v.feature as usize + 1) * d];
                            let e = vote_into(scratch, w, seen, &mut n, f, v.k, self.frame, d, self.merge_threshold);
                            dirty |= 1 << e;
                        }
                    }
                    for e in (0..self.capacity).filter(|e| dirty >> e & 1 == 1) {
                        E::store(&scratch[e * d..(e + 1) * d], &mut rows[e * d..(e + 1) * d]);
                    }
                    len[0] = n as u8;
                },
            );
    }
}

/// Apply one vote to a queue held as f32 rows; returns the index of the entry that changed.
#[allow(clippy::too_many_arguments)]
fn vote_into(
    rows: &mut [f32],
    weights: &mut [f32],
    seen: &mut [u32],
    len: &mut usize,
    f: &[f32],
    k: f32,
    frame: u32,
    d: usize,
    merge_threshold: f32,
) -> usize {
    let q = weights.len();
    let mut best: Option<(usize, f32)> = None;
    for e in 0..*len {
        let m = &rows[e * d..(e + 1) * d];
        let nm = dot(m, m).sqrt();
        let c = if nm > 0.0 { dot(m, f) / nm } else { -1.0 };
        if best.is_none_or(|(_, bc)| c > bc) {
            best = Some((e, c));
        }
    }
    // a weight that overflowed f32 upstream (pixels x confidence) counts as the largest finite one, so no row or
    // weight ever becomes NaN or infinite
    let k = k.min(f32::MAX);
    if let Some((e, c)) = best {
        if c >= merge_threshold {
            let kk = weights[e];
            let mut total = kk + k;
            let (a, b) = if total.is_finite() {
                (kk / total, k / total)
            } else {
                // the sum overflows: mix with the exact shares and saturate the weight
                let exact = kk as f64 + k as f64;
                total = f32::MAX;
                ((kk as f64 / exact) as f32, (k as f64 / exact) as f32)
            };
            for (m, &x) in rows[e * d..(e + 1) * d].iter_mut().zip(f) {
                *m = a * *m + b * x;
            }
            weights[e] = total;
            seen[e] = frame;
            return e;
        }
    }
    let e = if *len < q {
        *len += 1;
        *len - 1
    } else {
        let mut low = 0;
        for i in 1..q {
            if weights[i] < weights[low] {
                low = i;
            }
        }
        low
    };
    rows[e * d..(e + 1) * d].copy_from_slice(f);
    weights[e] = k;
    seen[e] = frame;
    e
}
