//! `o2vmap._core.VoxelMap`: the map class, its constructor and the octree / corner methods.
//! Other methods of the class live in their concept's file (`raycast.rs`, `fusion.rs`, ...), each a `#[pymethods]`
//! block; this binding holds no algorithms.

use crate::args::{IntArg, budget};
use crate::arrays::{Dim, array, as_points, require_finite, slice, to_1d, to_2d};
use crate::errors::{IntoPyResult, poisoned};
use crate::threads::run;
use numpy::{PyArray1, PyArray2};
use o2v_core::{FeaturePrecision, MapConfig, RetrievalConfig, VoxelMap};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;
use std::sync::{RwLock, RwLockReadGuard};

/// The sparse open-vocabulary voxel map (see the package documentation and `_core.pyi`).
#[pyclass(name = "VoxelMap", module = "o2vmap._core")]
pub struct PyVoxelMap {
    inner: RwLock<VoxelMap>,
}

impl PyVoxelMap {
    /// Wrap a core map.
    pub fn from_core(map: VoxelMap) -> Self {
        PyVoxelMap {
            inner: RwLock::new(map),
        }
    }

    /// Shared access to the core map for quick reads while holding the GIL (no long work under this guard).
    pub fn read(&self) -> PyResult<RwLockReadGuard<'_, VoxelMap>> {
        self.inner.read().map_err(|_| poisoned())
    }

    /// Run `f` on the map with the GIL released and a shared lock taken inside (so a thread waiting for the lock
    /// never holds the GIL), on the o2v thread pool.
    pub fn with_read<T: Send>(&self, py: Python<'_>, f: impl FnOnce(&VoxelMap) -> T + Send) -> PyResult<T> {
        run(py, || self.inner.read().map(|g| f(&g)).map_err(|_| ()))?.map_err(|_| poisoned())
    }

    /// Run `f` on the map with the GIL released and the exclusive lock taken inside, on the o2v thread pool.
    pub fn with_write<T: Send>(&self, py: Python<'_>, f: impl FnOnce(&mut VoxelMap) -> T + Send) -> PyResult<T> {
        run(py, || self.inner.write().map(|mut g| f(&mut g)).map_err(|_| ()))?.map_err(|_| poisoned())
    }
}

/// Parse a precision name.
pub fn parse_precision(name: &str) -> PyResult<FeaturePrecision> {
    match name {
        "f16" | "float16" => Ok(FeaturePrecision::F16),
        "f32" | "float32" => Ok(FeaturePrecision::F32),
        other => Err(PyValueError::new_err(format!(
            "feature_precision: expected 'f16' or 'f32', got {other:?}"
        ))),
    }
}

/// The config as a Python dict (the keyword arguments of the constructor).
pub fn config_dict<'py>(py: Python<'py>, c: &MapConfig) -> PyResult<Bound<'py, PyDict>> {
    // f32 -> the shortest f64 that prints the same (0.16, not 0.1599999964)
    let f = |x: f32| -> f64 { x.to_string().parse().unwrap_or(x as f64) };
    let d = PyDict::new(py);
    d.set_item("voxel_size", f(c.voxel_size))?;
    d.set_item("max_depth", c.max_depth)?;
    d.set_item("feature_dim", c.feature_dim)?;
    d.set_item("num_scales", c.num_scales)?;
    d.set_item("queue_capacity", c.queue_capacity)?;
    d.set_item("merge_threshold", f(c.merge_threshold))?;
    d.set_item("split_threshold", f(c.split_threshold))?;
    d.set_item("split_min_pixels", c.split_min_pixels)?;
    d.set_item(
        "feature_precision",
        match c.feature_precision {
            FeaturePrecision::F16 => "f16",
            FeaturePrecision::F32 => "f32",
        },
    )?;
    d.set_item("depth_min", f(c.depth_min))?;
    d.set_item("depth_max", f(c.depth_max))?;
    d.set_item("instance_alpha", f(c.retrieval.alpha))?;
    d.set_item("instance_distance_eps", f(c.retrieval.distance_eps))?;
    d.set_item("instance_min_points", c.retrieval.min_points)?;
    d.set_item("max_leaves", c.max_leaves)?;
    d.set_item("max_feature_bytes", c.max_feature_bytes)?;
    Ok(d)
}

fn ids_of(v: Vec<Option<u32>>) -> Vec<i64> {
    v.into_iter().map(|o| o.map_or(-1, |x| x as i64)).collect()
}

#[pymethods]
impl PyVoxelMap {
    #[new]
    #[pyo3(signature = (
        voxel_size = 0.16, max_depth = IntArg::of(1), feature_dim = IntArg::of(512), num_scales = IntArg::of(3),
        queue_capacity = IntArg::of(4), merge_threshold = 0.85, split_threshold = 0.75,
        split_min_pixels = IntArg::of(4), feature_precision = "f16", depth_min = 0.05, depth_max = 12.0,
        instance_alpha = 3.0, instance_distance_eps = 0.1, instance_min_points = IntArg::of(20), max_leaves = None,
        max_feature_bytes = None
    ))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        voxel_size: f32,
        max_depth: IntArg,
        feature_dim: IntArg,
        num_scales: IntArg,
        queue_capacity: IntArg,
        merge_threshold: f32,
        split_threshold: f32,
        split_min_pixels: IntArg,
        feature_precision: &str,
        depth_min: f32,
        depth_max: f32,
        instance_alpha: f32,
        instance_distance_eps: f32,
        instance_min_points: IntArg,
        max_leaves: Option<IntArg>,
        max_feature_bytes: Option<IntArg>,
    ) -> PyResult<Self> {
        let any_count = i64::MAX as i128; // the core checks the real range and names the field
        let config = MapConfig {
            voxel_size,
            max_depth: max_depth.within("max_depth", 0, u8::MAX as i128)?,
            feature_dim: feature_dim.within("feature_dim", 0, any_count)?,
            num_scales: num_scales.within("num_scales", 0, any_count)?,
            queue_capacity: queue_capacity.within("queue_capacity", 0, any_count)?,
            merge_threshold,
            split_threshold,
            split_min_pixels: split_min_pixels.within("split_min_pixels", 0, u32::MAX as i128)?,
            feature_precision: parse_precision(feature_precision)?,
            depth_min,
            depth_max,
            retrieval: RetrievalConfig {
                alpha: instance_alpha,
                distance_eps: instance_distance_eps,
                min_points: instance_min_points.within("instance_min_points", 0, u32::MAX as i128)?,
            },
            max_leaves: budget(&max_leaves, "max_leaves")?,
            max_feature_bytes: budget(&max_feature_bytes, "max_feature_bytes")?,
        };
        Ok(PyVoxelMap::from_core(VoxelMap::new(config).py()?))
    }

    /// Set the memory budget (`None` or 0: unbounded); it is a runtime limit, not saved with the map, so a loaded
    /// map is unbounded until this is called. Shrinking it below what the map holds removes nothing; growth stops.
    #[pyo3(signature = (max_leaves = None, max_feature_bytes = None))]
    fn set_budget(
        &self,
        py: Python<'_>,
        max_leaves: Option<IntArg>,
        max_feature_bytes: Option<IntArg>,
    ) -> PyResult<()> {
        let leaves = budget(&max_leaves, "max_leaves")?;
        let bytes = budget(&max_feature_bytes, "max_feature_bytes")?;
        self.with_write(py, |map| {
            map.config.max_leaves = leaves;
            map.config.max_feature_bytes = bytes;
        })
    }

    /// Where the map stands against its memory budget (see `_core.pyi`).
    fn budget<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let status = self.read()?.budget_status();
        let d = PyDict::new(py);
        d.set_item("leaves", status.leaves)?;
        d.set_item("max_leaves", status.max_leaves)?;
        d.set_item("feature_bytes", status.feature_bytes)?;
        d.set_item("max_feature_bytes", status.max_feature_bytes)?;
        d.set_item("full", status.is_full())?;
        Ok(d)
    }

    /// Heap bytes held by the map's parts (see `_core.pyi`).
    fn memory_bytes<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let map = self.read()?;
        let d = PyDict::new(py);
        let (octree, queues, instances) = (
            map.octree.memory_bytes(),
            map.queues.memory_bytes(),
            map.instances.memory_bytes(),
        );
        d.set_item("octree", octree)?;
        d.set_item("queues", queues)?;
        d.set_item("instances", instances)?;
        d.set_item("total", octree + queues + instances)?;
        d.set_item("feature_bytes", map.feature_bytes())?;
        d.set_item(
            "observed_leaves",
            (0..map.octree.num_nodes() as u32)
                .filter(|&n| {
                    map.octree.nodes()[n as usize].is_leaf()
                        && (0..map.config.num_scales).any(|s| map.queues.block_of(n, s).is_some())
                })
                .count(),
        )?;
        Ok(d)
    }

    /// The settings of this map, as constructor keyword arguments.
    #[getter]
    fn config<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        config_dict(py, &self.read()?.config)
    }

    /// Side of a base voxel in meters.
    #[getter]
    fn voxel_size(&self) -> PyResult<f32> {
        Ok(self.read()?.config.voxel_size)
    }

    /// Number of allocated base voxels.
    #[getter]
    fn num_base_voxels(&self) -> PyResult<usize> {
        Ok(self.read()?.octree.num_base_voxels())
    }

    /// Number of corner ids.
    #[getter]
    fn num_corners(&self) -> PyResult<usize> {
        Ok(self.read()?.octree.num_corners())
    }

    /// Number of semantic nodes ever created.
    #[getter]
    fn num_nodes(&self) -> PyResult<usize> {
        Ok(self.read()?.octree.num_nodes())
    }

    /// Number of current leaf nodes.
    #[getter]
    fn num_leaves(&self) -> PyResult<usize> {
        Ok(self.read()?.octree.num_leaves())
    }

    fn __repr__(&self) -> PyResult<String> {
        let map = self.read()?;
        Ok(format!(
            "VoxelMap(voxel_size={}, base_voxels={}, leaves={}, corners={}, feature_dim={})",
            map.config.voxel_size,
            map.octree.num_base_voxels(),
            map.octree.num_leaves(),
            map.octree.num_corners(),
            map.config.feature_dim
        ))
    }

    /// Allocate the base voxels holding `points` (N, 3) float32; non-finite points are skipped; within the leaf
    /// budget, nearest to `origin` (3,) first. Returns how many new.
    #[pyo3(signature = (points, origin = None))]
    fn allocate_points(
        &self,
        py: Python<'_>,
        points: &Bound<'_, PyAny>,
        origin: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<usize> {
        let points_array = array::<f32>(points, "points", &[Dim::Any("N"), Dim::Fixed(3)])?;
        let points = as_points(slice(&points_array, "points")?);
        let camera = match origin {
            None => None,
            Some(o) => {
                let origin_array = array::<f32>(o, "origin", &[Dim::Fixed(3)])?;
                let values = slice(&origin_array, "origin")?;
                require_finite("origin", values)?;
                Some(glam::Vec3::from_slice(values))
            }
        };
        Ok(self
            .with_write(py, |map| map.allocate_points(points, camera))?
            .allocated)
    }

    /// Trilinear corner lookup: `(corner_ids (N,8) int64, weights (N,8) float32, valid (N,) bool)`.
    #[allow(clippy::type_complexity)]
    fn corner_lookup<'py>(
        &self,
        py: Python<'py>,
        points: &Bound<'py, PyAny>,
    ) -> PyResult<(
        Bound<'py, PyArray2<i64>>,
        Bound<'py, PyArray2<f32>>,
        Bound<'py, PyArray1<bool>>,
    )> {
        let points_array = array::<f32>(points, "points", &[Dim::Any("N"), Dim::Fixed(3)])?;
        let points = as_points(slice(&points_array, "points")?);
        let lookup = self.with_read(py, |map| map.octree.trilinear(points))?;
        Ok((
            to_2d(py, lookup.corner_ids, 8),
            to_2d(py, lookup.weights, 8),
            to_1d(py, lookup.valid),
        ))
    }

    /// Leaf node id holding each point, `-1` where no voxel is allocated: `(N,) int64`.
    fn leaf_of_points<'py>(&self, py: Python<'py>, points: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyArray1<i64>>> {
        let points_array = array::<f32>(points, "points", &[Dim::Any("N"), Dim::Fixed(3)])?;
        let points = as_points(slice(&points_array, "points")?);
        let ids = self.with_read(py, |map| ids_of(map.octree.leaves_of_points(points)))?;
        Ok(to_1d(py, ids))
    }

    /// Base voxel id holding each point, `-1` where none is allocated: `(N,) int64`.
    fn base_of_points<'py>(&self, py: Python<'py>, points: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyArray1<i64>>> {
        let points_array = array::<f32>(points, "points", &[Dim::Any("N"), Dim::Fixed(3)])?;
        let points = as_points(slice(&points_array, "points")?);
        let ids = self.with_read(py, |map| {
            use rayon::prelude::*;
            ids_of(points.par_iter().map(|&p| map.octree.base_of_point(p)).collect())
        })?;
        Ok(to_1d(py, ids))
    }

    /// Split leaf `node` into 8 children (queues are inherited); returns the children's ids `(8,) int64`.
    fn split<'py>(&self, py: Python<'py>, node: i64) -> PyResult<Bound<'py, PyArray1<i64>>> {
        let Ok(id) = u32::try_from(node) else {
            return Err(pyo3::exceptions::PyKeyError::new_err(format!(
                "node id {node} not found"
            )));
        };
        let children = self
            .with_write(py, |map| {
                if map.octree.can_split(id) && !map.split_fits_budget(id) {
                    return Err(o2v_core::O2vError::invalid(
                        "node",
                        format!("splitting node {id} would exceed the memory budget (max_leaves / max_feature_bytes)"),
                    ));
                }
                map.split_node(id)
            })?
            .py()?;
        Ok(to_1d(py, children.iter().map(|&c| c as i64).collect()))
    }

    /// Ids of all current leaf nodes, ascending: `(L,) int64`.
    fn leaf_ids<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray1<i64>>> {
        let map = self.read()?;
        Ok(to_1d(py, map.octree.leaf_ids().into_iter().map(|i| i as i64).collect()))
    }

    /// Per node: `(centers (M,3) float32, sizes (M,) float32, depths (M,) uint8, base ids (M,) int64, is_leaf (M,)
    /// bool)` for all `num_nodes` nodes.
    #[allow(clippy::type_complexity)]
    fn nodes<'py>(
        &self,
        py: Python<'py>,
    ) -> PyResult<(
        Bound<'py, PyArray2<f32>>,
        Bound<'py, PyArray1<f32>>,
        Bound<'py, PyArray1<u8>>,
        Bound<'py, PyArray1<i64>>,
        Bound<'py, PyArray1<bool>>,
    )> {
        let map = self.read()?;
        let octree = &map.octree;
        let count = octree.num_nodes() as u32;
        let centers: Vec<f32> = (0..count).flat_map(|i| octree.node_center(i).to_array()).collect();
        let sizes = (0..count).map(|i| octree.node_size(i)).collect();
        let depths = octree.nodes().iter().map(|node| node.depth).collect();
        let bases = octree.nodes().iter().map(|node| node.base as i64).collect();
        let leaf = octree.nodes().iter().map(|node| node.is_leaf()).collect();
        Ok((
            to_2d(py, centers, 3),
            to_1d(py, sizes),
            to_1d(py, depths),
            to_1d(py, bases),
            to_1d(py, leaf),
        ))
    }

    /// Per base voxel: `(keys (B,3) int32, centers (B,3) float32, corner ids (B,8) int64)`.
    #[allow(clippy::type_complexity)]
    fn base_voxels<'py>(
        &self,
        py: Python<'py>,
    ) -> PyResult<(
        Bound<'py, PyArray2<i32>>,
        Bound<'py, PyArray2<f32>>,
        Bound<'py, PyArray2<i64>>,
    )> {
        let map = self.read()?;
        let octree = &map.octree;
        let keys: Vec<i32> = octree.bases().iter().flat_map(|base| base.key.to_array()).collect();
        let centers: Vec<f32> = (0..octree.num_base_voxels() as u32)
            .flat_map(|i| octree.base_center(i).to_array())
            .collect();
        let corners: Vec<i64> = octree
            .bases()
            .iter()
            .flat_map(|base| base.corners.map(|c| c as i64))
            .collect();
        Ok((to_2d(py, keys, 3), to_2d(py, centers, 3), to_2d(py, corners, 8)))
    }

    /// World positions of all corners, indexed by corner id: `(C, 3) float32`.
    fn corner_positions<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f32>>> {
        let map = self.read()?;
        let octree = &map.octree;
        let positions: Vec<f32> = (0..octree.num_corners() as u32)
            .flat_map(|i| octree.corner_position(i).to_array())
            .collect();
        Ok(to_2d(py, positions, 3))
    }
}
