//! The sparse voxel octree: base voxels in a hash map, shared corners, and semantic nodes that split into 8 children.
//!
//! Three kinds of stable, append-only ids:
//! - **base voxel ids** (`0..num_base_voxels`): the geometry grid of side `voxel_size`; ray traversal returns them;
//! - **corner ids** (`0..num_corners`): lattice points of the base grid, shared by neighbouring voxels, indexing the
//!   geometry/color feature tables;
//! - **node ids** (`0..num_nodes`): the semantic octree. Every base voxel has a root node; a leaf node may split into
//!   8 children (ids `first_child..first_child + 8`, child `i` at offset [`corner_offset`]`(i)`). Language queues live
//!   on leaf nodes; a node that has split is no longer a leaf but keeps its id.

use crate::error::{O2vError, Result};
use crate::key::{KeyMap, corner_offset, key_origin, voxel_key};
use glam::{DVec3, IVec3, Vec3};
use rayon::prelude::*;

/// Marker for "no node" (no parent, no children).
///
/// ```
/// use o2v_core::NO_NODE;
/// let mut t = o2v_core::Octree::new(1.0, 1).unwrap();
/// t.allocate_points(&[glam::Vec3::splat(0.5)]);
/// assert_eq!((t.nodes()[0].parent, t.nodes()[0].first_child), (NO_NODE, NO_NODE)); // a root that is a leaf
/// let kids = t.split(0).unwrap();
/// assert_eq!(t.nodes()[0].first_child, kids[0]);
/// assert_eq!(t.nodes()[kids[0] as usize].first_child, NO_NODE);
/// ```
pub const NO_NODE: u32 = u32::MAX;

/// A base voxel of the geometry grid.
///
/// ```
/// use glam::{IVec3, Vec3};
/// let mut t = o2v_core::Octree::new(1.0, 1).unwrap();
/// t.allocate_points(&[Vec3::new(2.5, 0.5, -0.5)]);
/// let b = &t.bases()[0];
/// assert_eq!(b.key, IVec3::new(2, 0, -1));
/// assert_eq!(t.corner_position(b.corners[0]), Vec3::new(2.0, 0.0, -1.0)); // the minimum corner
/// assert_eq!(t.corner_position(b.corners[7]), Vec3::new(3.0, 1.0, 0.0)); // the maximum corner
/// assert_eq!(t.nodes()[b.root as usize].base, 0);
/// ```
#[derive(Clone, Debug, PartialEq)]
pub struct BaseVoxel {
    /// Integer key in the base grid (`floor(p / voxel_size)`).
    pub key: IVec3,
    /// Corner ids, corner `i` at offset [`corner_offset`]`(i)`.
    pub corners: [u32; 8],
    /// The root node of this voxel's semantic octree.
    pub root: u32,
}

/// A node of the semantic octree.
///
/// ```
/// use glam::IVec3;
/// let mut t = o2v_core::Octree::new(1.0, 1).unwrap();
/// t.allocate_points(&[glam::Vec3::new(1.5, 0.5, 0.5)]);
/// let kids = t.split(0).unwrap();
/// let child = &t.nodes()[kids[7] as usize]; // child 7: x, y and z high
/// assert_eq!((child.base, child.depth, child.parent), (0, 1, 0));
/// assert_eq!(child.coord, IVec3::new(3, 1, 1)); // in the grid of 0.5 m cells
/// assert!(child.is_leaf());
/// ```
#[derive(Clone, Debug, PartialEq)]
pub struct Node {
    /// The base voxel this node lies in.
    pub base: u32,
    /// 0 for a root (the whole base voxel), 1 for its children, ...
    pub depth: u8,
    /// Integer coordinate in the grid of cell side `voxel_size / 2^depth`.
    pub coord: IVec3,
    /// Parent node id, or [`NO_NODE`] for a root.
    pub parent: u32,
    /// Id of the first of 8 children, or [`NO_NODE`] for a leaf.
    pub first_child: u32,
}

impl Node {
    /// Whether this node is a leaf (has no children).
    ///
    /// ```
    /// let mut t = o2v_core::Octree::new(1.0, 1).unwrap();
    /// t.allocate_points(&[glam::Vec3::splat(0.5)]);
    /// assert!(t.nodes()[0].is_leaf());
    /// t.split(0).unwrap();
    /// assert!(!t.nodes()[0].is_leaf());
    /// ```
    #[inline]
    pub fn is_leaf(&self) -> bool {
        self.first_child == NO_NODE
    }
}

/// Locates the child of one split node that holds a point (see [`Octree::child_locator`]).
///
/// ```
/// use glam::Vec3;
/// let mut t = o2v_core::Octree::new(1.0, 1).unwrap();
/// t.allocate_points(&[Vec3::splat(0.5)]);
/// let children = t.split(0).unwrap(); // the root of the first base voxel
/// let locator = t.child_locator(0);
/// assert_eq!(locator.index(Vec3::new(0.75, 0.25, 0.75)), 5); // x high, y low, z high
/// assert_eq!(locator.first_child + 5, children[5]);
/// ```
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ChildLocator {
    /// Side of a child in meters.
    pub child_size: f32,
    /// Grid coordinate (in child cells) of the planes between the low and high children, `2 * coord + 1` per axis
    /// (f64: exact for every coordinate).
    pub middle: DVec3,
    /// Node id of child 0.
    pub first_child: u32,
}

impl ChildLocator {
    /// The index (0..8, bit 0 -> x, bit 1 -> y, bit 2 -> z) of the child that holds `point`; points outside the node
    /// are clamped into it. A coordinate `q = point / child_size` is in the high child when `floor(q) >= middle`,
    /// i.e. `q >= middle` (`middle` is an integer), so no float-to-integer conversion is needed.
    ///
    /// ```
    /// let mut t = o2v_core::Octree::new(1.0, 1).unwrap();
    /// t.allocate_points(&[glam::Vec3::splat(0.5)]);
    /// t.split(0).unwrap();
    /// assert_eq!(t.child_locator(0).index(glam::Vec3::new(0.9, 0.1, 0.1)), 1); // x high only
    /// ```
    #[inline]
    pub fn index(&self, point: Vec3) -> u32 {
        let q = point / self.child_size;
        let high = |q: f32, m: f64| (q as f64 >= m) as u32;
        high(q.x, self.middle.x) | (high(q.y, self.middle.y) << 1) | (high(q.z, self.middle.z) << 2)
    }
}

/// The sparse octree: base voxels, corners and semantic nodes.
///
/// ```
/// use glam::Vec3;
/// let mut t = o2v_core::Octree::new(0.16, 1).unwrap();
/// assert_eq!(t.allocate_points(&[Vec3::new(0.01, 0.01, 0.01), Vec3::new(0.2, 0.0, 0.0)]), 2);
/// assert_eq!(t.num_base_voxels(), 2);
/// assert_eq!(t.num_corners(), 12); // two neighbours share a face of 4 corners
/// let leaf = t.leaf_of_point(Vec3::new(0.05, 0.05, 0.05)).unwrap();
/// let children = t.split(leaf).unwrap();
/// assert_eq!(t.leaf_of_point(Vec3::new(0.1, 0.01, 0.01)), Some(children[1]));
/// ```
#[derive(Clone, Debug)]
pub struct Octree {
    voxel_size: f32,
    max_depth: u8,
    base_index: KeyMap<u32>,
    bases: Vec<BaseVoxel>,
    corner_index: KeyMap<u32>,
    corner_keys: Vec<IVec3>,
    nodes: Vec<Node>,
    num_leaves: usize,
}

impl Octree {
    /// An empty octree with base voxels of side `voxel_size` (meters) that split at most `max_depth` times.
    ///
    /// ```
    /// assert!(o2v_core::Octree::new(0.16, 1).is_ok());
    /// assert!(o2v_core::Octree::new(0.0, 1).is_err());
    /// assert!(o2v_core::Octree::new(0.16, 7).is_err());
    /// ```
    pub fn new(voxel_size: f32, max_depth: u8) -> Result<Self> {
        if !(voxel_size.is_finite() && voxel_size > 1e-3) {
            return Err(O2vError::invalid(
                "voxel_size",
                format!("expected a finite size > 0.001 m, got {voxel_size}"),
            ));
        }
        if max_depth > 6 {
            return Err(O2vError::invalid(
                "max_depth",
                format!("expected 0..=6, got {max_depth}"),
            ));
        }
        Ok(Octree {
            voxel_size,
            max_depth,
            base_index: KeyMap::default(),
            bases: Vec::new(),
            corner_index: KeyMap::default(),
            corner_keys: Vec::new(),
            nodes: Vec::new(),
            num_leaves: 0,
        })
    }

    /// Rebuild an octree from its parts (used by persistence); checks that the parts are consistent.
    ///
    /// ```
    /// let mut t = o2v_core::Octree::new(1.0, 1).unwrap();
    /// t.allocate_points(&[glam::Vec3::splat(0.5)]);
    /// let copy = o2v_core::Octree::from_parts(1.0, 1, t.bases().to_vec(), t.corner_keys().to_vec(), t.nodes().to_vec());
    /// assert_eq!(copy.unwrap().num_leaves(), 1);
    /// assert!(o2v_core::Octree::from_parts(1.0, 1, t.bases().to_vec(), vec![], t.nodes().to_vec()).is_err());
    /// ```
    pub fn from_parts(
        voxel_size: f32,
        max_depth: u8,
        bases: Vec<BaseVoxel>,
        corner_keys: Vec<IVec3>,
        nodes: Vec<Node>,
    ) -> Result<Self> {
        let mut t = Octree::new(voxel_size, max_depth)?;
        let bad = |m: String| O2vError::Format(m);
        for (i, k) in corner_keys.iter().enumerate() {
            if t.corner_index.insert(*k, i as u32).is_some() {
                return Err(bad(format!("duplicate corner key {k:?}")));
            }
        }
        for (i, b) in bases.iter().enumerate() {
            if t.base_index.insert(b.key, i as u32).is_some() {
                return Err(bad(format!("duplicate base voxel key {:?}", b.key)));
            }
            if b.corners.iter().any(|&c| c as usize >= corner_keys.len()) || b.root as usize >= nodes.len() {
                return Err(bad(format!("base voxel {i} refers to a missing corner or node")));
            }
        }
        for (i, n) in nodes.iter().enumerate() {
            let ok_base = (n.base as usize) < bases.len();
            let ok_parent = n.parent == NO_NODE || (n.parent as usize) < nodes.len();
            let ok_child = n.first_child == NO_NODE || (n.first_child as usize).saturating_add(8) <= nodes.len();
            if !(ok_base && ok_parent && ok_child && n.depth <= max_depth) {
                return Err(bad(format!("node {i} is inconsistent")));
            }
        }
        t.num_leaves = nodes.iter().filter(|n| n.is_leaf()).count();
        t.bases = bases;
        t.corner_keys = corner_keys;
        t.nodes = nodes;
        Ok(t)
    }

    /// Approximate heap bytes held: the node, base voxel and corner arrays plus the two hash indexes (entries and
    /// control bytes at the hash table's capacity).
    ///
    /// ```
    /// let mut t = o2v_core::Octree::new(0.16, 1).unwrap();
    /// let empty = t.memory_bytes();
    /// t.allocate_points(&[glam::Vec3::ZERO]);
    /// assert!(t.memory_bytes() > empty);
    /// ```
    pub fn memory_bytes(&self) -> usize {
        use std::mem::size_of;
        let table = |capacity: usize| capacity * (size_of::<(IVec3, u32)>() + 1) * 8 / 7;
        self.nodes.capacity() * size_of::<Node>()
            + self.bases.capacity() * size_of::<BaseVoxel>()
            + self.corner_keys.capacity() * size_of::<IVec3>()
            + table(self.base_index.capacity())
            + table(self.corner_index.capacity())
    }

    /// Side of a base voxel in meters.
    ///
    /// ```
    /// assert_eq!(o2v_core::Octree::new(0.16, 1).unwrap().voxel_size(), 0.16);
    /// ```
    #[inline]
    pub fn voxel_size(&self) -> f32 {
        self.voxel_size
    }

    /// Maximum number of splits of a base voxel.
    ///
    /// ```
    /// assert_eq!(o2v_core::Octree::new(0.16, 2).unwrap().max_depth(), 2);
    /// ```
    #[inline]
    pub fn max_depth(&self) -> u8 {
        self.max_depth
    }

    /// Number of allocated base voxels.
    ///
    /// ```
    /// let mut t = o2v_core::Octree::new(1.0, 1).unwrap();
    /// t.allocate_points(&[glam::Vec3::splat(0.5), glam::Vec3::splat(0.6), glam::Vec3::splat(1.5)]);
    /// assert_eq!(t.num_base_voxels(), 2);
    /// ```
    #[inline]
    pub fn num_base_voxels(&self) -> usize {
        self.bases.len()
    }

    /// Number of corner ids (shared corners counted once).
    ///
    /// ```
    /// let mut t = o2v_core::Octree::new(1.0, 1).unwrap();
    /// t.allocate_points(&[glam::Vec3::splat(0.5)]);
    /// assert_eq!(t.num_corners(), 8);
    /// ```
    #[inline]
    pub fn num_corners(&self) -> usize {
        self.corner_keys.len()
    }

    /// Number of semantic nodes ever created (leaves and split ones).
    ///
    /// ```
    /// let mut t = o2v_core::Octree::new(1.0, 1).unwrap();
    /// t.allocate_points(&[glam::Vec3::splat(0.5)]);
    /// t.split(0).unwrap();
    /// assert_eq!(t.num_nodes(), 9); // the root keeps its id
    /// ```
    #[inline]
    pub fn num_nodes(&self) -> usize {
        self.nodes.len()
    }

    /// Number of current leaf nodes.
    ///
    /// ```
    /// let mut t = o2v_core::Octree::new(1.0, 1).unwrap();
    /// t.allocate_points(&[glam::Vec3::splat(0.5)]);
    /// t.split(0).unwrap();
    /// assert_eq!(t.num_leaves(), 8);
    /// ```
    #[inline]
    pub fn num_leaves(&self) -> usize {
        self.num_leaves
    }

    /// All base voxels, indexed by base voxel id.
    ///
    /// ```
    /// let mut t = o2v_core::Octree::new(1.0, 1).unwrap();
    /// t.allocate_points(&[glam::Vec3::new(2.5, 0.5, -0.5)]);
    /// assert_eq!(t.bases()[0].key, glam::IVec3::new(2, 0, -1));
    /// ```
    #[inline]
    pub fn bases(&self) -> &[BaseVoxel] {
        &self.bases
    }

    /// All nodes, indexed by node id.
    ///
    /// ```
    /// let mut t = o2v_core::Octree::new(1.0, 1).unwrap();
    /// t.allocate_points(&[glam::Vec3::splat(0.5)]);
    /// assert_eq!((t.nodes()[0].depth, t.nodes()[0].parent), (0, o2v_core::NO_NODE));
    /// ```
    #[inline]
    pub fn nodes(&self) -> &[Node] {
        &self.nodes
    }

    /// Lattice keys of all corners, indexed by corner id (world position = key * voxel_size).
    ///
    /// ```
    /// let mut t = o2v_core::Octree::new(1.0, 1).unwrap();
    /// t.allocate_points(&[glam::Vec3::splat(0.5)]);
    /// assert_eq!(t.corner_keys()[7], glam::IVec3::ONE);
    /// ```
    #[inline]
    pub fn corner_keys(&self) -> &[IVec3] {
        &self.corner_keys
    }

    /// The base voxel id of `key`, if allocated.
    ///
    /// ```
    /// let mut t = o2v_core::Octree::new(1.0, 1).unwrap();
    /// t.allocate_points(&[glam::Vec3::splat(0.5)]);
    /// assert_eq!((t.base_id(glam::IVec3::ZERO), t.base_id(glam::IVec3::ONE)), (Some(0), None));
    /// ```
    #[inline]
    pub fn base_id(&self, key: IVec3) -> Option<u32> {
        self.base_index.get(&key).copied()
    }

    /// The base voxel id that holds `point`, if allocated.
    ///
    /// ```
    /// let mut t = o2v_core::Octree::new(1.0, 1).unwrap();
    /// t.allocate_points(&[glam::Vec3::splat(0.5)]);
    /// assert_eq!(t.base_of_point(glam::Vec3::splat(0.9)), Some(0));
    /// assert_eq!(t.base_of_point(glam::Vec3::splat(1.1)), None);
    /// ```
    #[inline]
    pub fn base_of_point(&self, point: Vec3) -> Option<u32> {
        voxel_key(point, self.voxel_size).and_then(|k| self.base_id(k))
    }

    /// Allocate the base voxel `key` (and its root node and missing corners) if it does not exist; returns its id and
    /// whether it was new.
    ///
    /// ```
    /// let mut t = o2v_core::Octree::new(1.0, 1).unwrap();
    /// assert_eq!(t.allocate_key(glam::IVec3::ZERO), (0, true));
    /// assert_eq!(t.allocate_key(glam::IVec3::ZERO), (0, false));
    /// ```
    pub fn allocate_key(&mut self, key: IVec3) -> (u32, bool) {
        if let Some(&id) = self.base_index.get(&key) {
            return (id, false);
        }
        let id = self.bases.len() as u32;
        let mut corners = [0u32; 8];
        for (i, c) in corners.iter_mut().enumerate() {
            let ck = key + corner_offset(i);
            let next = self.corner_keys.len() as u32;
            *c = *self.corner_index.entry(ck).or_insert(next);
            if *c == next {
                self.corner_keys.push(ck);
            }
        }
        let root = self.nodes.len() as u32;
        self.nodes.push(Node {
            base: id,
            depth: 0,
            coord: key,
            parent: NO_NODE,
            first_child: NO_NODE,
        });
        self.num_leaves += 1;
        self.bases.push(BaseVoxel { key, corners, root });
        self.base_index.insert(key, id);
        (id, true)
    }

    /// Allocate the base voxels that hold `points` (non-finite points are skipped); returns how many were new.
    /// New voxels get ids in the order of their first point.
    ///
    /// ```
    /// let mut t = o2v_core::Octree::new(1.0, 1).unwrap();
    /// assert_eq!(t.allocate_points(&[glam::Vec3::splat(0.5), glam::Vec3::splat(f32::NAN)]), 1);
    /// ```
    pub fn allocate_points(&mut self, points: &[Vec3]) -> usize {
        let s = self.voxel_size;
        let keys: Vec<Option<IVec3>> = points.par_iter().map(|&p| voxel_key(p, s)).collect();
        self.allocate_keys(keys.into_iter().flatten())
    }

    /// Allocate every key of `keys` that is not yet allocated; returns how many were new.
    ///
    /// ```
    /// let mut t = o2v_core::Octree::new(1.0, 1).unwrap();
    /// assert_eq!(t.allocate_keys([glam::IVec3::ZERO, glam::IVec3::X, glam::IVec3::ZERO]), 2);
    /// ```
    pub fn allocate_keys(&mut self, keys: impl IntoIterator<Item = IVec3>) -> usize {
        let mut added = 0;
        for k in keys {
            if !self.base_index.contains_key(&k) {
                self.allocate_key(k);
                added += 1;
            }
        }
        added
    }

    /// The leaf node that holds `point` within base voxel `base` (the point is assumed to lie in it).
    ///
    /// ```
    /// let mut t = o2v_core::Octree::new(1.0, 1).unwrap();
    /// t.allocate_points(&[glam::Vec3::splat(0.5)]);
    /// let kids = t.split(0).unwrap();
    /// assert_eq!(t.leaf_in_base(0, glam::Vec3::splat(0.9)), kids[7]);
    /// ```
    #[inline]
    pub fn leaf_in_base(&self, base: u32, point: Vec3) -> u32 {
        let mut node = self.bases[base as usize].root;
        while !self.nodes[node as usize].is_leaf() {
            node = self.child_containing(node, point);
        }
        node
    }

    /// The child of the split node `node` that holds `point` (the point is assumed to lie in `node`; points on the
    /// far boundary by rounding are clamped into it). [`Octree::leaf_in_base`] takes this step once per level.
    ///
    /// ```
    /// let mut t = o2v_core::Octree::new(1.0, 1).unwrap();
    /// t.allocate_points(&[glam::Vec3::splat(0.5)]);
    /// let kids = t.split(0).unwrap();
    /// assert_eq!(t.child_containing(0, glam::Vec3::new(0.1, 0.9, 0.1)), kids[2]);
    /// ```
    #[inline]
    pub fn child_containing(&self, node: u32, point: Vec3) -> u32 {
        let locator = self.child_locator(node);
        locator.first_child + locator.index(point)
    }

    /// The per-node constants of [`Octree::child_containing`] for the split node `node`, to locate many points.
    ///
    /// ```
    /// let mut t = o2v_core::Octree::new(1.0, 1).unwrap();
    /// t.allocate_points(&[glam::Vec3::splat(0.5)]);
    /// t.split(0).unwrap();
    /// assert_eq!(t.child_locator(0).child_size, 0.5);
    /// ```
    #[inline]
    pub fn child_locator(&self, node: u32) -> ChildLocator {
        let n = &self.nodes[node as usize];
        debug_assert!(!n.is_leaf(), "node {node} has no children");
        ChildLocator {
            child_size: self.voxel_size / (1u32 << (n.depth + 1)) as f32,
            middle: (n.coord * 2 + IVec3::ONE).as_dvec3(),
            first_child: n.first_child,
        }
    }

    /// The leaf node that holds `point`, if its base voxel is allocated.
    ///
    /// ```
    /// let mut t = o2v_core::Octree::new(1.0, 1).unwrap();
    /// t.allocate_points(&[glam::Vec3::splat(0.5)]);
    /// assert_eq!(t.leaf_of_point(glam::Vec3::splat(0.2)), Some(0));
    /// assert_eq!(t.leaf_of_point(glam::Vec3::splat(-0.2)), None);
    /// ```
    #[inline]
    pub fn leaf_of_point(&self, point: Vec3) -> Option<u32> {
        self.base_of_point(point).map(|b| self.leaf_in_base(b, point))
    }

    /// Leaf node ids for many points (`None` where not allocated), in parallel.
    ///
    /// ```
    /// let mut t = o2v_core::Octree::new(1.0, 1).unwrap();
    /// t.allocate_points(&[glam::Vec3::splat(0.5)]);
    /// assert_eq!(t.leaves_of_points(&[glam::Vec3::splat(0.2), glam::Vec3::splat(3.0)]), vec![Some(0), None]);
    /// ```
    pub fn leaves_of_points(&self, points: &[Vec3]) -> Vec<Option<u32>> {
        points.par_iter().map(|&p| self.leaf_of_point(p)).collect()
    }

    /// Split leaf `node` into 8 children; returns their ids (child `i` at offset [`corner_offset`]`(i)`).
    /// Errors when the node is not a leaf or already at `max_depth`.
    ///
    /// ```
    /// let mut t = o2v_core::Octree::new(1.0, 1).unwrap();
    /// t.allocate_points(&[glam::Vec3::splat(0.5)]);
    /// assert_eq!(t.split(0).unwrap(), [1, 2, 3, 4, 5, 6, 7, 8]);
    /// assert!(t.split(0).is_err()); // already split
    /// assert!(t.split(1).is_err()); // at max_depth
    /// ```
    pub fn split(&mut self, node: u32) -> Result<[u32; 8]> {
        let len = self.nodes.len();
        let n = self.nodes.get(node as usize).cloned().ok_or(O2vError::NotFound {
            kind: "node",
            id: node as i64,
            len,
        })?;
        if !n.is_leaf() {
            return Err(O2vError::invalid("node", format!("node {node} is already split")));
        }
        if n.depth >= self.max_depth {
            return Err(O2vError::invalid(
                "node",
                format!("node {node} is at max_depth {}", self.max_depth),
            ));
        }
        let first = len as u32;
        let mut ids = [0u32; 8];
        for (i, id) in ids.iter_mut().enumerate() {
            *id = first + i as u32;
            self.nodes.push(Node {
                base: n.base,
                depth: n.depth + 1,
                coord: n.coord * 2 + corner_offset(i),
                parent: node,
                first_child: NO_NODE,
            });
        }
        self.nodes[node as usize].first_child = first;
        self.num_leaves += 7;
        Ok(ids)
    }

    /// Whether `node` may still be split (is a leaf below `max_depth`).
    ///
    /// ```
    /// let mut t = o2v_core::Octree::new(1.0, 1).unwrap();
    /// t.allocate_points(&[glam::Vec3::splat(0.5)]);
    /// assert!(t.can_split(0) && !t.can_split(1));
    /// ```
    #[inline]
    pub fn can_split(&self, node: u32) -> bool {
        self.nodes
            .get(node as usize)
            .is_some_and(|n| n.is_leaf() && n.depth < self.max_depth)
    }

    /// Ids of all current leaf nodes, ascending.
    ///
    /// ```
    /// let mut t = o2v_core::Octree::new(1.0, 1).unwrap();
    /// t.allocate_points(&[glam::Vec3::splat(0.5)]);
    /// t.split(0).unwrap();
    /// assert_eq!(t.leaf_ids(), (1..=8).collect::<Vec<u32>>());
    /// ```
    pub fn leaf_ids(&self) -> Vec<u32> {
        (0..self.nodes.len() as u32)
            .filter(|&i| self.nodes[i as usize].is_leaf())
            .collect()
    }

    /// Side length of `node` in meters.
    ///
    /// ```
    /// let mut t = o2v_core::Octree::new(1.0, 1).unwrap();
    /// t.allocate_points(&[glam::Vec3::splat(0.5)]);
    /// t.split(0).unwrap();
    /// assert_eq!((t.node_size(0), t.node_size(1)), (1.0, 0.5));
    /// ```
    #[inline]
    pub fn node_size(&self, node: u32) -> f32 {
        self.voxel_size / (1u32 << self.nodes[node as usize].depth) as f32
    }

    /// World-space center of `node`.
    ///
    /// ```
    /// let mut t = o2v_core::Octree::new(1.0, 1).unwrap();
    /// t.allocate_points(&[glam::Vec3::splat(0.5)]);
    /// t.split(0).unwrap();
    /// assert_eq!(t.node_center(1), glam::Vec3::splat(0.25));
    /// ```
    #[inline]
    pub fn node_center(&self, node: u32) -> Vec3 {
        let n = &self.nodes[node as usize];
        let size = self.voxel_size / (1u32 << n.depth) as f32;
        key_origin(n.coord, size) + Vec3::splat(0.5 * size)
    }

    /// World-space center of base voxel `base`.
    ///
    /// ```
    /// let mut t = o2v_core::Octree::new(1.0, 1).unwrap();
    /// t.allocate_points(&[glam::Vec3::new(-0.5, 0.5, 1.5)]);
    /// assert_eq!(t.base_center(0), glam::Vec3::new(-0.5, 0.5, 1.5));
    /// ```
    #[inline]
    pub fn base_center(&self, base: u32) -> Vec3 {
        key_origin(self.bases[base as usize].key, self.voxel_size) + Vec3::splat(0.5 * self.voxel_size)
    }

    /// World-space position of corner `corner`.
    ///
    /// ```
    /// let mut t = o2v_core::Octree::new(0.5, 1).unwrap();
    /// t.allocate_points(&[glam::Vec3::splat(0.1)]);
    /// assert_eq!(t.corner_position(7), glam::Vec3::splat(0.5));
    /// ```
    #[inline]
    pub fn corner_position(&self, corner: u32) -> Vec3 {
        key_origin(self.corner_keys[corner as usize], self.voxel_size)
    }
}
