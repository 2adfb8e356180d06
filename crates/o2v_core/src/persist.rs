//! Versioned, checksummed binary save/load of the whole map, with atomic writes.
//!
//! File layout (all integers little-endian):
//!
//! | bytes | content |
//! |---|---|
//! | 8 | magic `b"O2VMAP\x00\x01"` |
//! | 4 | format version ([`FORMAT_VERSION`]) |
//! | 8 | payload length `n` |
//! | n | payload: config, octree, feature queues, instances (each section starts with a 4-byte tag) |
//! | 4 | CRC-32 (IEEE) of the payload |
//!
//! [`VoxelMap::save`] writes to a temporary file in the target's folder, syncs it and renames it over the target, so
//! a crash or a full disk never leaves a half-written map under the target name. [`VoxelMap::load`] rejects files
//! with another magic or version, a wrong length (truncated or trailing bytes), a checksum mismatch or inconsistent
//! content, with [`O2vError::Format`] saying which.

use crate::config::{FeaturePrecision, MapConfig, RetrievalConfig};
use crate::error::{O2vError, Result};
use crate::map::VoxelMap;
use crate::octree::{BaseVoxel, Node, Octree};
use glam::IVec3;
use std::io::Write;
use std::path::Path;

/// File magic: "O2VMAP", a zero byte and the major layout number.
pub const MAGIC: [u8; 8] = *b"O2VMAP\x00\x01";
/// Current format version; files of other versions are rejected.
pub const FORMAT_VERSION: u32 = 1;

/// CRC-32 (IEEE 802.3, reflected, polynomial 0xEDB88320) of `data`.
///
/// ```
/// assert_eq!(o2v_core::persist::crc32(b"123456789"), 0xCBF4_3926);
/// ```
pub fn crc32(data: &[u8]) -> u32 {
    static TABLE: std::sync::OnceLock<[[u32; 256]; 8]> = std::sync::OnceLock::new();
    let t = TABLE.get_or_init(|| {
        let mut t = [[0u32; 256]; 8];
        for i in 0..256u32 {
            let mut c = i;
            for _ in 0..8 {
                c = if c & 1 != 0 { 0xEDB8_8320 ^ (c >> 1) } else { c >> 1 };
            }
            t[0][i as usize] = c;
        }
        for i in 0..256 {
            for k in 1..8 {
                let prev = t[k - 1][i];
                t[k][i] = (prev >> 8) ^ t[0][(prev & 0xff) as usize];
            }
        }
        t
    });
    let mut crc = !0u32;
    let mut chunks = data.chunks_exact(8);
    for c in &mut chunks {
        let lo = u32::from_le_bytes([c[0], c[1], c[2], c[3]]) ^ crc;
        let hi = u32::from_le_bytes([c[4], c[5], c[6], c[7]]);
        crc = t[7][(lo & 0xff) as usize]
            ^ t[6][((lo >> 8) & 0xff) as usize]
            ^ t[5][((lo >> 16) & 0xff) as usize]
            ^ t[4][(lo >> 24) as usize]
            ^ t[3][(hi & 0xff) as usize]
            ^ t[2][((hi >> 8) & 0xff) as usize]
            ^ t[1][((hi >> 16) & 0xff) as usize]
            ^ t[0][(hi >> 24) as usize];
    }
    for &b in chunks.remainder() {
        crc = (crc >> 8) ^ t[0][((crc ^ b as u32) & 0xff) as usize];
    }
    !crc
}

/// Little-endian binary encoder used by the sections.
#[derive(Default, Debug)]
pub struct Encoder {
    /// Bytes written so far.
    pub buf: Vec<u8>,
}

impl Encoder {
    /// Append a section tag (4 ASCII bytes).
    pub fn tag(&mut self, t: &[u8; 4]) {
        self.buf.extend_from_slice(t);
    }
    /// Append a `u8`.
    pub fn u8(&mut self, v: u8) {
        self.buf.push(v);
    }
    /// Append a `u32`.
    pub fn u32(&mut self, v: u32) {
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    /// Append a `u64`.
    pub fn u64(&mut self, v: u64) {
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    /// Append an `i32`.
    pub fn i32(&mut self, v: i32) {
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    /// Append an `f32` (bit pattern preserved).
    pub fn f32(&mut self, v: f32) {
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    /// Append a length-prefixed slice of `u32`.
    pub fn u32s(&mut self, v: &[u32]) {
        self.u64(v.len() as u64);
        self.buf.reserve(v.len() * 4);
        for &x in v {
            self.buf.extend_from_slice(&x.to_le_bytes());
        }
    }
    /// Append a length-prefixed slice of `u16` (e.g. f16 bit patterns).
    pub fn u16s(&mut self, v: &[u16]) {
        self.u64(v.len() as u64);
        self.buf.reserve(v.len() * 2);
        for &x in v {
            self.buf.extend_from_slice(&x.to_le_bytes());
        }
    }
    /// Append a length-prefixed slice of `f32` (bit patterns preserved).
    pub fn f32s(&mut self, v: &[f32]) {
        self.u64(v.len() as u64);
        self.buf.reserve(v.len() * 4);
        for &x in v {
            self.buf.extend_from_slice(&x.to_le_bytes());
        }
    }
}

/// Little-endian binary decoder; every read is bounds-checked and fails with [`O2vError::Format`].
#[derive(Debug)]
pub struct Decoder<'a> {
    data: &'a [u8],
    pos: usize,
}

impl<'a> Decoder<'a> {
    /// Decode from `data`.
    pub fn new(data: &'a [u8]) -> Self {
        Decoder { data, pos: 0 }
    }
    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8]> {
        if self.data.len() - self.pos < n {
            return Err(O2vError::Format(format!(
                "unexpected end of data while reading {what} (at byte {} of {})",
                self.pos,
                self.data.len()
            )));
        }
        let s = &self.data[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }
    /// Whether every byte was consumed.
    pub fn is_done(&self) -> bool {
        self.pos == self.data.len()
    }
    /// Expect a section tag.
    pub fn tag(&mut self, t: &[u8; 4]) -> Result<()> {
        let got = self.take(4, "a section tag")?;
        if got != t {
            return Err(O2vError::Format(format!(
                "expected section {:?}, found {:?}",
                String::from_utf8_lossy(t),
                String::from_utf8_lossy(got)
            )));
        }
        Ok(())
    }
    /// Read a `u8`.
    pub fn u8(&mut self, what: &str) -> Result<u8> {
        Ok(self.take(1, what)?[0])
    }
    /// Read a `u32`.
    pub fn u32(&mut self, what: &str) -> Result<u32> {
        Ok(u32::from_le_bytes(self.take(4, what)?.try_into().expect("4 bytes")))
    }
    /// Read a `u64`.
    pub fn u64(&mut self, what: &str) -> Result<u64> {
        Ok(u64::from_le_bytes(self.take(8, what)?.try_into().expect("8 bytes")))
    }
    /// Read an `i32`.
    pub fn i32(&mut self, what: &str) -> Result<i32> {
        Ok(i32::from_le_bytes(self.take(4, what)?.try_into().expect("4 bytes")))
    }
    /// Read an `f32`.
    pub fn f32(&mut self, what: &str) -> Result<f32> {
        Ok(f32::from_le_bytes(self.take(4, what)?.try_into().expect("4 bytes")))
    }
    fn len(&mut self, elem: usize, what: &str) -> Result<usize> {
        let n = self.u64(what)?;
        let left = (self.data.len() - self.pos) as u64;
        if n.checked_mul(elem as u64).is_none_or(|b| b > left) {
            return Err(O2vError::Format(format!(
                "{what}: length {n} exceeds the remaining {left} bytes"
            )));
        }
        Ok(n as usize)
    }
    /// Read a length-prefixed slice of `u32`.
    pub fn u32s(&mut self, what: &str) -> Result<Vec<u32>> {
        let n = self.len(4, what)?;
        let b = self.take(n * 4, what)?;
        Ok(b.chunks_exact(4)
            .map(|c| u32::from_le_bytes(c.try_into().expect("4 bytes")))
            .collect())
    }
    /// Read a length-prefixed slice of `u16`.
    pub fn u16s(&mut self, what: &str) -> Result<Vec<u16>> {
        let n = self.len(2, what)?;
        let b = self.take(n * 2, what)?;
        Ok(b.chunks_exact(2)
            .map(|c| u16::from_le_bytes(c.try_into().expect("2 bytes")))
            .collect())
    }
    /// Read a length-prefixed slice of `f32`.
    pub fn f32s(&mut self, what: &str) -> Result<Vec<f32>> {
        let n = self.len(4, what)?;
        let b = self.take(n * 4, what)?;
        Ok(b.chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
            .collect())
    }
}

fn encode_config(e: &mut Encoder, c: &MapConfig) {
    e.tag(b"CONF");
    e.f32(c.voxel_size);
    e.u8(c.max_depth);
    e.u64(c.feature_dim as u64);
    e.u64(c.num_scales as u64);
    e.u64(c.queue_capacity as u64);
    e.f32(c.merge_threshold);
    e.f32(c.split_threshold);
    e.u32(c.split_min_pixels);
    e.u8(match c.feature_precision {
        FeaturePrecision::F16 => 0,
        FeaturePrecision::F32 => 1,
    });
    e.f32(c.depth_min);
    e.f32(c.depth_max);
    e.f32(c.retrieval.alpha);
    e.f32(c.retrieval.distance_eps);
    e.u32(c.retrieval.min_points);
}

fn decode_config(d: &mut Decoder) -> Result<MapConfig> {
    d.tag(b"CONF")?;
    let c = MapConfig {
        voxel_size: d.f32("voxel_size")?,
        max_depth: d.u8("max_depth")?,
        feature_dim: d.u64("feature_dim")? as usize,
        num_scales: d.u64("num_scales")? as usize,
        queue_capacity: d.u64("queue_capacity")? as usize,
        merge_threshold: d.f32("merge_threshold")?,
        split_threshold: d.f32("split_threshold")?,
        split_min_pixels: d.u32("split_min_pixels")?,
        feature_precision: match d.u8("feature_precision")? {
            0 => FeaturePrecision::F16,
            1 => FeaturePrecision::F32,
            v => return Err(O2vError::Format(format!("unknown feature precision code {v}"))),
        },
        depth_min: d.f32("depth_min")?,
        depth_max: d.f32("depth_max")?,
        retrieval: RetrievalConfig {
            alpha: d.f32("retrieval.alpha")?,
            distance_eps: d.f32("retrieval.distance_eps")?,
            min_points: d.u32("retrieval.min_points")?,
        },
        ..MapConfig::default() // the memory budget is a runtime limit, not stored
    };
    c.validate()
        .map_err(|e| O2vError::Format(format!("stored config is invalid: {e}")))?;
    Ok(c)
}

fn encode_octree(e: &mut Encoder, t: &Octree) {
    e.tag(b"OCTR");
    let keys: Vec<u32> = t
        .bases()
        .iter()
        .flat_map(|b| b.key.to_array().map(|x| x as u32))
        .collect();
    let corners: Vec<u32> = t.bases().iter().flat_map(|b| b.corners).collect();
    let roots: Vec<u32> = t.bases().iter().map(|b| b.root).collect();
    e.u32s(&keys);
    e.u32s(&corners);
    e.u32s(&roots);
    let ck: Vec<u32> = t
        .corner_keys()
        .iter()
        .flat_map(|k| k.to_array().map(|x| x as u32))
        .collect();
    e.u32s(&ck);
    let n = t.nodes();
    e.u32s(&n.iter().map(|x| x.base).collect::<Vec<_>>());
    e.u32s(&n.iter().map(|x| x.depth as u32).collect::<Vec<_>>());
    e.u32s(
        &n.iter()
            .flat_map(|x| x.coord.to_array().map(|c| c as u32))
            .collect::<Vec<_>>(),
    );
    e.u32s(&n.iter().map(|x| x.parent).collect::<Vec<_>>());
    e.u32s(&n.iter().map(|x| x.first_child).collect::<Vec<_>>());
}

fn ivec3s(v: &[u32]) -> Vec<IVec3> {
    v.chunks_exact(3)
        .map(|c| IVec3::new(c[0] as i32, c[1] as i32, c[2] as i32))
        .collect()
}

fn decode_octree(d: &mut Decoder, c: &MapConfig) -> Result<Octree> {
    d.tag(b"OCTR")?;
    let keys = d.u32s("base keys")?;
    let corners = d.u32s("base corners")?;
    let roots = d.u32s("base roots")?;
    let nb = roots.len();
    if keys.len() != nb * 3 || corners.len() != nb * 8 {
        return Err(O2vError::Format("base voxel arrays have inconsistent lengths".into()));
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
        return Err(O2vError::Format(
            "corner key array length is not a multiple of 3".into(),
        ));
    }
    let nbase = d.u32s("node bases")?;
    let ndepth = d.u32s("node depths")?;
    let ncoord = d.u32s("node coords")?;
    let nparent = d.u32s("node parents")?;
    let nchild = d.u32s("node children")?;
    let nn = nbase.len();
    if ndepth.len() != nn || ncoord.len() != nn * 3 || nparent.len() != nn || nchild.len() != nn {
        return Err(O2vError::Format("node arrays have inconsistent lengths".into()));
    }
    let mut nodes = Vec::with_capacity(nn);
    for i in 0..nn {
        let depth =
            u8::try_from(ndepth[i]).map_err(|_| O2vError::Format(format!("node {i} has depth {}", ndepth[i])))?;
        nodes.push(Node {
            base: nbase[i],
            depth,
            coord: IVec3::new(ncoord[3 * i] as i32, ncoord[3 * i + 1] as i32, ncoord[3 * i + 2] as i32),
            parent: nparent[i],
            first_child: nchild[i],
        });
    }
    Octree::from_parts(c.voxel_size, c.max_depth, bases, ivec3s(&corner_keys), nodes)
}

fn with_path(e: std::io::Error, path: &Path) -> std::io::Error {
    std::io::Error::new(e.kind(), format!("{}: {e}", path.display()))
}

impl VoxelMap {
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
        encode_config(&mut e, &self.config);
        encode_octree(&mut e, &self.octree);
        self.queues.encode(&mut e);
        self.instances.encode(&mut e);
        let payload = e.buf;
        let mut out = Vec::with_capacity(payload.len() + 24);
        out.extend_from_slice(&MAGIC);
        out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
        out.extend_from_slice(&(payload.len() as u64).to_le_bytes());
        out.extend_from_slice(&payload);
        out.extend_from_slice(&crc32(&payload).to_le_bytes());
        out
    }

    /// Decode a map written by [`VoxelMap::to_bytes`]; rejects other versions, truncation and corruption.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self> {
        if bytes.len() < 24 {
            return Err(O2vError::Format(format!(
                "file is {} bytes, too short for a map header",
                bytes.len()
            )));
        }
        if bytes[..8] != MAGIC {
            return Err(O2vError::Format("not an o2vmap map file (bad magic)".into()));
        }
        let version = u32::from_le_bytes(bytes[8..12].try_into().expect("4 bytes"));
        if version != FORMAT_VERSION {
            return Err(O2vError::Format(format!(
                "map format version {version} is not supported (this build reads version {FORMAT_VERSION})"
            )));
        }
        let n = u64::from_le_bytes(bytes[12..20].try_into().expect("8 bytes"));
        let expected = 20u64.checked_add(n).and_then(|x| x.checked_add(4));
        if expected != Some(bytes.len() as u64) {
            return Err(O2vError::Format(format!(
                "file is {} bytes but its header announces {} (truncated or trailing data)",
                bytes.len(),
                expected.map_or("an impossible size".to_string(), |x| x.to_string())
            )));
        }
        let payload = &bytes[20..20 + n as usize];
        let stored = u32::from_le_bytes(bytes[20 + n as usize..].try_into().expect("4 bytes"));
        let actual = crc32(payload);
        if stored != actual {
            return Err(O2vError::Format(format!(
                "checksum mismatch (stored {stored:08x}, computed {actual:08x}): the file is corrupt"
            )));
        }
        let mut d = Decoder::new(payload);
        let config = decode_config(&mut d)?;
        let octree = decode_octree(&mut d, &config)?;
        let queues = crate::features::FeatureQueues::decode(&mut d, &config, octree.num_nodes())?;
        let instances = crate::retrieval::RetrievalMap::decode(&mut d, &config)?;
        if !d.is_done() {
            return Err(O2vError::Format("unexpected bytes after the last section".into()));
        }
        Ok(VoxelMap {
            config,
            octree,
            queues,
            instances,
        })
    }

    /// Save atomically to `path`: write a temporary file next to it, sync, then rename over `path`.
    /// On any error the previous file at `path` (if any) is untouched and the temporary file is removed.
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

    /// Load a map saved by [`VoxelMap::save`].
    pub fn load(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| with_path(e, path))?;
        VoxelMap::from_bytes(&bytes).map_err(|e| match e {
            O2vError::Format(m) => O2vError::Format(format!("{}: {m}", path.display())),
            other => other,
        })
    }
}
