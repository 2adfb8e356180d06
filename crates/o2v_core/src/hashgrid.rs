//! Multi-resolution spatial hash grid lookups (Instant-NGP style) for the field's fine color features.
//!
//! For every point and level, the 8 corners of the grid cell holding the point are hashed into that level's
//! block of a feature table (`row = level * table_size + (x p0 + y p1 + z p2) mod table_size`, integer cell
//! coordinates, wrapping 64-bit arithmetic), with trilinear weights. (Instant-NGP combines the products with
//! xor; on surface-like point sets that collides about twice as often as a random hash would, the sum does
//! not.) The distinct rows a batch touches are
//! collected in ascending order and the corners renumbered into them, so an optimiser can step only those
//! rows. [`scatter_weighted_rows`] is the matching backward: per-row sums of weight x output gradient.
//!
//! Plain reference: `o2vmap.field.hashgrid.ColorHashGrid.corners` (torch) and `tests/test_field_hashgrid.py`.

use crate::error::{O2vError, Result};
use glam::Vec3;
use rayon::prelude::*;

/// Per-axis multipliers of the spatial hash (Instant-NGP's primes).
///
/// ```
/// use o2v_core::hashgrid::{HASH_PRIMES, hash_grid_corners};
/// // the origin cell's corner 0 hashes to row 0 of level 0; corner 1 (offset z + 1) to HASH_PRIMES[2] mod the size
/// let c = hash_grid_corners(&[glam::Vec3::splat(0.5)], &[1.0], 1 << 20).unwrap();
/// assert_eq!(c.rows[c.local[0] as usize], 0);
/// assert_eq!(c.rows[c.local[1] as usize] as i64, HASH_PRIMES[2] % (1 << 20));
/// ```
pub const HASH_PRIMES: [i64; 3] = [1, 2_654_435_761, 805_459_861];

/// Corners of a batch of points on every level of a hash grid.
///
/// ```
/// let c = o2v_core::hashgrid::hash_grid_corners(&[glam::Vec3::splat(0.5); 2], &[1.0], 64).unwrap();
/// assert_eq!(c.local.len(), 2 * 8);
/// assert!(c.rows.windows(2).all(|w| w[0] < w[1])); // distinct, ascending
/// assert!(c.weights.iter().all(|&w| w == 0.125));
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct HashGridCorners {
    /// The distinct table rows touched, ascending.
    pub rows: Vec<u32>,
    /// `(P, levels, 8)` row-major: each corner's index into [`HashGridCorners::rows`].
    pub local: Vec<u32>,
    /// `(P, levels, 8)` row-major trilinear weights (each point's 8 weights of a level sum to 1).
    pub weights: Vec<f32>,
}

/// Hash the cell corners of `points` on every level (cell edges `cell_sizes`, `table_size` rows per level).
///
/// Corner `c` of a cell is offset by `(c >> 2 & 1, c >> 1 & 1, c & 1)` cells; its weight is the product over
/// the axes of `frac` (offset 1) or `1 - frac` (offset 0), with `frac = p / cell - floor(p / cell)` computed
/// in f64.
///
/// # Errors
/// [`O2vError::InvalidArgument`] when `table_size` is not a power of two, `levels * table_size` overflows 32
/// bits, a cell size is not finite and positive, or a point is not finite.
///
/// # Example
/// ```
/// use glam::Vec3;
/// let c = o2v_core::hashgrid::hash_grid_corners(&[Vec3::new(0.25, 0.5, 0.75)], &[1.0, 0.5], 1024).unwrap();
/// assert_eq!(c.local.len(), 16);
/// assert!((c.weights[..8].iter().sum::<f32>() - 1.0).abs() < 1e-6);
/// assert!(c.rows.iter().all(|&r| r < 2048));
/// ```
pub fn hash_grid_corners(points: &[Vec3], cell_sizes: &[f64], table_size: u32) -> Result<HashGridCorners> {
    if table_size == 0 || !table_size.is_power_of_two() {
        return Err(O2vError::invalid(
            "table_size",
            format!("expected a power of two, got {table_size}"),
        ));
    }
    let levels = cell_sizes.len();
    let total = (levels as u64) * u64::from(table_size);
    if total > u64::from(u32::MAX) {
        return Err(O2vError::invalid(
            "table_size",
            format!("{levels} levels x {table_size} rows do not fit 32-bit row ids"),
        ));
    }
    if let Some(c) = cell_sizes.iter().find(|c| !(c.is_finite() && **c > 0.0)) {
        return Err(O2vError::invalid(
            "cell_sizes",
            format!("expected finite positive cell edges, got {c}"),
        ));
    }
    if let Some(i) = points.iter().position(|p| !p.is_finite()) {
        return Err(O2vError::invalid(
            "points",
            format!("expected finite values, point {i} is {:?}", points[i].to_array()),
        ));
    }
    let per_point = levels * 8;
    if per_point == 0 || points.is_empty() {
        return Ok(HashGridCorners {
            rows: Vec::new(),
            local: Vec::new(),
            weights: Vec::new(),
        });
    }
    let mut local = vec![0u32; points.len() * per_point];
    let mut weights = vec![0f32; points.len() * per_point];
    // each point's corners, in parallel pieces of HASH_CHUNK points (global row ids for now)
    local
        .par_chunks_mut(HASH_CHUNK * per_point)
        .zip(weights.par_chunks_mut(HASH_CHUNK * per_point))
        .zip(points.par_chunks(HASH_CHUNK))
        .for_each(|((rows_out, weights_out), pts)| {
            for (i, p) in pts.iter().enumerate() {
                for (level, &cell) in cell_sizes.iter().enumerate() {
                    let k = (i * levels + level) * 8;
                    hash_cell(
                        *p,
                        cell,
                        level,
                        table_size,
                        &mut rows_out[k..k + 8],
                        &mut weights_out[k..k + 8],
                    );
                }
            }
        });
    // the touched rows as a bitmap, numbered in ascending order (so the optimiser walks the table forwards)
    let mut bits = vec![0u64; (total as usize).div_ceil(64)];
    for &r in &local {
        bits[r as usize / 64] |= 1u64 << (r % 64);
    }
    let mut rank = Vec::with_capacity(bits.len());
    let mut count = 0u32;
    for word in &bits {
        rank.push(count);
        count += word.count_ones();
    }
    let mut rows = Vec::with_capacity(count as usize);
    for (i, &word) in bits.iter().enumerate() {
        let mut w = word;
        while w != 0 {
            rows.push(i as u32 * 64 + w.trailing_zeros());
            w &= w - 1;
        }
    }
    local.par_chunks_mut(HASH_CHUNK * per_point).for_each(|chunk| {
        for r in chunk {
            let (word, bit) = (*r as usize / 64, *r % 64);
            *r = rank[word] + (bits[word] & ((1u64 << bit) - 1)).count_ones();
        }
    });
    Ok(HashGridCorners { rows, local, weights })
}

/// Points per parallel piece of [`hash_grid_corners`].
const HASH_CHUNK: usize = 2048;

/// The 8 corner rows (global: `level * table_size + hash`) and trilinear weights of the level-`level` cell
/// (edge `cell`) holding `p`.
fn hash_cell(p: Vec3, cell: f64, level: usize, table_size: u32, rows: &mut [u32], weights: &mut [f32]) {
    let pa = [f64::from(p.x), f64::from(p.y), f64::from(p.z)];
    let mut base = [0i64; 3];
    let mut frac = [0f32; 3];
    for a in 0..3 {
        let x = pa[a] / cell;
        let f = x.floor();
        base[a] = f as i64;
        frac[a] = (x - f) as f32;
    }
    let mask = i64::from(table_size) - 1;
    let block = level as i64 * i64::from(table_size);
    for c in 0..8u32 {
        let off = [(c >> 2) & 1, (c >> 1) & 1, c & 1];
        let mut h = 0i64;
        let mut w = 1.0f32;
        for a in 0..3 {
            h = h.wrapping_add((base[a] + i64::from(off[a])).wrapping_mul(HASH_PRIMES[a]));
            w *= if off[a] == 1 { frac[a] } else { 1.0 - frac[a] };
        }
        rows[c as usize] = ((h & mask) + block) as u32;
        weights[c as usize] = w;
    }
}

/// Backward of the weighted corner sums: `out[local[i]] += weights[i] * grad[i / 8]` over every corner `i`.
///
/// `local` and `weights` are `(P, levels, 8)`, `grad` is `(P, levels, features)` (the gradient of each
/// point's per-level feature), all row-major; the result is `(num_rows, features)`.
///
/// # Errors
/// [`O2vError::InvalidArgument`] when the lengths disagree or a `local` id is `>= num_rows`.
///
/// # Example
/// ```
/// let g = o2v_core::hashgrid::scatter_weighted_rows(&[0, 1, 0, 1, 0, 1, 0, 1], &[0.5; 8], &[2.0], 2, 1).unwrap();
/// assert_eq!(g, vec![4.0, 4.0]);
/// ```
pub fn scatter_weighted_rows(
    local: &[u32],
    weights: &[f32],
    grad: &[f32],
    num_rows: usize,
    features: usize,
) -> Result<Vec<f32>> {
    if local.len() != weights.len() || local.len() % 8 != 0 {
        return Err(O2vError::invalid(
            "local, weights",
            format!(
                "expected equal (P, levels, 8) shapes, got {} and {} values",
                local.len(),
                weights.len()
            ),
        ));
    }
    if features == 0 || grad.len() * 8 != local.len() * features {
        return Err(O2vError::invalid(
            "grad",
            format!(
                "expected (P, levels, features) = {} values for {} corners and {features} features, got {}",
                local.len() / 8 * features,
                local.len(),
                grad.len()
            ),
        ));
    }
    if let Some(&bad) = local.iter().find(|&&r| r as usize >= num_rows) {
        return Err(O2vError::invalid(
            "local",
            format!("row {bad} is out of range for {num_rows} rows"),
        ));
    }
    let cells = grad.len() / features;
    let pieces = rayon::current_num_threads().max(1);
    let mut out = vec![0f32; num_rows * features];
    if pieces == 1 || cells * 8 * features < PARALLEL_SCATTER_WORK || num_rows < 2 {
        scatter_cells(&mut out, 0, local, weights, grad, features);
        return Ok(out);
    }
    // parallel: each piece owns a block of output rows and adds the corners landing in it, in corner order, so
    // every row sums its terms in the sequential order (the result does not depend on the thread count); each
    // piece reads all the ids, and no private buffers need adding up
    let rows_per = num_rows.div_ceil(pieces);
    out.par_chunks_mut(rows_per * features)
        .enumerate()
        .for_each(|(i, dst)| {
            scatter_cells(dst, i * rows_per, local, weights, grad, features);
        });
    Ok(out)
}

/// Multiply-adds (corners x features) at or above which [`scatter_weighted_rows`] runs in parallel pieces.
const PARALLEL_SCATTER_WORK: usize = 1 << 20;

/// The scatter of [`scatter_weighted_rows`] into `out`, which holds the rows `first..first + out.len() /
/// features` (corners landing elsewhere are skipped), in corner order.
fn scatter_cells(out: &mut [f32], first: usize, local: &[u32], weights: &[f32], grad: &[f32], features: usize) {
    let end = first + out.len() / features;
    for (cell, g) in grad.chunks_exact(features).enumerate() {
        let base = cell * 8;
        for k in base..base + 8 {
            let row = local[k] as usize;
            if row < first || row >= end {
                continue;
            }
            let w = weights[k];
            let dst = &mut out[(row - first) * features..][..features];
            for (d, gv) in dst.iter_mut().zip(g) {
                *d += w * gv;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Plain per-corner recomputation of one corner's row (the documented formula).
    fn row_of(p: Vec3, cell: f64, level: usize, table_size: u32, corner: u32) -> u32 {
        let off = [(corner >> 2) & 1, (corner >> 1) & 1, corner & 1];
        let pa = [p.x as f64, p.y as f64, p.z as f64];
        let mut h = 0i64;
        for a in 0..3 {
            let c = (pa[a] / cell).floor() as i64 + off[a] as i64;
            h = h.wrapping_add(c.wrapping_mul(HASH_PRIMES[a]));
        }
        (h & (table_size as i64 - 1)) as u32 + level as u32 * table_size
    }

    #[test]
    fn corners_follow_the_formula_and_rows_are_distinct() {
        let pts = [
            Vec3::new(-1.23, 0.5, 2.01),
            Vec3::new(0.011, -0.02, 0.03),
            Vec3::new(-1.22, 0.5, 2.0),
        ];
        let cells = [0.08, 0.04, 0.02];
        let c = hash_grid_corners(&pts, &cells, 256).unwrap();
        assert_eq!(c.local.len(), pts.len() * cells.len() * 8);
        assert!(
            c.rows.windows(2).all(|w| w[0] < w[1]),
            "rows are distinct and ascending"
        );
        for (pi, p) in pts.iter().enumerate() {
            for (l, &cell) in cells.iter().enumerate() {
                let ws = &c.weights[(pi * 3 + l) * 8..][..8];
                assert!((ws.iter().sum::<f32>() - 1.0).abs() < 1e-5);
                for k in 0..8u32 {
                    let i = (pi * 3 + l) * 8 + k as usize;
                    assert_eq!(c.rows[c.local[i] as usize], row_of(*p, cell, l, 256, k));
                }
            }
        }
    }

    #[test]
    fn parallel_pieces_number_the_same_rows_as_the_formula() {
        // more points than one piece, on 1 and 3 threads: every corner maps back to its formula row and the
        // distinct rows are exactly the formula's, ascending
        let pts: Vec<Vec3> = (0..3 * HASH_CHUNK + 17)
            .map(|i| {
                let f = i as f32;
                Vec3::new((f * 0.0137).sin() * 2.0, (f * 0.0071).cos(), f * 1e-4 - 0.3)
            })
            .collect();
        let cells = [0.04, 0.02];
        let mut want: Vec<u32> = Vec::new();
        for p in &pts {
            for (l, &cell) in cells.iter().enumerate() {
                want.extend((0..8).map(|k| row_of(*p, cell, l, 4096, k)));
            }
        }
        let mut distinct = want.clone();
        distinct.sort_unstable();
        distinct.dedup();
        for threads in [1, 3] {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            let c = pool.install(|| hash_grid_corners(&pts, &cells, 4096).unwrap());
            assert_eq!(c.rows, distinct, "{threads} threads");
            let got: Vec<u32> = c.local.iter().map(|&i| c.rows[i as usize]).collect();
            assert_eq!(got, want, "{threads} threads");
        }
    }

    #[test]
    fn weights_interpolate_positions() {
        // trilinear weights reproduce the point's position from its cell's corners
        let p = Vec3::new(0.37, -0.81, 1.13);
        let cell = 0.25f64;
        let c = hash_grid_corners(&[p], &[cell], 64).unwrap();
        let base = [
            (0.37f64 / cell).floor(),
            (-0.81f64 / cell).floor(),
            (1.13f64 / cell).floor(),
        ];
        let mut rec = [0f64; 3];
        for k in 0..8u32 {
            let off = [(k >> 2) & 1, (k >> 1) & 1, k & 1];
            for a in 0..3 {
                rec[a] += c.weights[k as usize] as f64 * (base[a] + off[a] as f64) * cell;
            }
        }
        for (r, want) in rec.iter().zip([0.37, -0.81, 1.13]) {
            assert!((r - want).abs() < 1e-5, "{r} vs {want}");
        }
    }

    #[test]
    fn parallel_scatter_equals_a_plain_f64_sum() {
        // above the parallel threshold, on 1 and on 3 threads: the sequential sums exactly, and the formula summed in f64
        let (cells, features, num_rows) = (9000usize, 16usize, 700usize);
        let local: Vec<u32> = (0..cells * 8).map(|i| ((i * 7919 + i / 8) % num_rows) as u32).collect();
        let weights: Vec<f32> = (0..cells * 8).map(|i| ((i * 31) % 17) as f32 / 17.0).collect();
        let grad: Vec<f32> = (0..cells * features).map(|i| ((i * 13) % 11) as f32 - 5.0).collect();
        assert!(cells * 8 * features >= PARALLEL_SCATTER_WORK, "the parallel path");
        let mut want = vec![0f64; num_rows * features];
        for i in 0..cells * 8 {
            for f in 0..features {
                want[local[i] as usize * features + f] += weights[i] as f64 * grad[i / 8 * features + f] as f64;
            }
        }
        let mut sequential = vec![0f32; num_rows * features];
        scatter_cells(&mut sequential, 0, &local, &weights, &grad, features);
        for threads in [1, 3] {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            let got = pool.install(|| scatter_weighted_rows(&local, &weights, &grad, num_rows, features).unwrap());
            assert_eq!(got, sequential, "{threads} threads: the same sums in the same order");
            for (g, w) in got.iter().zip(&want) {
                assert!(
                    (*g as f64 - w).abs() <= 1e-3 * (1.0 + w.abs()),
                    "{threads} threads: {g} vs {w}"
                );
            }
        }
    }

    #[test]
    fn no_points_or_no_levels_give_no_corners() {
        for c in [
            hash_grid_corners(&[], &[0.04], 64).unwrap(),
            hash_grid_corners(&[Vec3::ONE], &[], 64).unwrap(),
        ] {
            assert!(c.rows.is_empty() && c.local.is_empty() && c.weights.is_empty());
        }
    }

    #[test]
    fn bad_arguments_are_named() {
        let p = [Vec3::ZERO];
        let e = hash_grid_corners(&p, &[0.1], 100).unwrap_err().to_string();
        assert!(e.contains("table_size"), "{e}");
        let e = hash_grid_corners(&p, &[0.0], 64).unwrap_err().to_string();
        assert!(e.contains("cell_sizes"), "{e}");
        let e = hash_grid_corners(&[Vec3::new(f32::NAN, 0.0, 0.0)], &[0.1], 64)
            .unwrap_err()
            .to_string();
        assert!(e.contains("points"), "{e}");
        let e = hash_grid_corners(&p, &[0.1; 3], 1 << 31).unwrap_err().to_string();
        assert!(e.contains("32-bit"), "{e}");
        let e = scatter_weighted_rows(&[0; 8], &[1.0; 8], &[1.0; 3], 1, 2)
            .unwrap_err()
            .to_string();
        assert!(e.contains("grad"), "{e}");
        let e = scatter_weighted_rows(&[5; 8], &[1.0; 8], &[1.0; 2], 1, 2)
            .unwrap_err()
            .to_string();
        assert!(e.contains("local"), "{e}");
    }

    #[test]
    fn scatter_sums_weighted_gradients_per_row() {
        // two points, one level: corners alternate between rows 0 and 2
        let local: Vec<u32> = (0..16).map(|i| if i % 2 == 0 { 0 } else { 2 }).collect();
        let weights: Vec<f32> = (0..16).map(|i| i as f32 * 0.1).collect();
        let grad = [1.0, -1.0, 2.0, 0.5];
        let out = scatter_weighted_rows(&local, &weights, &grad, 3, 2).unwrap();
        let mut want = [0f32; 6];
        for i in 0..16 {
            let g = &grad[(i / 8) * 2..][..2];
            for f in 0..2 {
                want[local[i] as usize * 2 + f] += weights[i] * g[f];
            }
        }
        for (a, b) in out.iter().zip(want) {
            assert!((a - b).abs() < 1e-6);
        }
        assert_eq!(&out[2..4], &[0.0, 0.0]);
    }
}
