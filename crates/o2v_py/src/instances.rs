//! `VoxelMap` methods of the retrieval map: observe instance candidates (from points or boxes), query instances by
//! text feature, read the instance table. Validation and conversion only; the algorithm is `o2v_core::retrieval`.

use crate::arrays::{Dim, array, as_points, require_finite, slice, to_1d, to_2d, to_3d};
use crate::errors::IntoPyResult;
use crate::map::PyVoxelMap;
use numpy::{PyArray1, PyArray2, PyArray3};
use o2v_core::retrieval::{CandidateBox, ObservationResult};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

type Assignments<'py> = (Bound<'py, PyArray1<i64>>, Bound<'py, PyArray1<bool>>);

#[allow(clippy::type_complexity)]
type QueryArrays<'py> = (
    Bound<'py, PyArray2<i64>>,
    Bound<'py, PyArray2<f32>>,
    Bound<'py, PyArray3<f32>>,
    Bound<'py, PyArray3<f32>>,
    Bound<'py, PyArray3<f32>>,
);

fn frame_u32(frame_index: i64) -> PyResult<u32> {
    u32::try_from(frame_index).map_err(|_| {
        PyValueError::new_err(format!(
            "frame_index: expected 0 <= frame_index <= {}, got {frame_index}",
            u32::MAX
        ))
    })
}

fn check_rows(name: &str, rows: usize, m: usize) -> PyResult<()> {
    if rows != m {
        return Err(PyValueError::new_err(format!(
            "{name}: expected {m} rows (one per row of mask_features), got {rows}"
        )));
    }
    Ok(())
}

fn assignments(py: Python<'_>, out: Vec<ObservationResult>) -> Assignments<'_> {
    let ids = out.iter().map(|o| o.id().map_or(-1, |i| i as i64)).collect();
    let merged = out.iter().map(|o| o.merged()).collect();
    (to_1d(py, ids), to_1d(py, merged))
}

#[pymethods]
impl PyVoxelMap {
    /// Observe one frame's instance candidates from their 3D points (CSR): returns `(instance_ids (M,) int64, -1 for
    /// skipped candidates; merged (M,) bool)`.
    fn observe_instances<'py>(
        &self,
        py: Python<'py>,
        mask_features: &Bound<'py, PyAny>,
        mask_confidence: &Bound<'py, PyAny>,
        point_offsets: &Bound<'py, PyAny>,
        points: &Bound<'py, PyAny>,
        frame_index: i64,
    ) -> PyResult<Assignments<'py>> {
        let d = self.read()?.config.feature_dim;
        let feats = array::<f32>(mask_features, "mask_features", &[Dim::Any("M"), Dim::Fixed(d)])?;
        let conf = array::<f32>(mask_confidence, "mask_confidence", &[Dim::Any("M")])?;
        let offs = array::<i64>(point_offsets, "point_offsets", &[Dim::Any("M + 1")])?;
        let pts = array::<f32>(points, "points", &[Dim::Any("N"), Dim::Fixed(3)])?;
        let frame = frame_u32(frame_index)?;
        let (feats, conf, offs, pts) = (
            slice(&feats, "mask_features")?,
            slice(&conf, "mask_confidence")?,
            slice(&offs, "point_offsets")?,
            slice(&pts, "points")?,
        );
        let m = feats.len() / d;
        check_rows("mask_confidence", conf.len(), m)?;
        if offs.len() != m + 1 {
            return Err(PyValueError::new_err(format!(
                "point_offsets: expected M + 1 = {} offsets, got {}",
                m + 1,
                offs.len()
            )));
        }
        let offsets: Vec<usize> = offs
            .iter()
            .enumerate()
            .map(|(i, &o)| {
                usize::try_from(o).map_err(|_| {
                    PyValueError::new_err(format!("point_offsets: expected values >= 0, got {o} at index {i}"))
                })
            })
            .collect::<PyResult<_>>()?;
        // finiteness of features and points is checked by the core, with the GIL released
        let pts = as_points(pts);
        let out = self
            .with_write(py, |map| map.observe_instances(feats, conf, &offsets, pts, frame))?
            .py()?;
        Ok(assignments(py, out))
    }

    /// Observe one frame's instance candidates given their centroids, extents and point counts: returns
    /// `(instance_ids (M,) int64, merged (M,) bool)`.
    #[allow(clippy::too_many_arguments)]
    fn observe_instance_boxes<'py>(
        &self,
        py: Python<'py>,
        mask_features: &Bound<'py, PyAny>,
        mask_confidence: &Bound<'py, PyAny>,
        centroids: &Bound<'py, PyAny>,
        extents_min: &Bound<'py, PyAny>,
        extents_max: &Bound<'py, PyAny>,
        point_counts: &Bound<'py, PyAny>,
        frame_index: i64,
    ) -> PyResult<Assignments<'py>> {
        let d = self.read()?.config.feature_dim;
        let feats = array::<f32>(mask_features, "mask_features", &[Dim::Any("M"), Dim::Fixed(d)])?;
        let conf = array::<f32>(mask_confidence, "mask_confidence", &[Dim::Any("M")])?;
        let cen = array::<f32>(centroids, "centroids", &[Dim::Any("M"), Dim::Fixed(3)])?;
        let lo = array::<f32>(extents_min, "extents_min", &[Dim::Any("M"), Dim::Fixed(3)])?;
        let hi = array::<f32>(extents_max, "extents_max", &[Dim::Any("M"), Dim::Fixed(3)])?;
        let counts = array::<i64>(point_counts, "point_counts", &[Dim::Any("M")])?;
        let frame = frame_u32(frame_index)?;
        let feats = slice(&feats, "mask_features")?;
        let conf = slice(&conf, "mask_confidence")?;
        let m = feats.len() / d;
        check_rows("mask_confidence", conf.len(), m)?;
        let mut cols = Vec::with_capacity(3);
        for (arr, name) in [(&cen, "centroids"), (&lo, "extents_min"), (&hi, "extents_max")] {
            let s = slice(arr, name)?;
            check_rows(name, s.len() / 3, m)?;
            require_finite(name, s)?;
            cols.push(as_points(s));
        }
        let counts = slice(&counts, "point_counts")?;
        check_rows("point_counts", counts.len(), m)?;
        let mut boxes = Vec::with_capacity(m);
        for j in 0..m {
            let point_count = u64::try_from(counts[j]).map_err(|_| {
                PyValueError::new_err(format!(
                    "point_counts: expected values >= 0, got {} at index {j}",
                    counts[j]
                ))
            })?;
            if cols[1][j].cmpgt(cols[2][j]).any() {
                return Err(PyValueError::new_err(format!(
                    "extents_min: expected extents_min <= extents_max, row {j} has {:?} > {:?}",
                    cols[1][j].to_array(),
                    cols[2][j].to_array()
                )));
            }
            boxes.push(CandidateBox {
                centroid: cols[0][j],
                extent_min: cols[1][j],
                extent_max: cols[2][j],
                point_count,
            });
        }
        let out = self
            .with_write(py, |map| map.observe_instance_boxes(feats, conf, &boxes, frame))?
            .py()?;
        Ok(assignments(py, out))
    }

    /// The `top_k` instances per text feature (T, D): `(ids (T,K) int64, scores (T,K) float32, centroids (T,K,3),
    /// extent_min (T,K,3), extent_max (T,K,3))` with `K = top_k`; rows are padded with id -1, score -inf and NaN
    /// boxes when fewer than `top_k` instances exist.
    fn query_instances<'py>(
        &self,
        py: Python<'py>,
        text_features: &Bound<'py, PyAny>,
        top_k: i64,
    ) -> PyResult<QueryArrays<'py>> {
        let d = self.read()?.config.feature_dim;
        let text = array::<f32>(text_features, "text_features", &[Dim::Any("T"), Dim::Fixed(d)])?;
        let text = slice(&text, "text_features")?;
        let k = usize::try_from(top_k)
            .ok()
            .filter(|&k| (1..=1 << 20).contains(&k))
            .ok_or_else(|| PyValueError::new_err(format!("top_k: expected 1 <= top_k <= 1048576, got {top_k}")))?;
        let t = text.len() / d;
        let out = self.with_read(py, |map| {
            map.query_instances(text, k).map(|hits| {
                let mut ids = vec![-1i64; t * k];
                let mut scores = vec![f32::NEG_INFINITY; t * k];
                let mut cen = vec![f32::NAN; t * k * 3];
                let mut lo = vec![f32::NAN; t * k * 3];
                let mut hi = vec![f32::NAN; t * k * 3];
                for (q, h) in hits.iter().enumerate() {
                    for (r, &id) in h.ids.iter().enumerate() {
                        let at = q * k + r;
                        ids[at] = id as i64;
                        scores[at] = h.scores[r];
                        cen[at * 3..at * 3 + 3].copy_from_slice(&h.centroids[r].to_array());
                        lo[at * 3..at * 3 + 3].copy_from_slice(&h.extent_min[r].to_array());
                        hi[at * 3..at * 3 + 3].copy_from_slice(&h.extent_max[r].to_array());
                    }
                }
                (ids, scores, cen, lo, hi)
            })
        })?;
        let (ids, scores, cen, lo, hi) = out.py()?;
        Ok((
            to_2d(py, ids, k),
            to_2d(py, scores, k),
            to_3d(py, cen, t, k, 3),
            to_3d(py, lo, t, k, 3),
            to_3d(py, hi, t, k, 3),
        ))
    }

    /// All instances as a dict of arrays indexed by instance id (see `_core.pyi`).
    fn instances<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let (table, d) = self.with_read(py, |map| (map.instances.table().clone(), map.instances.dim()))?;
        let n = table.len();
        let flat = |v: &[glam::Vec3]| v.iter().flat_map(|p| p.to_array()).collect::<Vec<f32>>();
        let wide = |v: Vec<u32>| v.into_iter().map(i64::from).collect::<Vec<i64>>();
        let dict = PyDict::new(py);
        dict.set_item("ids", to_1d(py, (0..n as i64).collect()))?;
        dict.set_item("features", to_2d(py, table.features, d))?;
        dict.set_item("weights", to_1d(py, table.weights))?;
        dict.set_item("centroids", to_2d(py, flat(&table.centroids), 3))?;
        dict.set_item("extent_min", to_2d(py, flat(&table.extent_min), 3))?;
        dict.set_item("extent_max", to_2d(py, flat(&table.extent_max), 3))?;
        dict.set_item(
            "point_counts",
            to_1d(
                py,
                table
                    .point_counts
                    .iter()
                    .map(|&c| c.min(i64::MAX as u64) as i64)
                    .collect(),
            ),
        )?;
        dict.set_item("first_frame", to_1d(py, wide(table.first_frame)))?;
        dict.set_item("last_frame", to_1d(py, wide(table.last_frame)))?;
        dict.set_item("observations", to_1d(py, wide(table.observations)))?;
        Ok(dict)
    }

    /// Number of instances in the retrieval map.
    #[getter]
    fn num_instances(&self) -> PyResult<usize> {
        Ok(self.read()?.instances.len())
    }
}
