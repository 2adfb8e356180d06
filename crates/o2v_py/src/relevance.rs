//! `VoxelMap` methods for text relevance of the leaves.

use crate::arrays::{array, slice, to_1d, to_2d, to_3d, Dim};
use crate::errors::IntoPyResult;
use crate::map::PyVoxelMap;
use numpy::ndarray::Array2;
use numpy::{IntoPyArray, PyArray1, PyArray2, PyArray3};
use pyo3::prelude::*;

#[pymethods]
impl PyVoxelMap {
    /// Cosines of `text_features` (T, D) float32 against every leaf's fused features:
    /// `(leaf_ids (L,) int64, cosine (T, L, S) float32 (-inf where unobserved), observed (L, S) bool)`.
    #[allow(clippy::type_complexity)]
    fn text_scores<'py>(
        &self,
        py: Python<'py>,
        text_features: &Bound<'py, PyAny>,
    ) -> PyResult<(Bound<'py, PyArray1<i64>>, Bound<'py, PyArray3<f32>>, Bound<'py, PyArray2<bool>>)> {
        let (scales, dim) = {
            let m = self.read()?;
            (m.config.num_scales, m.config.feature_dim)
        };
        let text_a = array::<f32>(text_features, "text_features", &[Dim::Any("T"), Dim::Fixed(dim)])?;
        let text = slice(&text_a, "text_features")?;
        let t = text.len() / dim.max(1);
        let r = self.with_read(py, |map| map.leaf_scores(text))?.py()?;
        let l = r.leaf_ids.len();
        Ok((
            to_1d(py, r.leaf_ids.into_iter().map(|i| i as i64).collect()),
            to_3d(py, r.cosine, t, l, scales),
            to_2d(py, r.observed, scales),
        ))
    }

    /// LERF relevancy of `text_features` (T, D) against `negative_features` (Nn, D) at each leaf's best scale:
    /// `(leaf_ids (L,) int64, relevancy (T, L) float32 (0 where unobserved), best_scale (T, L) int64 (-1 there))`.
    #[allow(clippy::type_complexity)]
    fn relevance<'py>(
        &self,
        py: Python<'py>,
        text_features: &Bound<'py, PyAny>,
        negative_features: &Bound<'py, PyAny>,
    ) -> PyResult<(Bound<'py, PyArray1<i64>>, Bound<'py, PyArray2<f32>>, Bound<'py, PyArray2<i64>>)> {
        let dim = self.read()?.config.feature_dim;
        let text_a = array::<f32>(text_features, "text_features", &[Dim::Any("T"), Dim::Fixed(dim)])?;
        let neg_a = array::<f32>(negative_features, "negative_features", &[Dim::Any("Nn"), Dim::Fixed(dim)])?;
        let text = slice(&text_a, "text_features")?;
        let neg = slice(&neg_a, "negative_features")?;
        let r = self.with_read(py, |map| map.leaf_relevance(text, neg))?.py()?;
        let (t, l) = (text.len() / dim.max(1), r.leaf_ids.len());
        let best: Vec<i64> = r.best_scale.into_iter().map(|x| x as i64).collect();
        let shaped = "a (T, L) buffer matches its shape";
        Ok((
            to_1d(py, r.leaf_ids.into_iter().map(|i| i as i64).collect()),
            Array2::from_shape_vec((t, l), r.relevancy).expect(shaped).into_pyarray(py),
            Array2::from_shape_vec((t, l), best).expect(shaped).into_pyarray(py),
        ))
    }
}
