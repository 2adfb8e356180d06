//! `VoxelMap` methods for frame integration, the feature queues and fused features.

use crate::arrays::{array, as_points, slice, to_1d, to_2d, to_3d, Dim};
use crate::errors::IntoPyResult;
use crate::map::PyVoxelMap;
use numpy::{PyArray1, PyArray2, PyArrayDyn, PyUntypedArrayMethods};
use o2v_core::fusion::{DepthFrame, IntegrationStats, MaskObservations};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

fn stats_dict<'py>(py: Python<'py>, s: &IntegrationStats) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("pixels_total", s.pixels_total)?;
    d.set_item("pixels_used", s.pixels_used)?;
    d.set_item("rejected_invalid", s.rejected_invalid)?;
    d.set_item("rejected_nonpositive", s.rejected_nonpositive)?;
    d.set_item("rejected_out_of_range", s.rejected_out_of_range)?;
    d.set_item("rejected_unlabeled", s.rejected_unlabeled)?;
    d.set_item("voxels_allocated", s.voxels_allocated)?;
    d.set_item("splits", s.splits)?;
    d.set_item("votes", s.votes)?;
    d.set_item("pairs", s.pairs)?;
    Ok(d)
}

fn fixed<const N: usize>(data: &[f32]) -> [f32; N] {
    let mut out = [0f32; N];
    out.copy_from_slice(data);
    out
}

#[pymethods]
impl PyVoxelMap {
    /// Integrate one frame: depth (H, W) float32 m, K (3, 3), T_wc (4, 4) camera-to-world, label_maps (S, H, W)
    /// int32 (-1 = none), mask_features (M, D) float32, mask_confidence (M,) float32. Returns the stats dict.
    #[allow(clippy::too_many_arguments)]
    #[pyo3(name = "integrate_frame", signature = (depth, K, T_wc, label_maps, mask_features, mask_confidence, frame_index))]
    #[allow(non_snake_case)]
    fn py_integrate_frame<'py>(
        &self,
        py: Python<'py>,
        depth: &Bound<'py, PyAny>,
        K: &Bound<'py, PyAny>,
        T_wc: &Bound<'py, PyAny>,
        label_maps: &Bound<'py, PyAny>,
        mask_features: &Bound<'py, PyAny>,
        mask_confidence: &Bound<'py, PyAny>,
        frame_index: u32,
    ) -> PyResult<Bound<'py, PyDict>> {
        let (scales, dim) = {
            let m = self.read()?;
            (m.config.num_scales, m.config.feature_dim)
        };
        let depth_a = array::<f32>(depth, "depth", &[Dim::Any("H"), Dim::Any("W")])?;
        let (h, w) = (depth_a.shape()[0], depth_a.shape()[1]);
        let k_a = array::<f32>(K, "K", &[Dim::Fixed(3), Dim::Fixed(3)])?;
        let t_a = array::<f32>(T_wc, "T_wc", &[Dim::Fixed(4), Dim::Fixed(4)])?;
        let labels_a = array::<i32>(label_maps, "label_maps", &[Dim::Fixed(scales), Dim::Fixed(h), Dim::Fixed(w)])?;
        let feats_a = array::<f32>(mask_features, "mask_features", &[Dim::Any("M"), Dim::Fixed(dim)])?;
        let m = feats_a.shape()[0];
        let conf_a = array::<f32>(mask_confidence, "mask_confidence", &[Dim::Fixed(m)])?;
        let frame = DepthFrame {
            depth: slice(&depth_a, "depth")?,
            width: w,
            height: h,
            intrinsics: fixed::<9>(slice(&k_a, "K")?),
            pose: fixed::<16>(slice(&t_a, "T_wc")?),
        };
        let masks = MaskObservations {
            label_maps: slice(&labels_a, "label_maps")?,
            features: slice(&feats_a, "mask_features")?,
            confidence: slice(&conf_a, "mask_confidence")?,
        };
        let stats = self.with_write(py, |map| map.integrate_frame(&frame, &masks, frame_index))?.py()?;
        stats_dict(py, &stats)
    }

    /// Integrate world points (N, 3) float32 with label_maps (S, N) int32, mask_features (M, D), mask_confidence
    /// (M,). Returns the stats dict.
    #[pyo3(name = "integrate_points")]
    fn py_integrate_points<'py>(
        &self,
        py: Python<'py>,
        points: &Bound<'py, PyAny>,
        label_maps: &Bound<'py, PyAny>,
        mask_features: &Bound<'py, PyAny>,
        mask_confidence: &Bound<'py, PyAny>,
        frame_index: u32,
    ) -> PyResult<Bound<'py, PyDict>> {
        let (scales, dim) = {
            let m = self.read()?;
            (m.config.num_scales, m.config.feature_dim)
        };
        let pts_a = array::<f32>(points, "points", &[Dim::Any("N"), Dim::Fixed(3)])?;
        let n = pts_a.shape()[0];
        let labels_a = array::<i32>(label_maps, "label_maps", &[Dim::Fixed(scales), Dim::Fixed(n)])?;
        let feats_a = array::<f32>(mask_features, "mask_features", &[Dim::Any("M"), Dim::Fixed(dim)])?;
        let m = feats_a.shape()[0];
        let conf_a = array::<f32>(mask_confidence, "mask_confidence", &[Dim::Fixed(m)])?;
        let pts = as_points(slice(&pts_a, "points")?);
        let masks = MaskObservations {
            label_maps: slice(&labels_a, "label_maps")?,
            features: slice(&feats_a, "mask_features")?,
            confidence: slice(&conf_a, "mask_confidence")?,
        };
        let stats = self.with_write(py, |map| map.integrate_points(pts, &masks, frame_index))?.py()?;
        stats_dict(py, &stats)
    }

    /// Fused features of all leaves: `(leaf_ids (L,) int64, features (L, S, D) or (L, D) float32, observed (L, S)
    /// or (L,) bool)`; unobserved rows are zero.
    #[pyo3(signature = (scale = None))]
    #[allow(clippy::type_complexity)]
    fn fused_features<'py>(
        &self,
        py: Python<'py>,
        scale: Option<i64>,
    ) -> PyResult<(Bound<'py, PyArray1<i64>>, Bound<'py, PyArrayDyn<f32>>, Bound<'py, PyArrayDyn<bool>>)> {
        let (scales, dim) = {
            let m = self.read()?;
            (m.config.num_scales, m.config.feature_dim)
        };
        let s = match scale {
            None => None,
            Some(s) if s >= 0 && (s as usize) < scales => Some(s as usize),
            Some(s) => return Err(PyValueError::new_err(format!("scale: expected 0..{scales} or None, got {s}"))),
        };
        let f = self.with_read(py, |map| map.fused_features(s))?.py()?;
        let l = f.leaf_ids.len();
        let ids = to_1d(py, f.leaf_ids.into_iter().map(|i| i as i64).collect());
        let (feats, obs) = if s.is_some() {
            (to_2d(py, f.features, dim).into_any(), to_1d(py, f.observed).into_any())
        } else {
            (to_3d(py, f.features, l, scales, dim).into_any(), to_2d(py, f.observed, scales).into_any())
        };
        Ok((ids, feats.cast_into()?, obs.cast_into()?))
    }

    /// The queue of (`node`, `scale`): `(features (q, D) float32 weighted means of unit observations, weights (q,)
    /// float32, last_seen (q,) int64)`; empty if never observed.
    #[allow(clippy::type_complexity)]
    fn queue<'py>(
        &self,
        py: Python<'py>,
        node: i64,
        scale: i64,
    ) -> PyResult<(Bound<'py, PyArray2<f32>>, Bound<'py, PyArray1<f32>>, Bound<'py, PyArray1<i64>>)> {
        let map = self.read()?;
        let nodes = map.octree.num_nodes();
        if node < 0 || node as usize >= nodes {
            return Err(o2v_core::O2vError::NotFound {
                kind: "node",
                id: node,
                len: nodes,
            })
            .py();
        }
        let scales = map.config.num_scales;
        if scale < 0 || scale as usize >= scales {
            return Err(PyValueError::new_err(format!("scale: expected 0..{scales}, got {scale}")));
        }
        let e = map.queues.entries(node as u32, scale as usize);
        let dim = map.config.feature_dim;
        Ok((
            to_2d(py, e.features, dim),
            to_1d(py, e.weights),
            to_1d(py, e.last_seen.into_iter().map(|x| x as i64).collect()),
        ))
    }
}
