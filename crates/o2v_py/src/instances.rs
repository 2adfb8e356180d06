//! `VoxelMap` methods of the retrieval map: observe instance candidates (from points or boxes), query instances by
//! text feature, read the instance table. Validation and conversion only; the algorithm is `o2v_core::retrieval`.

use crate::args::IntArg;
use crate::arrays::{Dim, array, as_points, require_finite, slice, to_1d, to_2d, to_3d};
use crate::errors::IntoPyResult;
use crate::fusion::csr_offsets;
use crate::map::PyVoxelMap;
use numpy::{PyArray1, PyArray2, PyArray3};
use o2v_core::retrieval::{CandidateBox, ObservationResult};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

/// `(instance_ids (M,) int64, merged (M,) bool)`.
pub type Assignments<'py> = (Bound<'py, PyArray1<i64>>, Bound<'py, PyArray1<bool>>);

#[allow(clippy::type_complexity)]
type QueryArrays<'py> = (
    Bound<'py, PyArray2<i64>>,
    Bound<'py, PyArray2<f32>>,
    Bound<'py, PyArray3<f32>>,
    Bound<'py, PyArray3<f32>>,
    Bound<'py, PyArray3<f32>>,
    Bound<'py, PyArray2<f32>>,
);

fn check_rows(name: &str, rows: usize, m: usize) -> PyResult<()> {
    if rows != m {
        return Err(PyValueError::new_err(format!(
            "{name}: expected {m} rows (one per row of mask_features), got {rows}"
        )));
    }
    Ok(())
}

/// `(instance_ids (M,) int64, -1 where none; merged (M,) bool)` of one call's results.
pub fn assignments(py: Python<'_>, out: Vec<ObservationResult>) -> Assignments<'_> {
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
        frame_index: IntArg,
    ) -> PyResult<Assignments<'py>> {
        let dim = self.read()?.config.feature_dim;
        let features_array = array::<f32>(mask_features, "mask_features", &[Dim::Any("M"), Dim::Fixed(dim)])?;
        let confidence_array = array::<f32>(mask_confidence, "mask_confidence", &[Dim::Any("M")])?;
        let offsets_array = array::<i64>(point_offsets, "point_offsets", &[Dim::Any("M + 1")])?;
        let points_array = array::<f32>(points, "points", &[Dim::Any("N"), Dim::Fixed(3)])?;
        let frame = frame_index.frame_index()?;
        let features = slice(&features_array, "mask_features")?;
        let confidence = slice(&confidence_array, "mask_confidence")?;
        let masks = features.len() / dim;
        check_rows("mask_confidence", confidence.len(), masks)?;
        let offsets = slice(&offsets_array, "point_offsets")?;
        if offsets.len() != masks + 1 {
            return Err(PyValueError::new_err(format!(
                "point_offsets: expected M + 1 = {} offsets, got {}",
                masks + 1,
                offsets.len()
            )));
        }
        let offsets = csr_offsets("point_offsets", offsets)?;
        // finiteness and range of features and points are checked by the core, with the GIL released
        let points = as_points(slice(&points_array, "points")?);
        let out = self
            .with_write(py, |map| {
                map.observe_instances(features, confidence, &offsets, points, frame)
            })?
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
        frame_index: IntArg,
    ) -> PyResult<Assignments<'py>> {
        let dim = self.read()?.config.feature_dim;
        let features_array = array::<f32>(mask_features, "mask_features", &[Dim::Any("M"), Dim::Fixed(dim)])?;
        let confidence_array = array::<f32>(mask_confidence, "mask_confidence", &[Dim::Any("M")])?;
        let corner_shape = [Dim::Any("M"), Dim::Fixed(3)];
        let centroids_array = array::<f32>(centroids, "centroids", &corner_shape)?;
        let minima_array = array::<f32>(extents_min, "extents_min", &corner_shape)?;
        let maxima_array = array::<f32>(extents_max, "extents_max", &corner_shape)?;
        let counts_array = array::<i64>(point_counts, "point_counts", &[Dim::Any("M")])?;
        let frame = frame_index.frame_index()?;
        let features = slice(&features_array, "mask_features")?;
        let confidence = slice(&confidence_array, "mask_confidence")?;
        let masks = features.len() / dim;
        check_rows("mask_confidence", confidence.len(), masks)?;
        let mut columns = Vec::with_capacity(3);
        for (values, name) in [
            (&centroids_array, "centroids"),
            (&minima_array, "extents_min"),
            (&maxima_array, "extents_max"),
        ] {
            let values = slice(values, name)?;
            check_rows(name, values.len() / 3, masks)?;
            require_finite(name, values)?;
            columns.push(as_points(values));
        }
        let (centers, minima, maxima) = (columns[0], columns[1], columns[2]);
        let counts = slice(&counts_array, "point_counts")?;
        check_rows("point_counts", counts.len(), masks)?;
        let mut boxes = Vec::with_capacity(masks);
        for j in 0..masks {
            let point_count = u64::try_from(counts[j]).map_err(|_| {
                PyValueError::new_err(format!(
                    "point_counts: expected values >= 0, got {} at index {j}",
                    counts[j]
                ))
            })?;
            if minima[j].cmpgt(maxima[j]).any() {
                return Err(PyValueError::new_err(format!(
                    "extents_min: expected extents_min <= extents_max, row {j} has {:?} > {:?}",
                    minima[j].to_array(),
                    maxima[j].to_array()
                )));
            }
            boxes.push(CandidateBox {
                centroid: centers[j],
                extent_min: minima[j],
                extent_max: maxima[j],
                point_count,
            });
        }
        let out = self
            .with_write(py, |map| {
                map.observe_instance_boxes(features, confidence, &boxes, frame)
            })?
            .py()?;
        Ok(assignments(py, out))
    }

    /// The `top_k` instances per text feature (T, D) with their LERF relevancy against `negative_features` (Nn, D)
    /// (see `_core.pyi`): `(ids (T,K) int64, scores (T,K) float32, centroids (T,K,3), extent_min (T,K,3),
    /// extent_max (T,K,3), relevancy (T,K) float32)` with `K = top_k`, padded with id -1, score -inf, NaN boxes and
    /// NaN relevancy; relevancy is NaN everywhere when `negative_features` is None.
    #[pyo3(signature = (text_features, top_k, negative_features = None))]
    fn query_instances<'py>(
        &self,
        py: Python<'py>,
        text_features: &Bound<'py, PyAny>,
        top_k: IntArg,
        negative_features: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<QueryArrays<'py>> {
        let dim = self.read()?.config.feature_dim;
        let text_array = array::<f32>(text_features, "text_features", &[Dim::Any("T"), Dim::Fixed(dim)])?;
        let text = slice(&text_array, "text_features")?;
        let negatives_array = match negative_features {
            None => None,
            Some(n) => Some(array::<f32>(
                n,
                "negative_features",
                &[Dim::Any("Nn"), Dim::Fixed(dim)],
            )?),
        };
        let negatives = match &negatives_array {
            None => None,
            Some(a) => Some(slice(a, "negative_features")?),
        };
        let k: usize = top_k.within("top_k", 1, 1 << 20)?;
        let texts = text.len() / dim;
        let out = self.with_read(py, |map| {
            map.query_instances(text, negatives, k).map(|hits| {
                let mut ids = vec![-1i64; texts * k];
                let mut scores = vec![f32::NEG_INFINITY; texts * k];
                let mut relevancy = vec![f32::NAN; texts * k];
                let mut centroids = vec![f32::NAN; texts * k * 3];
                let mut minima = vec![f32::NAN; texts * k * 3];
                let mut maxima = vec![f32::NAN; texts * k * 3];
                for (query, hit) in hits.iter().enumerate() {
                    for (rank, &id) in hit.ids.iter().enumerate() {
                        let at = query * k + rank;
                        ids[at] = id as i64;
                        scores[at] = hit.scores[rank];
                        relevancy[at] = hit.relevancy[rank];
                        centroids[at * 3..at * 3 + 3].copy_from_slice(&hit.centroids[rank].to_array());
                        minima[at * 3..at * 3 + 3].copy_from_slice(&hit.extent_min[rank].to_array());
                        maxima[at * 3..at * 3 + 3].copy_from_slice(&hit.extent_max[rank].to_array());
                    }
                }
                (ids, scores, centroids, minima, maxima, relevancy)
            })
        })?;
        let (ids, scores, centroids, minima, maxima, relevancy) = out.py()?;
        Ok((
            to_2d(py, ids, k),
            to_2d(py, scores, k),
            to_3d(py, centroids, texts, k, 3),
            to_3d(py, minima, texts, k, 3),
            to_3d(py, maxima, texts, k, 3),
            to_2d(py, relevancy, k),
        ))
    }

    /// All instances as a dict of arrays indexed by instance id (see `_core.pyi`).
    fn instances<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let (table, dim) = self.with_read(py, |map| (map.instances.table().clone(), map.instances.dim()))?;
        let count = table.len();
        let flat = |v: &[glam::Vec3]| v.iter().flat_map(|p| p.to_array()).collect::<Vec<f32>>();
        let wide = |v: Vec<u32>| v.into_iter().map(i64::from).collect::<Vec<i64>>();
        let dict = PyDict::new(py);
        dict.set_item("ids", to_1d(py, (0..count as i64).collect()))?;
        dict.set_item("features", to_2d(py, table.features, dim))?;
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
