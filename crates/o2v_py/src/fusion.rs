//! `VoxelMap` methods for frame integration, the feature queues and fused features.

use crate::args::IntArg;
use crate::arrays::{Dim, array, as_points, slice, to_1d, to_2d, to_3d};
use crate::errors::IntoPyResult;
use crate::instances::assignments;
use crate::map::PyVoxelMap;
use numpy::{PyArray1, PyArray2, PyArrayDyn, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use o2v_core::fusion::{DepthFrame, IntegrationStats, MaskObservations, MaskPixels};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

/// `(stats dict, instance_ids (M,) int64, merged (M,) bool)` of `integrate_semantic_frame`.
type SemanticFrameOutput<'py> = (
    Bound<'py, PyDict>,
    Bound<'py, PyArray1<i64>>,
    Bound<'py, PyArray1<bool>>,
);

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
    d.set_item("budget_refused_voxels", s.budget_refused_voxels)?;
    d.set_item("budget_refused_points", s.budget_refused_points)?;
    d.set_item("budget_refused_splits", s.budget_refused_splits)?;
    d.set_item("budget_refused_votes", s.budget_refused_votes)?;
    d.set_item("budget_reached", s.budget_reached())?;
    Ok(d)
}

fn fixed<const N: usize>(data: &[f32]) -> [f32; N] {
    let mut out = [0f32; N];
    out.copy_from_slice(data);
    out
}

/// The checked arrays of one frame: depth (H, W), K (3, 3), T_wc (4, 4), label_maps (S, H, W), mask_features
/// (M, D), mask_confidence (M,).
struct FrameArrays<'py> {
    depth: PyReadonlyArrayDyn<'py, f32>,
    intrinsics: PyReadonlyArrayDyn<'py, f32>,
    pose: PyReadonlyArrayDyn<'py, f32>,
    label_maps: PyReadonlyArrayDyn<'py, i32>,
    features: PyReadonlyArrayDyn<'py, f32>,
    confidence: PyReadonlyArrayDyn<'py, f32>,
}

impl<'py> FrameArrays<'py> {
    #[allow(clippy::too_many_arguments, non_snake_case)]
    fn new(
        map: &PyVoxelMap,
        depth: &Bound<'py, PyAny>,
        K: &Bound<'py, PyAny>,
        T_wc: &Bound<'py, PyAny>,
        label_maps: &Bound<'py, PyAny>,
        mask_features: &Bound<'py, PyAny>,
        mask_confidence: &Bound<'py, PyAny>,
    ) -> PyResult<Self> {
        let (scales, dim) = {
            let core = map.read()?;
            (core.config.num_scales, core.config.feature_dim)
        };
        let depth = array::<f32>(depth, "depth", &[Dim::Any("H"), Dim::Any("W")])?;
        let (height, width) = (depth.shape()[0], depth.shape()[1]);
        let label_shape = [Dim::Fixed(scales), Dim::Fixed(height), Dim::Fixed(width)];
        let features = array::<f32>(mask_features, "mask_features", &[Dim::Any("M"), Dim::Fixed(dim)])?;
        let masks = features.shape()[0];
        Ok(FrameArrays {
            depth,
            intrinsics: array::<f32>(K, "K", &[Dim::Fixed(3), Dim::Fixed(3)])?,
            pose: array::<f32>(T_wc, "T_wc", &[Dim::Fixed(4), Dim::Fixed(4)])?,
            label_maps: array::<i32>(label_maps, "label_maps", &label_shape)?,
            features,
            confidence: array::<f32>(mask_confidence, "mask_confidence", &[Dim::Fixed(masks)])?,
        })
    }

    fn frame(&self) -> PyResult<DepthFrame<'_>> {
        Ok(DepthFrame {
            depth: slice(&self.depth, "depth")?,
            width: self.depth.shape()[1],
            height: self.depth.shape()[0],
            intrinsics: fixed::<9>(slice(&self.intrinsics, "K")?),
            pose: fixed::<16>(slice(&self.pose, "T_wc")?),
        })
    }

    fn masks(&self) -> PyResult<MaskObservations<'_>> {
        Ok(MaskObservations {
            label_maps: slice(&self.label_maps, "label_maps")?,
            features: slice(&self.features, "mask_features")?,
            confidence: slice(&self.confidence, "mask_confidence")?,
        })
    }
}

/// `int64` CSR offsets as `usize` (every value `>= 0`; the core checks the rest).
pub fn csr_offsets(name: &str, offsets: &[i64]) -> PyResult<Vec<usize>> {
    offsets
        .iter()
        .enumerate()
        .map(|(i, &o)| {
            usize::try_from(o)
                .map_err(|_| PyValueError::new_err(format!("{name}: expected values >= 0, got {o} at index {i}")))
        })
        .collect()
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
        frame_index: IntArg,
    ) -> PyResult<Bound<'py, PyDict>> {
        let arrays = FrameArrays::new(self, depth, K, T_wc, label_maps, mask_features, mask_confidence)?;
        let frame_index = frame_index.frame_index()?;
        let (frame, masks) = (arrays.frame()?, arrays.masks()?);
        let stats = self
            .with_write(py, |map| map.integrate_frame(&frame, &masks, frame_index))?
            .py()?;
        stats_dict(py, &stats)
    }

    /// Integrate one frame into the voxels and observe its masks as instance candidates, in one call (see
    /// `_core.pyi`): returns `(stats dict, instance_ids (M,) int64, merged (M,) bool)`.
    #[allow(clippy::too_many_arguments)]
    #[pyo3(signature = (
        depth, K, T_wc, label_maps, mask_features, mask_confidence, mask_pixel_offsets, mask_pixels, point_stride,
        frame_index
    ))]
    #[allow(non_snake_case)]
    fn integrate_semantic_frame<'py>(
        &self,
        py: Python<'py>,
        depth: &Bound<'py, PyAny>,
        K: &Bound<'py, PyAny>,
        T_wc: &Bound<'py, PyAny>,
        label_maps: &Bound<'py, PyAny>,
        mask_features: &Bound<'py, PyAny>,
        mask_confidence: &Bound<'py, PyAny>,
        mask_pixel_offsets: &Bound<'py, PyAny>,
        mask_pixels: &Bound<'py, PyAny>,
        point_stride: IntArg,
        frame_index: IntArg,
    ) -> PyResult<SemanticFrameOutput<'py>> {
        let arrays = FrameArrays::new(self, depth, K, T_wc, label_maps, mask_features, mask_confidence)?;
        let masks_count = arrays.features.shape()[0];
        let offsets_array = array::<i64>(mask_pixel_offsets, "mask_pixel_offsets", &[Dim::Fixed(masks_count + 1)])?;
        let pixels_array = array::<i64>(mask_pixels, "mask_pixels", &[Dim::Any("P")])?;
        let point_stride: usize = point_stride.within("point_stride", 1, u32::MAX as i128)?;
        let frame_index = frame_index.frame_index()?;
        let offsets = csr_offsets("mask_pixel_offsets", slice(&offsets_array, "mask_pixel_offsets")?)?;
        let pixels_i64 = slice(&pixels_array, "mask_pixels")?;
        let pixel_count = (arrays.depth.shape()[0] * arrays.depth.shape()[1]) as i64;
        if let Some(i) = pixels_i64.iter().position(|&p| !(0..pixel_count).contains(&p)) {
            return Err(PyValueError::new_err(format!(
                "mask_pixels: expected flat pixel indices v * W + u in 0..{pixel_count}, got {} at index {i}",
                pixels_i64[i]
            )));
        }
        let pixels: Vec<u32> = pixels_i64.iter().map(|&p| p as u32).collect();
        let (frame, masks) = (arrays.frame()?, arrays.masks()?);
        let mask_pixels = MaskPixels {
            offsets: &offsets,
            pixels: &pixels,
        };
        let result = self
            .with_write(py, |map| {
                map.integrate_semantic_frame(&frame, &masks, &mask_pixels, point_stride, frame_index)
            })?
            .py()?;
        let stats = stats_dict(py, &result.stats)?;
        let (created, merged, refused) = result.instance_counts();
        stats.set_item("instances_observed", created + merged)?;
        stats.set_item("instances_new", created)?;
        stats.set_item("instances_merged", merged)?;
        stats.set_item("budget_refused_instances", refused)?;
        stats.set_item("budget_reached", result.stats.budget_reached() || refused > 0)?;
        let (ids, merged_flags) = assignments(py, result.instances);
        Ok((stats, ids, merged_flags))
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
        frame_index: IntArg,
    ) -> PyResult<Bound<'py, PyDict>> {
        let (scales, dim) = {
            let map = self.read()?;
            (map.config.num_scales, map.config.feature_dim)
        };
        let points_array = array::<f32>(points, "points", &[Dim::Any("N"), Dim::Fixed(3)])?;
        let count = points_array.shape()[0];
        let labels_array = array::<i32>(label_maps, "label_maps", &[Dim::Fixed(scales), Dim::Fixed(count)])?;
        let features_array = array::<f32>(mask_features, "mask_features", &[Dim::Any("M"), Dim::Fixed(dim)])?;
        let masks_count = features_array.shape()[0];
        let confidence_array = array::<f32>(mask_confidence, "mask_confidence", &[Dim::Fixed(masks_count)])?;
        let frame_index = frame_index.frame_index()?;
        let points = as_points(slice(&points_array, "points")?);
        let masks = MaskObservations {
            label_maps: slice(&labels_array, "label_maps")?,
            features: slice(&features_array, "mask_features")?,
            confidence: slice(&confidence_array, "mask_confidence")?,
        };
        let stats = self
            .with_write(py, |map| map.integrate_points(points, &masks, frame_index))?
            .py()?;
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
    ) -> PyResult<(
        Bound<'py, PyArray1<i64>>,
        Bound<'py, PyArrayDyn<f32>>,
        Bound<'py, PyArrayDyn<bool>>,
    )> {
        let (scales, dim) = {
            let map = self.read()?;
            (map.config.num_scales, map.config.feature_dim)
        };
        let scale_index = match scale {
            None => None,
            Some(s) if s >= 0 && (s as usize) < scales => Some(s as usize),
            Some(s) => {
                return Err(PyValueError::new_err(format!(
                    "scale: expected 0..{scales} or None, got {s}"
                )));
            }
        };
        let fused = self.with_read(py, |map| map.fused_features(scale_index))?.py()?;
        let leaves = fused.leaf_ids.len();
        let ids = to_1d(py, fused.leaf_ids.into_iter().map(|i| i as i64).collect());
        let (features, observed) = if scale_index.is_some() {
            (
                to_2d(py, fused.features, dim).into_any(),
                to_1d(py, fused.observed).into_any(),
            )
        } else {
            (
                to_3d(py, fused.features, leaves, scales, dim).into_any(),
                to_2d(py, fused.observed, scales).into_any(),
            )
        };
        Ok((ids, features.cast_into()?, observed.cast_into()?))
    }

    /// The queue of (`node`, `scale`): `(features (q, D) float32 weighted means of unit observations, weights (q,)
    /// float32, last_seen (q,) int64)`; empty if never observed.
    #[allow(clippy::type_complexity)]
    fn queue<'py>(
        &self,
        py: Python<'py>,
        node: i64,
        scale: i64,
    ) -> PyResult<(
        Bound<'py, PyArray2<f32>>,
        Bound<'py, PyArray1<f32>>,
        Bound<'py, PyArray1<i64>>,
    )> {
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
            return Err(PyValueError::new_err(format!(
                "scale: expected 0..{scales}, got {scale}"
            )));
        }
        let entries = map.queues.entries(node as u32, scale as usize);
        let dim = map.config.feature_dim;
        Ok((
            to_2d(py, entries.features, dim),
            to_1d(py, entries.weights),
            to_1d(py, entries.last_seen.into_iter().map(|x| x as i64).collect()),
        ))
    }
}
