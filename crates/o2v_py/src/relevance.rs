//! `VoxelMap` methods for text relevance of the leaves.

use crate::arrays::{Dim, array, slice, to_1d, to_2d, to_3d};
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
    ) -> PyResult<(
        Bound<'py, PyArray1<i64>>,
        Bound<'py, PyArray3<f32>>,
        Bound<'py, PyArray2<bool>>,
    )> {
        let (scales, dim) = {
            let map = self.read()?;
            (map.config.num_scales, map.config.feature_dim)
        };
        let text_array = array::<f32>(text_features, "text_features", &[Dim::Any("T"), Dim::Fixed(dim)])?;
        let text = slice(&text_array, "text_features")?;
        let texts = text.len() / dim.max(1);
        let scores = self.with_read(py, |map| map.leaf_scores(text))?.py()?;
        let leaves = scores.leaf_ids.len();
        Ok((
            to_1d(py, scores.leaf_ids.into_iter().map(|i| i as i64).collect()),
            to_3d(py, scores.cosine, texts, leaves, scales),
            to_2d(py, scores.observed, scales),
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
    ) -> PyResult<(
        Bound<'py, PyArray1<i64>>,
        Bound<'py, PyArray2<f32>>,
        Bound<'py, PyArray2<i64>>,
    )> {
        let dim = self.read()?.config.feature_dim;
        let text_array = array::<f32>(text_features, "text_features", &[Dim::Any("T"), Dim::Fixed(dim)])?;
        let negatives_array = array::<f32>(
            negative_features,
            "negative_features",
            &[Dim::Any("Nn"), Dim::Fixed(dim)],
        )?;
        let text = slice(&text_array, "text_features")?;
        let negatives = slice(&negatives_array, "negative_features")?;
        let relevance = self.with_read(py, |map| map.leaf_relevance(text, negatives))?.py()?;
        let (texts, leaves) = (text.len() / dim.max(1), relevance.leaf_ids.len());
        let best: Vec<i64> = relevance.best_scale.into_iter().map(|x| x as i64).collect();
        let shaped = "a (T, L) buffer matches its shape";
        Ok((
            to_1d(py, relevance.leaf_ids.into_iter().map(|i| i as i64).collect()),
            Array2::from_shape_vec((texts, leaves), relevance.relevancy)
                .expect(shaped)
                .into_pyarray(py),
            Array2::from_shape_vec((texts, leaves), best)
                .expect(shaped)
                .into_pyarray(py),
        ))
    }
}
