//! The `QUEU` section of a saved map: the feature queues, each distinct row stored once.
//!
//! # Layout (format version 2, written by [`FeatureQueues::encode`])
//!
//! | field | content |
//! |---|---|
//! | precision | `u8`: 0 = f16 (bit patterns), 1 = f32 |
//! | rows | the distinct rows in use, `U x D` values, in the order of their first use below |
//! | slots | `node * S + scale -> block id` or [`NO_BLOCK`] (the in-memory slot table) |
//! | lengths | entries in use per block (`<= queue_capacity`), in block id order |
//! | entry rows | for each entry in use (block by block, entry by entry): its index into `rows` |
//! | weights | for each entry in use: `K_q` |
//! | last-seen frames | for each entry in use: the frame of its last merge |
//!
//! Only the entries in use are written (a block of `Q` rows holds `len <= Q` of them), and a row is written once
//! however many entries hold the same bits. Rows repeat a lot in a real map: the eight children of a split inherit
//! their parent's rows, and every leaf a mask covers in one frame opens the same unit feature (on 300 frames of the
//! 7-Scenes kitchen: 5,358 distinct rows for 57,758 entries in use, in 27,476 blocks of 4 rows). The decoder rebuilds
//! the arena bit for bit (unused rows, weights and frames are zero, as in a live map) and accepts only the canonical
//! encoding (rows distinct, each used, in first-use order), so decoding and re-encoding give the same bytes; and
//! only blocks a live map can hold (each belongs to a slot and holds at least one entry), so the arena it rebuilds
//! (`Q x D` rows a block) is never larger than that of the map it was written from.
//!
//! Version 1 (before) wrote the whole arena: `blocks x Q x D` rows, then the slots, the lengths, `blocks x Q`
//! weights and last-seen frames. [`FeatureQueues::decode`] still reads it.

use super::{FeatureQueues, FeatureRows, MAX_ROW_NORM, NO_BLOCK, QueueParts, dot};
use crate::codec::{Decoder, Encoder};
use crate::config::MapConfig;
use crate::error::{O2vError, Result};
use half::f16;
use std::collections::HashMap;
use std::hash::{DefaultHasher, Hash, Hasher};

/// A stored value compared by its bit pattern (so `-0.0` and `0.0` are different rows, as on disk).
trait RowBits: Copy {
    fn bits(self) -> u32;
}

impl RowBits for f16 {
    fn bits(self) -> u32 {
        self.to_bits() as u32
    }
}

impl RowBits for f32 {
    fn bits(self) -> u32 {
        self.to_bits()
    }
}

fn row_hash<T: RowBits>(row: &[T]) -> u64 {
    let mut h = DefaultHasher::new();
    for &x in row {
        x.bits().hash(&mut h);
    }
    h.finish()
}

fn same_bits<T: RowBits>(a: &[T], b: &[T]) -> bool {
    a.iter().zip(b).all(|(&x, &y)| x.bits() == y.bits())
}

/// Distinct rows by bit pattern: `add` returns the index of `row`, appending it when it is new.
struct RowTable<'a, T> {
    dim: usize,
    rows: Vec<&'a [T]>,
    by_hash: HashMap<u64, Vec<u32>>,
}

impl<'a, T: RowBits> RowTable<'a, T> {
    fn new(dim: usize) -> Self {
        RowTable {
            dim,
            rows: Vec::new(),
            by_hash: HashMap::new(),
        }
    }

    /// `(index, new)`: the table index of `row`, and whether it was added now.
    fn add(&mut self, row: &'a [T]) -> (u32, bool) {
        debug_assert_eq!(row.len(), self.dim);
        let ids = self.by_hash.entry(row_hash(row)).or_default();
        if let Some(&i) = ids.iter().find(|&&i| same_bits(self.rows[i as usize], row)) {
            return (i, false);
        }
        let i = self.rows.len() as u32;
        ids.push(i);
        self.rows.push(row);
        (i, true)
    }

    fn values(&self) -> Vec<T> {
        self.rows.iter().flat_map(|r| r.iter().copied()).collect()
    }
}

/// The distinct rows of the arena `values` at `entries` (arena entry indices), and each entry's index into them.
fn distinct_rows<T: RowBits>(values: &[T], dim: usize, entries: &[usize]) -> (Vec<T>, Vec<u32>) {
    let mut table = RowTable::new(dim);
    let index = entries
        .iter()
        .map(|&i| table.add(&values[i * dim..(i + 1) * dim]).0)
        .collect();
    (table.values(), index)
}

/// Check that `index` is the canonical reference sequence into `rows` (`U x dim` values): the rows are distinct,
/// each is used, and they appear in the order of their first use.
fn check_canonical<T: RowBits>(d: &Decoder, rows: &[T], dim: usize, index: &[u32]) -> Result<()> {
    if rows.len() % dim != 0 {
        return Err(d.error("rows", format!("{} values are not whole rows of {dim}", rows.len())));
    }
    let stored = rows.len() / dim;
    let mut next = 0u64;
    for (e, &r) in index.iter().enumerate() {
        if r as usize >= stored {
            return Err(d.error(
                "entry rows",
                format!("entry {e} refers to row {r} of {stored} stored rows"),
            ));
        }
        if r as u64 > next {
            return Err(d.error(
                "entry rows",
                format!(
                    "entry {e} refers to row {r} before row {next} was used (rows are stored in the order of first use)"
                ),
            ));
        }
        if r as u64 == next {
            next += 1;
        }
    }
    if next != stored as u64 {
        return Err(d.error("rows", format!("{stored} rows stored but only {next} are used")));
    }
    let mut table = RowTable::new(dim);
    for (i, row) in rows.chunks_exact(dim).enumerate() {
        let (j, new) = table.add(row);
        if !new {
            return Err(d.error(
                "rows",
                format!("row {i} repeats row {j} (each distinct row is stored once)"),
            ));
        }
    }
    Ok(())
}

/// The arena of `blocks x capacity` rows of `dim` values with entry `entries[e]` set to row `index[e]` of `rows`.
fn scatter<T: RowBits + Default>(rows: &[T], dim: usize, len: usize, entries: &[usize], index: &[u32]) -> Vec<T> {
    let mut arena = vec![T::default(); len];
    for (&at, &r) in entries.iter().zip(index) {
        let r = r as usize;
        arena[at * dim..(at + 1) * dim].copy_from_slice(&rows[r * dim..(r + 1) * dim]);
    }
    arena
}

/// Arena entry indices `b * capacity + i` of the entries in use (`i < lens[b]`), block by block.
fn entries_in_use(lens: &[u8], capacity: usize) -> Vec<usize> {
    lens.iter()
        .enumerate()
        .flat_map(|(b, &l)| (0..l as usize).map(move |i| b * capacity + i))
        .collect()
}

impl FeatureQueues {
    /// Write the `QUEU` section (format version 2, [layout](self)): the distinct rows in use, the slot table, the
    /// block lengths, and per entry in use its row index, weight and last-seen frame. A save -> load round trip is
    /// bit for bit.
    ///
    /// ```
    /// use o2v_core::{MapConfig, codec::{Decoder, Encoder}, features::FeatureQueues};
    /// let config = MapConfig { feature_dim: 2, ..Default::default() };
    /// let mut q = FeatureQueues::new(&config);
    /// q.observe(0, 1, &[3.0, 4.0], 2.0, 7).unwrap();
    /// q.observe(1, 1, &[3.0, 4.0], 2.0, 7).unwrap(); // the same row: stored once
    /// let mut e = Encoder::default();
    /// q.encode(&mut e);
    /// let back = FeatureQueues::decode(&mut Decoder::new(&e.buf), &config, 2, 2).unwrap();
    /// assert_eq!(back.to_parts(), q.to_parts());
    /// ```
    pub fn encode(&self, e: &mut Encoder) {
        e.tag(b"QUEU");
        let entries = entries_in_use(&self.lens, self.capacity);
        match &self.rows {
            FeatureRows::F16(v) => {
                let (rows, index) = distinct_rows(&v[..self.rows_in_use()], self.dim, &entries);
                e.u8(0);
                e.f16s(&rows);
                self.encode_tables(e, &entries, &index);
            }
            FeatureRows::F32(v) => {
                let (rows, index) = distinct_rows(&v[..self.rows_in_use()], self.dim, &entries);
                e.u8(1);
                e.f32s(&rows);
                self.encode_tables(e, &entries, &index);
            }
        }
    }

    fn encode_tables(&self, e: &mut Encoder, entries: &[usize], index: &[u32]) {
        e.u32s(&self.slots);
        e.u32s(&self.lens.iter().map(|&l| l as u32).collect::<Vec<u32>>());
        e.u32s(index);
        e.f32s(&entries.iter().map(|&i| self.weights[i]).collect::<Vec<f32>>());
        e.u32s(&entries.iter().map(|&i| self.last_seen[i]).collect::<Vec<u32>>());
    }

    /// Read the `QUEU` section of a map file of format `version` (1 or 2, see the [layouts](self)) for a map of
    /// settings `config` with `num_nodes` nodes. Checks the sizes against `config` and each other, that every slot
    /// names a node of the octree, and every value: rows finite, a row in use of norm at most [`MAX_ROW_NORM`],
    /// weights finite and `>= 0`; in version 2 also that the encoding is canonical (rows distinct, each used, in
    /// first-use order).
    ///
    /// ```
    /// use o2v_core::{MapConfig, codec::{Decoder, Encoder}, features::FeatureQueues};
    /// let config = MapConfig { feature_dim: 2, feature_precision: o2v_core::FeaturePrecision::F32, ..Default::default() };
    /// let mut e = Encoder::default();
    /// e.tag(b"QUEU");
    /// e.u8(1); // f32 rows
    /// e.f32s(&[1.0, 0.0]); // one distinct row
    /// e.u32s(&[0, u32::MAX, u32::MAX]); // node 0, scale 0 -> block 0
    /// e.u32s(&[1]); // block 0 holds one entry
    /// e.u32s(&[0]); // which is row 0
    /// e.f32s(&[f32::NAN]);
    /// e.u32s(&[0]);
    /// let err = FeatureQueues::decode(&mut Decoder::new(&e.buf), &config, 1, 2).unwrap_err().to_string();
    /// assert!(err.contains("section QUEU, weights: weights[0] = NaN"), "{err}");
    /// ```
    pub fn decode(d: &mut Decoder, config: &MapConfig, num_nodes: usize, version: u32) -> Result<Self> {
        d.tag(b"QUEU")?;
        let parts = if version == 1 { read_v1(d)? } else { read_v2(d, config)? };
        let limit = num_nodes.saturating_mul(config.num_scales);
        if let Some(i) = parts
            .slots
            .iter()
            .enumerate()
            .position(|(i, &b)| b != NO_BLOCK && i >= limit)
        {
            return Err(d.error(
                "slots",
                format!(
                    "slot {i} (node {}) has a queue but the octree holds {num_nodes} nodes",
                    i / config.num_scales.max(1)
                ),
            ));
        }
        let q = FeatureQueues::from_parts(config, parts).map_err(|e| match e {
            O2vError::Format(m) => d.error("queues", m),
            other => other,
        })?;
        let (cap, dim) = (q.capacity, q.dim);
        let mut row = vec![0f32; dim];
        for (b, &len) in q.lens.iter().enumerate() {
            for e in 0..len as usize {
                q.rows.load((b * cap + e) * dim, &mut row);
                // f32 is enough: the values are finite, and a square that overflows is refused as it should be
                let norm = dot(&row, &row).sqrt() as f64;
                if norm > MAX_ROW_NORM {
                    return Err(d.error(
                        "rows",
                        format!("entry {e} of block {b} has norm {norm} (expected <= {MAX_ROW_NORM})"),
                    ));
                }
            }
        }
        Ok(q)
    }
}

fn read_lengths(d: &mut Decoder) -> Result<Vec<u8>> {
    let lens32 = d.u32s("lengths")?;
    if let Some(i) = lens32.iter().position(|&l| l > u8::MAX as u32) {
        return Err(d.error("lengths", format!("block {i} holds {} entries", lens32[i])));
    }
    Ok(lens32.into_iter().map(|l| l as u8).collect())
}

fn read_weights(d: &mut Decoder) -> Result<Vec<f32>> {
    d.f32s_where("weights", "finite and >= 0", |w| w.is_finite() && w >= 0.0)
}

/// The precision code and the rows that follow it (both versions: the arena in 1, the distinct rows in 2).
fn read_rows(d: &mut Decoder) -> Result<FeatureRows> {
    match d.u8("precision")? {
        0 => Ok(FeatureRows::F16(d.finite_f16s("rows")?)),
        1 => Ok(FeatureRows::F32(d.finite_f32s("rows")?)),
        p => Err(d.error("precision", format!("unknown code {p} (expected 0 or 1)"))),
    }
}

/// Version 1: the whole arena as it was in memory.
fn read_v1(d: &mut Decoder) -> Result<QueueParts> {
    let rows = read_rows(d)?;
    let slots = d.u32s("slots")?;
    let lens = read_lengths(d)?;
    let weights = read_weights(d)?;
    let last_seen = d.u32s("last-seen frames")?;
    Ok(QueueParts {
        slots,
        rows,
        weights,
        last_seen,
        lens,
    })
}

/// Version 2: distinct rows and the entries in use; the arena is rebuilt with zeros past each block's entries.
fn read_v2(d: &mut Decoder, config: &MapConfig) -> Result<QueueParts> {
    let table = read_rows(d)?;
    let slots = d.u32s("slots")?;
    let lens = read_lengths(d)?;
    let (capacity, dim) = (config.queue_capacity, config.feature_dim);
    if let Some(b) = lens.iter().position(|&l| l as usize > capacity) {
        return Err(d.error(
            "lengths",
            format!("block {b} holds {} entries (queue_capacity is {capacity})", lens[b]),
        ));
    }
    if let Some(b) = lens.iter().position(|&l| l == 0) {
        return Err(d.error(
            "lengths",
            format!("block {b} holds no entry (a block is opened by its first observation)"),
        ));
    }
    let mut referenced = vec![false; lens.len()];
    for &b in slots.iter().filter(|&&b| b != NO_BLOCK) {
        if let Some(r) = referenced.get_mut(b as usize) {
            *r = true;
        }
    }
    if let Some(b) = referenced.iter().position(|&r| !r) {
        return Err(d.error("slots", format!("block {b} belongs to no (node, scale) slot")));
    }
    let entries = entries_in_use(&lens, capacity);
    let index = d.u32s("entry rows")?;
    let entry_weights = read_weights(d)?;
    let entry_frames = d.u32s("last-seen frames")?;
    for (what, n) in [
        ("entry rows", index.len()),
        ("weights", entry_weights.len()),
        ("last-seen frames", entry_frames.len()),
    ] {
        if n != entries.len() {
            return Err(d.error(
                what,
                format!(
                    "{n} values for the {} entries in use the lengths announce",
                    entries.len()
                ),
            ));
        }
    }
    let arena_entries = lens
        .len()
        .checked_mul(capacity)
        .filter(|n| n.checked_mul(dim).is_some())
        .ok_or_else(|| d.error("lengths", format!("{} blocks do not fit in memory", lens.len())))?;
    let rows = match &table {
        FeatureRows::F16(t) => {
            check_canonical(d, t, dim, &index)?;
            FeatureRows::F16(scatter(t, dim, arena_entries * dim, &entries, &index))
        }
        FeatureRows::F32(t) => {
            check_canonical(d, t, dim, &index)?;
            FeatureRows::F32(scatter(t, dim, arena_entries * dim, &entries, &index))
        }
    };
    let mut weights = vec![0f32; arena_entries];
    let mut last_seen = vec![0u32; arena_entries];
    for ((&at, &w), &f) in entries.iter().zip(&entry_weights).zip(&entry_frames) {
        weights[at] = w;
        last_seen[at] = f;
    }
    Ok(QueueParts {
        slots,
        rows,
        weights,
        last_seen,
        lens,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn distinct_rows_keep_first_use_order_and_bits() {
        let values = [1.0f32, 0.0, 0.0, 1.0, 1.0, 0.0, -0.0, 1.0, 0.0, 1.0];
        let (rows, index) = distinct_rows(&values, 2, &[0, 1, 2, 3, 4]);
        assert_eq!(index, vec![0, 1, 0, 2, 1]);
        assert_eq!(rows, vec![1.0, 0.0, 0.0, 1.0, -0.0, 1.0]);
        assert!(rows[4].is_sign_negative());
        let mut t = RowTable::new(2);
        t.add(&values[0..2]);
        t.add(&values[4..6]);
        assert_eq!(t.rows.len(), 1);
    }

    fn v2_section(slots: &[u32], lens: &[u32], entries: usize) -> Vec<u8> {
        let mut e = Encoder::default();
        e.tag(b"QUEU");
        e.u8(1);
        e.f32s(&[1.0, 0.0]);
        e.u32s(slots);
        e.u32s(lens);
        e.u32s(&vec![0; entries]);
        e.f32s(&vec![1.0; entries]);
        e.u32s(&vec![0; entries]);
        e.buf
    }

    #[test]
    fn only_blocks_a_live_map_holds_are_accepted() {
        let config = MapConfig {
            feature_dim: 2,
            num_scales: 1,
            feature_precision: crate::config::FeaturePrecision::F32,
            ..Default::default()
        };
        let decode = |bytes: Vec<u8>| FeatureQueues::decode(&mut Decoder::new(&bytes), &config, 2, 2).map(|_| ());
        assert!(decode(v2_section(&[0, 1], &[1, 1], 2)).is_ok());
        let empty = decode(v2_section(&[0, 1], &[1, 0], 1)).unwrap_err().to_string();
        assert!(empty.contains("lengths: block 1 holds no entry"), "{empty}");
        let orphan = decode(v2_section(&[0, NO_BLOCK], &[1, 1], 2)).unwrap_err().to_string();
        assert!(
            orphan.contains("slots: block 1 belongs to no (node, scale) slot"),
            "{orphan}"
        );
        let short = decode(v2_section(&[0, 1], &[1, 2], 2)).unwrap_err().to_string();
        assert!(short.contains("2 values for the 3 entries in use"), "{short}");
    }

    #[test]
    fn check_canonical_refuses_other_encodings() {
        let d = Decoder::new(&[]);
        let rows = [1.0f32, 0.0, 0.0, 1.0];
        assert!(check_canonical(&d, &rows, 2, &[0, 1, 0]).is_ok());
        let out_of_order = check_canonical(&d, &rows, 2, &[1, 0]).unwrap_err().to_string();
        assert!(
            out_of_order.contains("entry 0 refers to row 1 before row 0"),
            "{out_of_order}"
        );
        let unused = check_canonical(&d, &rows, 2, &[0, 0]).unwrap_err().to_string();
        assert!(unused.contains("2 rows stored but only 1 are used"), "{unused}");
        let repeated = check_canonical(&d, &[1.0f32, 0.0, 1.0, 0.0], 2, &[0, 1])
            .unwrap_err()
            .to_string();
        assert!(repeated.contains("row 1 repeats row 0"), "{repeated}");
        let ragged = check_canonical(&d, &[1.0f32, 0.0, 1.0], 2, &[0])
            .unwrap_err()
            .to_string();
        assert!(ragged.contains("not whole rows"), "{ragged}");
        let empty = check_canonical(&d, &[] as &[f32], 2, &[0]).unwrap_err().to_string();
        assert!(empty.contains("entry 0 refers to row 0 of 0 stored rows"), "{empty}");
    }
}
