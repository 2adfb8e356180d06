//! Versioned, checksummed binary save/load of the whole map, with atomic writes.
//!
//! File layout (all integers little-endian; primitives in [`crate::codec`]):
//!
//! | bytes | content |
//! |---|---|
//! | 8 | magic `b"O2VMAP\x00\x01"` |
//! | 4 | format version ([`FORMAT_VERSION`] = 2 written; [`OLDEST_FORMAT_VERSION`] = 1 and later read) |
//! | 8 | payload length `n` |
//! | n | payload: the sections `CONF`, `OCTR`, `QUEU`, `INST` in this order (each starts with its 4-byte tag) |
//! | 4 | CRC-32 (IEEE) of the payload |
//!
//! This module frames the file ([`frame`], [`payload`]) and orders the sections; each section is written and read
//! by the type that holds its data (see [`crate::codec`] for the convention). The `CONF` ([`MapConfig`]) and `OCTR`
//! ([`Octree`]) codecs sit here. The versions differ only in `QUEU`: version 2 stores each distinct queue row once
//! and only the entries in use (about 20x smaller on real maps), version 1 the whole arena (see
//! `features::queue_codec`, [`crate::features::FeatureQueues::encode`]).
//!
//! # What a decoder accepts
//!
//! Every value read is checked against what the code that writes maps can produce, so a file with a valid checksum
//! but impossible content (a NaN weight, a node that is its own child) is refused with [`O2vError::Format`] naming
//! the section and the field, instead of loading and misbehaving later. Floats:
//!
//! | section | field | rule |
//! |---|---|---|
//! | `CONF` | every float | finite; then the ranges of [`MapConfig::validate`] (e.g. `0.001 < voxel_size <= 100`, cosines in `[-1, 1]`, `0 <= depth_min < depth_max`, `alpha >= 0`, `distance_eps > 0`) |
//! | `QUEU` | rows (f16 or f32) | finite; a row in use (the first `len` of its block) has norm `<=` [`crate::features::MAX_ROW_NORM`] (a weighted mean of unit vectors); version 2: rows distinct, each used, in first-use order (the one encoding) |
//! | `QUEU` | weights | finite, `>= 0` |
//! | `INST` | features | finite, each row of unit norm within [`crate::retrieval::UNIT_NORM_TOLERANCE`] |
//! | `INST` | weights | finite, `>= 0` |
//! | `INST` | centroids, extent corners | finite, `extent_min <= extent_max` per axis |
//!
//! Integers: base keys inside the grid range ([`crate::key::MAX_GRID_COORD`]), each base's corners at its key's
//! lattice points, roots and children linked both ways with consistent depth, base and coordinates (so every walk
//! down the tree ends), queue slots of existing nodes, instance point counts and observations `>= 1` and
//! `first_frame <= last_frame`.
//!
//! [`VoxelMap::save`] writes to a temporary file in the target's folder, syncs it and renames it over the target, so
//! a crash or a full disk never leaves a half-written map under the target name. [`VoxelMap::load`] rejects files
//! with another magic or version, a wrong length (truncated or trailing bytes), a checksum mismatch or inconsistent
//! content, with [`O2vError::Format`] saying which.

use crate::config::{FeaturePrecision, MapConfig, RetrievalConfig};
use crate::error::{O2vError, Result};
use crate::key::{MAX_GRID_COORD, corner_offset};
use crate::map::VoxelMap;
use crate::octree::{BaseVoxel, NO_NODE, Node, Octree};
use glam::IVec3;
use std::io::Write;
use std::path::Path;

pub use crate::codec::{Decoder, Encoder, crc32};

/// File magic: "O2VMAP", a zero byte and the major layout number.
///
/// ```
/// let file = o2v_core::VoxelMap::new(Default::default()).unwrap().to_bytes();
/// assert_eq!(file[..8], o2v_core::persist::MAGIC);
/// ```
pub const MAGIC: [u8; 8] = *b"O2VMAP\x00\x01";
/// Current format version (the one written). Version 2 stores each distinct queue row once and only the entries in
/// use ([`crate::features::FeatureQueues::encode`]); files of version 1 are still read; other versions are rejected.
///
/// ```
/// let file = o2v_core::VoxelMap::new(Default::default()).unwrap().to_bytes();
/// assert_eq!(file[8..12], o2v_core::persist::FORMAT_VERSION.to_le_bytes());
/// ```
pub const FORMAT_VERSION: u32 = 2;

/// Oldest format version this build reads.
///
/// ```
/// assert!(o2v_core::persist::OLDEST_FORMAT_VERSION <= o2v_core::persist::FORMAT_VERSION);
/// ```
pub const OLDEST_FORMAT_VERSION: u32 = 1;

/// Bytes of the frame around the payload: magic, version, length (20) and the checksum (4).
const HEADER_BYTES: usize = 20;

/// A map file around `payload`: magic, [`FORMAT_VERSION`], the payload length, the payload and its CRC-32.
///
/// ```
/// let file = o2v_core::persist::frame(b"abc");
/// assert_eq!(file.len(), 20 + 3 + 4);
/// assert_eq!(o2v_core::persist::payload(&file).unwrap(), b"abc");
/// ```
pub fn frame(payload: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(payload.len() + HEADER_BYTES + 4);
    out.extend_from_slice(&MAGIC);
    out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
    out.extend_from_slice(&(payload.len() as u64).to_le_bytes());
    out.extend_from_slice(payload);
    out.extend_from_slice(&crc32(payload).to_le_bytes());
    out
}

/// The payload of a map file, after checking its magic, version, length and checksum.
///
/// ```
/// let mut file = o2v_core::persist::frame(b"abc");
/// file[21] ^= 1;
/// assert!(o2v_core::persist::payload(&file).unwrap_err().to_string().contains("checksum"));
/// ```
pub fn payload(bytes: &[u8]) -> Result<&[u8]> {
    versioned_payload(bytes).map(|(_, p)| p)
}

/// The format version and the payload of a map file, after checking its magic, version (one this build reads:
/// [`OLDEST_FORMAT_VERSION`] to [`FORMAT_VERSION`]), length and checksum.
///
/// ```
/// let file = o2v_core::persist::frame(b"abc");
/// assert_eq!(o2v_core::persist::versioned_payload(&file).unwrap(), (o2v_core::persist::FORMAT_VERSION, &b"abc"[..]));
/// let mut future = file.clone();
/// future[8] = 99;
/// let err = o2v_core::persist::versioned_payload(&future).unwrap_err().to_string();
/// assert!(err.contains("version 99 is not supported (this build reads versions 1 to 2)"), "{err}");
/// ```
pub fn versioned_payload(bytes: &[u8]) -> Result<(u32, &[u8])> {
    if bytes.len() < HEADER_BYTES + 4 {
        return Err(O2vError::Format(format!(
            "file is {} bytes, too short for a map header",
            bytes.len()
        )));
    }
    if bytes[..8] != MAGIC {
        return Err(O2vError::Format("not an o2vmap map file (bad magic)".into()));
    }
    let version = u32::from_le_bytes(bytes[8..12].try_into().expect("4 bytes"));
    if !(OLDEST_FORMAT_VERSION..=FORMAT_VERSION).contains(&version) {
        return Err(O2vError::Format(format!(
            "map format version {version} is not supported (this build reads versions {OLDEST_FORMAT_VERSION} to \
             {FORMAT_VERSION})"
        )));
    }
    let n = u64::from_le_bytes(bytes[12..20].try_into().expect("8 bytes"));
    let expected = (HEADER_BYTES as u64 + 4).checked_add(n);
    if expected != Some(bytes.len() as u64) {
        return Err(O2vError::Format(format!(
            "file is {} bytes but its header announces {} (truncated or trailing data)",
            bytes.len(),
            expected.map_or("an impossible size".to_string(), |x| x.to_string())
        )));
    }
    let end = HEADER_BYTES + n as usize;
    let payload = &bytes[HEADER_BYTES..end];
    let stored = u32::from_le_bytes(bytes[end..].try_into().expect("4 bytes"));
    let actual = crc32(payload);
    if stored != actual {
        return Err(O2vError::Format(format!(
            "checksum mismatch (stored {stored:08x}, computed {actual:08x}): the file is corrupt"
        )));
    }
    Ok((version, payload))
}

impl MapConfig {
    /// Write the `CONF` section: every field in declaration order (precision as 0 = f16, 1 = f32).
    ///
    /// ```
    /// let mut e = o2v_core::codec::Encoder::default();
    /// o2v_core::MapConfig::default().encode(&mut e);
    /// let back = o2v_core::MapConfig::decode(&mut o2v_core::codec::Decoder::new(&e.buf)).unwrap();
    /// assert_eq!(back, o2v_core::MapConfig::default());
    /// ```
    pub fn encode(&self, e: &mut Encoder) {
        e.tag(b"CONF");
        e.f32(self.voxel_size);
        e.u8(self.max_depth);
        e.u64(self.feature_dim as u64);
        e.u64(self.num_scales as u64);
        e.u64(self.queue_capacity as u64);
        e.f32(self.merge_threshold);
        e.f32(self.split_threshold);
        e.u32(self.split_min_pixels);
        e.u8(match self.feature_precision {
            FeaturePrecision::F16 => 0,
            FeaturePrecision::F32 => 1,
        });
        e.f32(self.depth_min);
        e.f32(self.depth_max);
        e.f32(self.retrieval.alpha);
        e.f32(self.retrieval.distance_eps);
        e.u32(self.retrieval.min_points);
    }

    /// Read the `CONF` section written by [`MapConfig::encode`]: every float must be finite, then the whole config
    /// must pass [`MapConfig::validate`].
    ///
    /// ```
    /// let mut e = o2v_core::codec::Encoder::default();
    /// o2v_core::MapConfig { depth_max: f32::NAN, ..Default::default() }.encode(&mut e);
    /// let err = o2v_core::MapConfig::decode(&mut o2v_core::codec::Decoder::new(&e.buf)).unwrap_err();
    /// assert!(err.to_string().contains("section CONF, depth_max: NaN is not finite"), "{err}");
    /// ```
    pub fn decode(d: &mut Decoder) -> Result<Self> {
        d.tag(b"CONF")?;
        let c = MapConfig {
            voxel_size: d.finite_f32("voxel_size")?,
            max_depth: d.u8("max_depth")?,
            feature_dim: d.usize("feature_dim")?,
            num_scales: d.usize("num_scales")?,
            queue_capacity: d.usize("queue_capacity")?,
            merge_threshold: d.finite_f32("merge_threshold")?,
            split_threshold: d.finite_f32("split_threshold")?,
            split_min_pixels: d.u32("split_min_pixels")?,
            feature_precision: match d.u8("feature_precision")? {
                0 => FeaturePrecision::F16,
                1 => FeaturePrecision::F32,
                v => return Err(d.error("feature_precision", format!("unknown code {v} (expected 0 or 1)"))),
            },
            depth_min: d.finite_f32("depth_min")?,
            depth_max: d.finite_f32("depth_max")?,
            retrieval: RetrievalConfig {
                alpha: d.finite_f32("retrieval.alpha")?,
                distance_eps: d.finite_f32("retrieval.distance_eps")?,
                min_points: d.u32("retrieval.min_points")?,
            },
            ..MapConfig::default() // the memory budget is a runtime limit, not stored
        };
        c.validate()
            .map_err(|e| d.error("config", format!("the stored config is invalid: {e}")))?;
        Ok(c)
    }
}

/// Integer coordinates as their `u32` bit patterns, 3 per key.
fn flat_keys<'a>(keys: impl Iterator<Item = &'a IVec3>) -> Vec<u32> {
    keys.flat_map(|k| k.to_array().map(|x| x as u32)).collect()
}

fn ivec3s(v: &[u32]) -> Vec<IVec3> {
    v.chunks_exact(3)
        .map(|c| IVec3::new(c[0] as i32, c[1] as i32, c[2] as i32))
        .collect()
}

impl Octree {
    /// Write the `OCTR` section: base keys, corners and roots; corner keys; node bases, depths, coordinates, parents
    /// and first children (each a `u32` slice; coordinates as their bit patterns).
    ///
    /// ```
    /// use o2v_core::{MapConfig, Octree, codec::{Decoder, Encoder}};
    /// let mut t = Octree::new(0.16, 1).unwrap();
    /// t.allocate_points(&[glam::Vec3::splat(0.1)]);
    /// t.split(0).unwrap();
    /// let mut e = Encoder::default();
    /// t.encode(&mut e);
    /// let back = Octree::decode(&mut Decoder::new(&e.buf), &MapConfig::default()).unwrap();
    /// assert_eq!((back.nodes(), back.num_leaves()), (t.nodes(), 8));
    /// ```
    pub fn encode(&self, e: &mut Encoder) {
        e.tag(b"OCTR");
        let bases = self.bases();
        e.u32s(&flat_keys(bases.iter().map(|b| &b.key)));
        e.u32s(&bases.iter().flat_map(|b| b.corners).collect::<Vec<_>>());
        e.u32s(&bases.iter().map(|b| b.root).collect::<Vec<_>>());
        e.u32s(&flat_keys(self.corner_keys().iter()));
        let n = self.nodes();
        e.u32s(&n.iter().map(|x| x.base).collect::<Vec<_>>());
        e.u32s(&n.iter().map(|x| x.depth as u32).collect::<Vec<_>>());
        e.u32s(&flat_keys(n.iter().map(|x| &x.coord)));
        e.u32s(&n.iter().map(|x| x.parent).collect::<Vec<_>>());
        e.u32s(&n.iter().map(|x| x.first_child).collect::<Vec<_>>());
    }

    /// Read the `OCTR` section written by [`Octree::encode`] for a map of settings `config`; checks the lengths and
    /// that the tree is one the octree could have built (see the [module docs](self)).
    ///
    /// ```
    /// use o2v_core::{MapConfig, Octree, codec::{Decoder, Encoder}};
    /// let mut e = Encoder::default();
    /// e.tag(b"OCTR");
    /// e.u32s(&[0, 0, 0]); // one base voxel at key (0, 0, 0)
    /// e.u32s(&[0; 8]); // whose 8 corners are all corner 0: wrong
    /// for _ in 0..7 { e.u32s(&[]); }
    /// let err = Octree::decode(&mut Decoder::new(&e.buf), &MapConfig::default()).unwrap_err();
    /// assert!(err.to_string().starts_with("map file format error: section OCTR"), "{err}");
    /// ```
    pub fn decode(d: &mut Decoder, config: &MapConfig) -> Result<Self> {
        d.tag(b"OCTR")?;
        let keys = d.u32s("base keys")?;
        let corners = d.u32s("base corners")?;
        let roots = d.u32s("base roots")?;
        let nb = roots.len();
        if keys.len() != nb * 3 || corners.len() != nb * 8 {
            return Err(d.error(
                "base voxels",
                format!(
                    "{nb} roots but {} key and {} corner values (expected 3 and 8 per base voxel)",
                    keys.len(),
                    corners.len()
                ),
            ));
        }
        let bases: Vec<BaseVoxel> = (0..nb)
            .map(|i| BaseVoxel {
                key: IVec3::new(keys[3 * i] as i32, keys[3 * i + 1] as i32, keys[3 * i + 2] as i32),
                corners: corners[8 * i..8 * i + 8].try_into().expect("8 corners"),
                root: roots[i],
            })
            .collect();
        let corner_keys = d.u32s("corner keys")?;
        if corner_keys.len() % 3 != 0 {
            return Err(d.error(
                "corner keys",
                format!("{} values, not a multiple of 3", corner_keys.len()),
            ));
        }
        let corner_keys = ivec3s(&corner_keys);
        let nbase = d.u32s("node bases")?;
        let ndepth = d.u32s("node depths")?;
        let ncoord = d.u32s("node coords")?;
        let nparent = d.u32s("node parents")?;
        let nchild = d.u32s("node children")?;
        let nn = nbase.len();
        if ndepth.len() != nn || ncoord.len() != nn * 3 || nparent.len() != nn || nchild.len() != nn {
            return Err(d.error(
                "nodes",
                format!(
                    "{nn} node bases but {} depths, {} coordinate values, {} parents, {} children",
                    ndepth.len(),
                    ncoord.len(),
                    nparent.len(),
                    nchild.len()
                ),
            ));
        }
        let mut nodes = Vec::with_capacity(nn);
        for i in 0..nn {
            let depth = u8::try_from(ndepth[i])
                .map_err(|_| d.error("node depths", format!("node {i} has depth {}", ndepth[i])))?;
            nodes.push(Node {
                base: nbase[i],
                depth,
                coord: IVec3::new(ncoord[3 * i] as i32, ncoord[3 * i + 1] as i32, ncoord[3 * i + 2] as i32),
                parent: nparent[i],
                first_child: nchild[i],
            });
        }
        check_tree(d, config.max_depth, &bases, &corner_keys, &nodes)?;
        Octree::from_parts(config.voxel_size, config.max_depth, bases, corner_keys, nodes).map_err(|e| match e {
            O2vError::Format(m) => d.error("octree", m),
            other => other,
        })
    }
}

/// The structure checks of [`Octree::decode`] (module docs): what `allocate_key` and `split` guarantee.
fn check_tree(d: &Decoder, max_depth: u8, bases: &[BaseVoxel], corner_keys: &[IVec3], nodes: &[Node]) -> Result<()> {
    let limit = MAX_GRID_COORD as i64;
    let in_grid = |k: IVec3| k.to_array().iter().all(|&x| (x as i64).abs() < limit);
    let mut corner_used = vec![false; corner_keys.len()];
    for (i, b) in bases.iter().enumerate() {
        if !in_grid(b.key) {
            return Err(d.error(
                "base keys",
                format!("base voxel {i} has key {:?}, outside the grid range +-{limit}", b.key),
            ));
        }
        for (c, &id) in b.corners.iter().enumerate() {
            let want = b.key + corner_offset(c);
            if corner_keys.get(id as usize) != Some(&want) {
                return Err(d.error(
                    "base corners",
                    format!("corner {c} of base voxel {i} is corner id {id}, which is not the lattice point {want:?}"),
                ));
            }
            corner_used[id as usize] = true;
        }
        let root_ok = nodes
            .get(b.root as usize)
            .is_some_and(|n| n.depth == 0 && n.parent == NO_NODE && n.base as usize == i && n.coord == b.key);
        if !root_ok {
            return Err(d.error(
                "base roots",
                format!(
                    "base voxel {i} names node {} as its root, which is not a depth-0 node of this voxel",
                    b.root
                ),
            ));
        }
    }
    if let Some(c) = corner_used.iter().position(|&u| !u) {
        return Err(d.error("corner keys", format!("corner {c} belongs to no base voxel")));
    }
    for (i, n) in nodes.iter().enumerate() {
        let bad = |field: &str, why: String| Err(d.error(field, format!("node {i} {why}")));
        let Some(base) = bases.get(n.base as usize) else {
            return bad(
                "node bases",
                format!("lies in base voxel {}, which does not exist", n.base),
            );
        };
        if n.depth > max_depth {
            return bad("node depths", format!("has depth {} > max_depth {max_depth}", n.depth));
        }
        if n.parent == NO_NODE {
            if base.root as usize != i {
                return bad(
                    "node parents",
                    "has no parent but is not the root of its base voxel".into(),
                );
            }
        } else {
            let p = n.parent as usize;
            let Some(parent) = nodes.get(p).filter(|_| p < i) else {
                return bad("node parents", format!("names parent {p}, not an earlier node"));
            };
            let first = parent.first_child as usize;
            if parent.first_child == NO_NODE || !(first..first + 8).contains(&i) {
                return bad(
                    "node parents",
                    format!("names parent {p}, which does not list it as a child"),
                );
            }
            let k = i - first;
            let coord = parent.coord.as_i64vec3() * 2 + corner_offset(k).as_i64vec3();
            if !(n.depth == parent.depth + 1 && n.base == parent.base && n.coord.as_i64vec3() == coord) {
                return bad(
                    "node parents",
                    format!(
                        "is child {k} of node {p} but its depth, base voxel or coordinates are not those of that child"
                    ),
                );
            }
        }
        if n.first_child != NO_NODE {
            let first = n.first_child as usize;
            if first <= i || first + 8 > nodes.len() || n.depth >= max_depth {
                return bad(
                    "node children",
                    format!(
                        "has children {first}..{} (of {} nodes, at depth {})",
                        first + 8,
                        nodes.len(),
                        n.depth
                    ),
                );
            }
            if let Some(c) = (first..first + 8).find(|&c| nodes[c].parent as usize != i) {
                return bad(
                    "node children",
                    format!("lists node {c} as a child, whose parent is another node"),
                );
            }
        }
    }
    Ok(())
}

fn with_path(e: std::io::Error, path: &Path) -> std::io::Error {
    std::io::Error::new(e.kind(), format!("{}: {e}", path.display()))
}

impl VoxelMap {
    /// Write the payload of a map file: the sections `CONF`, `OCTR`, `QUEU`, `INST` in order.
    ///
    /// ```
    /// let m = o2v_core::VoxelMap::new(o2v_core::MapConfig::default()).unwrap();
    /// let mut e = o2v_core::codec::Encoder::default();
    /// m.encode_payload(&mut e);
    /// assert_eq!(o2v_core::persist::frame(&e.buf), m.to_bytes());
    /// ```
    pub fn encode_payload(&self, e: &mut Encoder) {
        self.config.encode(e);
        self.octree.encode(e);
        self.queues.encode(e);
        self.instances.encode(e);
    }

    /// Read a payload written by [`VoxelMap::encode_payload`] (no frame); every byte must belong to a section.
    ///
    /// ```
    /// let m = o2v_core::VoxelMap::new(o2v_core::MapConfig::default()).unwrap();
    /// let mut e = o2v_core::codec::Encoder::default();
    /// m.encode_payload(&mut e);
    /// assert_eq!(o2v_core::VoxelMap::decode_payload(&e.buf).unwrap().config, m.config);
    /// e.buf.push(0);
    /// assert!(o2v_core::VoxelMap::decode_payload(&e.buf).is_err());
    /// ```
    pub fn decode_payload(payload: &[u8]) -> Result<Self> {
        VoxelMap::decode_payload_of_version(payload, FORMAT_VERSION)
    }

    /// Read a payload of format `version` (see [`versioned_payload`]); only the `QUEU` section differs between
    /// versions.
    ///
    /// ```
    /// let m = o2v_core::VoxelMap::new(o2v_core::MapConfig::default()).unwrap();
    /// let mut e = o2v_core::codec::Encoder::default();
    /// m.encode_payload(&mut e);
    /// let back = o2v_core::VoxelMap::decode_payload_of_version(&e.buf, o2v_core::persist::FORMAT_VERSION).unwrap();
    /// assert_eq!(back.to_bytes(), m.to_bytes());
    /// ```
    pub fn decode_payload_of_version(payload: &[u8], version: u32) -> Result<Self> {
        let mut d = Decoder::new(payload);
        let config = MapConfig::decode(&mut d)?;
        let octree = Octree::decode(&mut d, &config)?;
        let queues = crate::features::FeatureQueues::decode(&mut d, &config, octree.num_nodes(), version)?;
        let instances = crate::retrieval::RetrievalMap::decode(&mut d, &config)?;
        if !d.is_done() {
            return Err(O2vError::Format(format!(
                "{} unexpected bytes after the last section",
                payload.len() - d.position()
            )));
        }
        Ok(VoxelMap {
            config,
            octree,
            queues,
            instances,
        })
    }

    /// The whole map as bytes in the versioned, checksummed format described in [this module](self).
    ///
    /// ```
    /// let mut m = o2v_core::VoxelMap::new(o2v_core::MapConfig::default()).unwrap();
    /// m.octree.allocate_points(&[glam::Vec3::splat(0.3)]);
    /// let bytes = m.to_bytes();
    /// let back = o2v_core::VoxelMap::from_bytes(&bytes).unwrap();
    /// assert_eq!(back.to_bytes(), bytes);
    /// assert!(o2v_core::VoxelMap::from_bytes(&bytes[..bytes.len() - 1]).is_err());
    /// ```
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut e = Encoder::default();
        self.encode_payload(&mut e);
        frame(&e.buf)
    }

    /// Decode a map written by [`VoxelMap::to_bytes`]; rejects other versions, truncation, corruption and content
    /// the format does not allow (see the [module docs](self)).
    ///
    /// ```
    /// let err = o2v_core::VoxelMap::from_bytes(b"O2VMAP").unwrap_err();
    /// assert!(matches!(err, o2v_core::O2vError::Format(_)));
    /// ```
    pub fn from_bytes(bytes: &[u8]) -> Result<Self> {
        let (version, payload) = versioned_payload(bytes)?;
        VoxelMap::decode_payload_of_version(payload, version)
    }

    /// Save atomically to `path`: write a temporary file next to it, sync, then rename over `path`.
    /// On any error the previous file at `path` (if any) is untouched and the temporary file is removed.
    ///
    /// ```
    /// let path = std::env::temp_dir().join(format!("o2v_doc_save_{}.o2vmap", std::process::id()));
    /// let m = o2v_core::VoxelMap::new(o2v_core::MapConfig::default()).unwrap();
    /// m.save(&path).unwrap();
    /// assert_eq!(std::fs::read(&path).unwrap(), m.to_bytes());
    /// std::fs::remove_file(&path).unwrap();
    /// ```
    pub fn save(&self, path: &Path) -> Result<()> {
        let bytes = self.to_bytes();
        let dir = path
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."));
        let name = path
            .file_name()
            .ok_or_else(|| O2vError::invalid("path", format!("{} has no file name", path.display())))?;
        let tmp = dir.join(format!(
            ".{}.tmp-{}-{}",
            name.to_string_lossy(),
            std::process::id(),
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.subsec_nanos())
                .unwrap_or(0)
        ));
        let result = (|| -> std::io::Result<()> {
            let mut f = std::fs::File::create(&tmp)?;
            f.write_all(&bytes)?;
            f.sync_all()?;
            drop(f);
            std::fs::rename(&tmp, path)?;
            if let Ok(d) = std::fs::File::open(dir) {
                let _ = d.sync_all();
            }
            Ok(())
        })();
        if result.is_err() {
            let _ = std::fs::remove_file(&tmp);
        }
        result.map_err(|e| O2vError::Io(with_path(e, path)))
    }

    /// Load a map saved by [`VoxelMap::save`]; format errors are prefixed with the path.
    ///
    /// ```
    /// let path = std::env::temp_dir().join(format!("o2v_doc_load_{}.o2vmap", std::process::id()));
    /// std::fs::write(&path, b"not a map").unwrap();
    /// let err = o2v_core::VoxelMap::load(&path).unwrap_err().to_string();
    /// assert!(err.contains("o2v_doc_load") && err.contains("too short"), "{err}");
    /// std::fs::remove_file(&path).unwrap();
    /// assert!(matches!(o2v_core::VoxelMap::load(&path), Err(o2v_core::O2vError::Io(_))));
    /// ```
    pub fn load(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| with_path(e, path))?;
        VoxelMap::from_bytes(&bytes).map_err(|e| match e {
            O2vError::Format(m) => O2vError::Format(format!("{}: {m}", path.display())),
            other => other,
        })
    }
}
