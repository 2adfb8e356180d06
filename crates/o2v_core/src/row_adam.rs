//! Adam over selected rows of a table (lazy Adam): the field's optimiser fast path for its feature tables.
//!
//! Each row is its own Adam with its own step count: a step updates the given rows' moments and values and
//! leaves every other row untouched. Plain reference: `o2vmap.field.rows.RowAdam` with `fast=False` (torch),
//! compared in `tests/test_field_rows.py`.

use crate::error::{O2vError, Result};
use rayon::prelude::*;

/// Adam's hyper-parameters.
///
/// ```
/// let p = o2v_core::row_adam::AdamParams { lr: 1e-3, beta1: 0.9, beta2: 0.999, eps: 1e-15 };
/// assert!(p.beta1 < p.beta2);
/// ```
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamParams {
    /// Learning rate.
    pub lr: f32,
    /// Decay of the first moment.
    pub beta1: f32,
    /// Decay of the second moment.
    pub beta2: f32,
    /// Added to the bias-corrected root of the second moment.
    pub eps: f32,
}

/// A row-major `(N, width)` table with its Adam moments and per-row step counts, all borrowed mutably.
///
/// ```
/// use o2v_core::row_adam::{AdamParams, RowAdamTable, row_adam_step};
/// let (mut x, mut m, mut v) = (vec![1.0f32; 2], vec![0.0f32; 2], vec![0.0f32; 2]);
/// let table = RowAdamTable { values: &mut x, exp_avg: &mut m, exp_avg_sq: &mut v, width: 1 };
/// let mut steps = vec![0i64; 2];
/// let p = AdamParams { lr: 0.5, beta1: 0.9, beta2: 0.999, eps: 1e-8 };
/// row_adam_step(table, &mut steps, &[0], &[2.0], p, true).unwrap();
/// assert!((x[0] - 0.5).abs() < 1e-6 && x[1] == 1.0); // only row 0 moved, by lr
/// ```
#[derive(Debug)]
pub struct RowAdamTable<'a> {
    /// The values, `N * width`.
    pub values: &'a mut [f32],
    /// First moments, `N * width`.
    pub exp_avg: &'a mut [f32],
    /// Second moments, `N * width`.
    pub exp_avg_sq: &'a mut [f32],
    /// Row width.
    pub width: usize,
}

/// One Adam update of `rows` of `table` with `grads` (`rows.len() x width`, row-major).
///
/// With `advance`, each row's count in `steps` is first incremented; otherwise the stored count is used (to
/// update several tables that share the step counts: advance on the first one only). The update is
/// `m = b1 m + (1 - b1) g`, `v = b2 v + (1 - b2) g^2`,
/// `x -= lr / (1 - b1^t) * m / (sqrt(v) / sqrt(1 - b2^t) + eps)` with `t` the row's step count.
///
/// # Errors
/// [`O2vError::InvalidArgument`] when lengths disagree, a row is out of range or repeated, or a step count is
/// not positive when used.
///
/// # Example
/// ```
/// use o2v_core::row_adam::{row_adam_step, AdamParams, RowAdamTable};
/// let (mut x, mut m, mut v, mut steps) = (vec![0.0f32; 4], vec![0.0f32; 4], vec![0.0f32; 4], vec![0i64; 2]);
/// let table = RowAdamTable { values: &mut x, exp_avg: &mut m, exp_avg_sq: &mut v, width: 2 };
/// let p = AdamParams { lr: 0.1, beta1: 0.9, beta2: 0.999, eps: 1e-8 };
/// row_adam_step(table, &mut steps, &[1], &[1.0, -1.0], p, true).unwrap();
/// assert_eq!(steps, vec![0, 1]);
/// assert!((x[2] + 0.1).abs() < 1e-6 && (x[3] - 0.1).abs() < 1e-6 && x[0] == 0.0);
/// ```
pub fn row_adam_step(
    table: RowAdamTable<'_>,
    steps: &mut [i64],
    rows: &[i64],
    grads: &[f32],
    p: AdamParams,
    advance: bool,
) -> Result<()> {
    let w = table.width;
    let n = steps.len();
    if w == 0 || table.values.len() != n * w || table.exp_avg.len() != n * w || table.exp_avg_sq.len() != n * w {
        return Err(O2vError::invalid(
            "params",
            format!(
                "expected values and moments of {n} rows x width {w}, got {}, {}, {} values",
                table.values.len(),
                table.exp_avg.len(),
                table.exp_avg_sq.len()
            ),
        ));
    }
    if grads.len() != rows.len() * w {
        return Err(O2vError::invalid(
            "grads",
            format!("expected {} rows x {w} values, got {}", rows.len(), grads.len()),
        ));
    }
    let mut seen = vec![0u64; n.div_ceil(64)];
    for &r in rows {
        if r < 0 || r as usize >= n {
            return Err(O2vError::invalid(
                "rows",
                format!("row {r} is out of range for {n} rows"),
            ));
        }
        let (word, bit) = (r as usize / 64, r as usize % 64);
        if seen[word] >> bit & 1 == 1 {
            return Err(O2vError::invalid("rows", format!("row {r} is given twice")));
        }
        seen[word] |= 1 << bit;
    }
    if rows.windows(2).all(|w| w[0] < w[1]) && rows.len() >= PARALLEL_ROWS {
        // ascending rows: split the table at row boundaries and step the pieces in parallel
        let pieces = rayon::current_num_threads().max(1) * 4;
        let per = rows.len().div_ceil(pieces);
        let mut jobs = Vec::with_capacity(pieces);
        let (mut values, mut m, mut v, mut st) = (table.values, table.exp_avg, table.exp_avg_sq, steps);
        let mut first = 0usize; // first table row held by the remaining slices
        for (chunk, grad_chunk) in rows.chunks(per).zip(grads.chunks(per * w)) {
            let end = chunk[chunk.len() - 1] as usize + 1;
            let take = end - first;
            let (x0, x1) = std::mem::take(&mut values).split_at_mut(take * w);
            let (m0, m1) = std::mem::take(&mut m).split_at_mut(take * w);
            let (v0, v1) = std::mem::take(&mut v).split_at_mut(take * w);
            let (s0, s1) = std::mem::take(&mut st).split_at_mut(take);
            (values, m, v, st) = (x1, m1, v1, s1);
            let piece = RowAdamTable {
                values: x0,
                exp_avg: m0,
                exp_avg_sq: v0,
                width: w,
            };
            jobs.push((piece, s0, chunk, grad_chunk, first));
            first = end;
        }
        return jobs
            .into_par_iter()
            .map(|(piece, s, chunk, g, base)| step_rows(piece, s, chunk, g, base, p, advance))
            .collect::<Result<Vec<()>>>()
            .map(|_| ());
    }
    step_rows(table, steps, rows, grads, 0, p, advance)
}

/// Rows at or above which a step of ascending rows runs in parallel pieces.
const PARALLEL_ROWS: usize = 8192;

/// The sequential update of `rows` (global ids) of a table slice whose first row is `base`.
fn step_rows(
    table: RowAdamTable<'_>,
    steps: &mut [i64],
    rows: &[i64],
    grads: &[f32],
    base: usize,
    p: AdamParams,
    advance: bool,
) -> Result<()> {
    let w = table.width;
    let (b1, b2) = (f64::from(p.beta1), f64::from(p.beta2));
    let (one_minus_b1, one_minus_b2) = (1.0 - p.beta1, 1.0 - p.beta2);
    // bias corrections of the last step count seen (neighbouring rows mostly share one)
    let mut cached: (i64, f32, f32) = (0, 0.0, 0.0);
    for (k, &r) in rows.iter().enumerate() {
        let r = r as usize - base;
        if advance {
            steps[r] += 1;
        }
        let t = steps[r];
        if t <= 0 {
            return Err(O2vError::invalid(
                "steps",
                format!("row {} has step count {t} (advance on the first table)", r + base),
            ));
        }
        if cached.0 != t {
            let te = t.min(i64::from(i32::MAX)) as i32;
            cached = (t, p.lr / (1.0 - b1.powi(te)) as f32, (1.0 - b2.powi(te)).sqrt() as f32);
        }
        let (step, bc2_sqrt) = (cached.1, cached.2);
        let g = &grads[k * w..][..w];
        let x = &mut table.values[r * w..][..w];
        let m = &mut table.exp_avg[r * w..][..w];
        let v = &mut table.exp_avg_sq[r * w..][..w];
        // zipped slices: no bounds checks in the loop, so it vectorises
        for (((x, m), v), &g) in x.iter_mut().zip(m.iter_mut()).zip(v.iter_mut()).zip(g) {
            *m += one_minus_b1 * (g - *m);
            *v = p.beta2 * *v + one_minus_b2 * g * g;
            *x -= step * *m / (v.sqrt() / bc2_sqrt + p.eps);
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const P: AdamParams = AdamParams {
        lr: 0.05,
        beta1: 0.9,
        beta2: 0.999,
        eps: 1e-8,
    };

    #[test]
    fn a_row_stepped_twice_matches_two_plain_adam_steps() {
        let (mut x, mut m, mut v, mut steps) = (vec![1.0f32, 2.0, 3.0, 4.0], vec![0.0; 4], vec![0.0; 4], vec![0; 2]);
        let gs = [[0.5f32, -0.25], [1.5, 2.0]];
        for g in gs {
            let t = RowAdamTable {
                values: &mut x,
                exp_avg: &mut m,
                exp_avg_sq: &mut v,
                width: 2,
            };
            row_adam_step(t, &mut steps, &[0], &g, P, true).unwrap();
        }
        // plain Adam on row 0 alone, in f64
        let mut want = [1.0f64, 2.0];
        let (mut mm, mut vv) = ([0.0f64; 2], [0.0f64; 2]);
        for (i, g) in gs.iter().enumerate() {
            let t = (i + 1) as i32;
            for j in 0..2 {
                let gj = f64::from(g[j]);
                mm[j] = 0.9 * mm[j] + 0.1 * gj;
                vv[j] = 0.999 * vv[j] + 0.001 * gj * gj;
                let mh = mm[j] / (1.0 - 0.9f64.powi(t));
                let vh = vv[j] / (1.0 - 0.999f64.powi(t));
                want[j] -= 0.05 * mh / (vh.sqrt() + 1e-8);
            }
        }
        assert!((f64::from(x[0]) - want[0]).abs() < 1e-5 && (f64::from(x[1]) - want[1]).abs() < 1e-5);
        assert_eq!(&x[2..], &[3.0, 4.0], "row 1 untouched");
        assert_eq!(steps, vec![2, 0]);
    }

    #[test]
    fn bad_rows_and_shapes_are_named() {
        let (mut x, mut m, mut v, mut steps) = (vec![0.0f32; 4], vec![0.0; 4], vec![0.0; 4], vec![0; 2]);
        let mut call = |rows: &[i64], grads: &[f32], advance: bool| {
            let t = RowAdamTable {
                values: &mut x,
                exp_avg: &mut m,
                exp_avg_sq: &mut v,
                width: 2,
            };
            row_adam_step(t, &mut steps, rows, grads, P, advance)
                .unwrap_err()
                .to_string()
        };
        assert!(call(&[2], &[0.0; 2], true).contains("out of range"));
        assert!(call(&[1, 1], &[0.0; 4], true).contains("twice"));
        assert!(call(&[1], &[0.0; 3], true).contains("grads"));
        assert!(call(&[0], &[0.0; 2], false).contains("step count"));
    }

    #[test]
    fn parallel_pieces_equal_the_sequential_update() {
        // ascending rows above the parallel threshold vs the same rows given in descending order (sequential)
        let (n, w) = (40_000usize, 3usize);
        let rows: Vec<i64> = (0..n as i64).filter(|r| r % 3 != 1).collect();
        let grads: Vec<f32> = (0..rows.len() * w).map(|i| ((i * 7919) % 13) as f32 - 6.0).collect();
        let run = |order: &[usize]| {
            let (mut x, mut m, mut v, mut st) = (vec![0.5f32; n * w], vec![0.0; n * w], vec![0.0; n * w], vec![0; n]);
            let r: Vec<i64> = order.iter().map(|&k| rows[k]).collect();
            let g: Vec<f32> = order.iter().flat_map(|&k| grads[k * w..][..w].to_vec()).collect();
            for _ in 0..2 {
                let t = RowAdamTable {
                    values: &mut x,
                    exp_avg: &mut m,
                    exp_avg_sq: &mut v,
                    width: w,
                };
                row_adam_step(t, &mut st, &r, &g, P, true).unwrap();
            }
            (x, st)
        };
        let ascending: Vec<usize> = (0..rows.len()).collect();
        let descending: Vec<usize> = ascending.iter().rev().copied().collect();
        assert_eq!(run(&ascending), run(&descending));
    }
}
