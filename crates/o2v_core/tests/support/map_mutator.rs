//! Structure-aware mutation of saved maps for fuzzing the map decoder, and the property every input must keep.
//!
//! A seed map is re-encoded with [`Encoder::recording`], which records the span and kind of every value, so a
//! payload becomes a list of [`Field`]s. A mutation changes one field (a value set to NaN, an id off by one, a slice
//! grown or cut, ...); the payload is then rewritten with correct slice counts (unless the mutation is one that lies
//! about a count), payload length and CRC-32, so the change gets past the frame checks and reaches the section
//! decoders. [`check_map_bytes`] then asserts the property: decoding never panics, a refused input is an
//! `O2vError::Format`, and a map that loads holds no NaN or infinity, re-encodes to the same bytes, and answers
//! queries, lookups, an integration and a save/load without a panic or a non-finite value.
//!
//! Shared by `tests/fuzz_map_decoder.rs` (proptest, stable toolchain) and the cargo-fuzz targets in `fuzz/`
//! (included with `#[path]`).

#![allow(dead_code)]

use glam::Vec3;
use o2v_core::codec::{Encoder, FieldKind};
use o2v_core::fusion::MaskObservations;
use o2v_core::retrieval::CandidateBox;
use o2v_core::{O2vError, VoxelMap};
use std::panic::{AssertUnwindSafe, catch_unwind};

/// The seed maps saved under `tests/data/maps/` (written by the format code of their time), by file stem.
pub const SEED_FILES: [(&str, &[u8]); 5] = [
    ("empty_default", include_bytes!("../data/maps/empty_default.o2vmap")),
    (
        "split_voxels_f16",
        include_bytes!("../data/maps/split_voxels_f16.o2vmap"),
    ),
    ("queues_f32", include_bytes!("../data/maps/queues_f32.o2vmap")),
    (
        "fused_with_instances",
        include_bytes!("../data/maps/fused_with_instances.o2vmap"),
    ),
    (
        "instances_only_f32",
        include_bytes!("../data/maps/instances_only_f32.o2vmap"),
    ),
];

/// One value of a payload: a scalar's bytes, or a slice's elements (without the count prefix).
#[derive(Clone, Debug, PartialEq)]
pub struct Field {
    /// What the encoder wrote.
    pub kind: FieldKind,
    /// Scalar bytes, or the slice's element bytes.
    pub bytes: Vec<u8>,
    /// A count to write instead of the true one (a mutation that lies about a slice length).
    pub count_override: Option<u64>,
}

impl Field {
    /// Bytes per element (the scalar size for a scalar).
    pub fn element_size(&self) -> usize {
        match self.kind {
            FieldKind::Tag | FieldKind::U32 | FieldKind::I32 | FieldKind::F32 => 4,
            FieldKind::U8 => 1,
            FieldKind::U64 => 8,
            k => k.element_size().expect("slice kind"),
        }
    }

    /// Number of elements (1 for a scalar).
    pub fn len(&self) -> usize {
        self.bytes.len() / self.element_size()
    }

    /// Whether this is a length-prefixed slice.
    pub fn is_slice(&self) -> bool {
        self.kind.element_size().is_some()
    }
}

/// A map payload as its fields, in order.
#[derive(Clone, Debug, PartialEq)]
pub struct Model {
    /// The fields of all sections.
    pub fields: Vec<Field>,
}

impl Model {
    /// The fields of `map`'s payload.
    pub fn of_map(map: &VoxelMap) -> Model {
        let mut e = Encoder::recording();
        map.encode_payload(&mut e);
        let fields = e
            .layout()
            .expect("recording encoder")
            .iter()
            .map(|s| {
                let start = if s.kind.element_size().is_some() {
                    s.start + 8
                } else {
                    s.start
                };
                Field {
                    kind: s.kind,
                    bytes: e.buf[start..s.end].to_vec(),
                    count_override: None,
                }
            })
            .collect();
        Model { fields }
    }

    /// The payload bytes (slice counts from the elements unless overridden).
    pub fn payload(&self) -> Vec<u8> {
        let mut out = Vec::new();
        for f in &self.fields {
            if f.is_slice() {
                let n = f.count_override.unwrap_or(f.len() as u64);
                out.extend_from_slice(&n.to_le_bytes());
            }
            out.extend_from_slice(&f.bytes);
        }
        out
    }
}

/// The models of the seed files.
pub fn seed_models() -> Vec<(&'static str, Model)> {
    SEED_FILES
        .iter()
        .map(|(name, bytes)| {
            let map = VoxelMap::from_bytes(bytes).unwrap_or_else(|e| panic!("seed {name} does not load: {e}"));
            (*name, Model::of_map(&map))
        })
        .collect()
}

/// One mutation, as raw numbers (so proptest and libFuzzer bytes drive the same interpretation, see [`apply`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Op {
    /// Which mutation (taken modulo the number of kinds).
    pub kind: u8,
    /// Which field (modulo the field count).
    pub field: u32,
    /// Which element of the field (modulo its length).
    pub index: u32,
    /// The value, bit, delta or choice the mutation uses.
    pub value: u64,
}

impl Op {
    /// Bytes per op when read from fuzzer input by [`Op::parse`].
    pub const BYTES: usize = 17;

    /// Ops from raw fuzzer bytes (17 per op; a short tail is ignored).
    pub fn parse(data: &[u8]) -> Vec<Op> {
        data.chunks_exact(Op::BYTES)
            .map(|c| Op {
                kind: c[0],
                field: u32::from_le_bytes(c[1..5].try_into().unwrap()),
                index: u32::from_le_bytes(c[5..9].try_into().unwrap()),
                value: u64::from_le_bytes(c[9..17].try_into().unwrap()),
            })
            .collect()
    }
}

const F32_VALUES: [f32; 24] = [
    f32::NAN,
    -f32::NAN,
    f32::INFINITY,
    f32::NEG_INFINITY,
    0.0,
    -0.0,
    1.0,
    -1.0,
    0.5,
    2.0,
    f32::MAX,
    -f32::MAX,
    f32::MIN_POSITIVE,
    1e-45,
    1e-30,
    1e30,
    3e38,
    1.000_001,
    0.16,
    12.0,
    100.5,
    0.001,
    1.02,
    1.2,
];
const F16_BITS: [u16; 13] = [
    0x7C00, 0xFC00, 0x7E00, 0x7C01, 0xFE00, 0x0000, 0x8000, 0x3C00, 0xBC00, 0x7BFF, 0x0001, 0x3C01, 0x4000,
];
const U32_VALUES: [u32; 18] = [
    0,
    1,
    2,
    3,
    7,
    8,
    9,
    255,
    256,
    0x7FFF_FFFF,
    0x8000_0000,
    u32::MAX,
    u32::MAX - 1,
    9_999_999,
    10_000_000,
    (-10_000_000i32) as u32,
    (-1i32) as u32,
    65_536,
];
const U64_VALUES: [u64; 10] = [0, 1, 3, 8, 64, 65_536, 65_537, u32::MAX as u64, 1 << 32, u64::MAX];
const TAGS: [&[u8; 4]; 5] = [b"CONF", b"OCTR", b"QUEU", b"INST", b"\0\0\0\0"];

/// Number of mutation kinds [`apply`] knows.
pub const OP_KINDS: u8 = 9;

fn interesting(kind: FieldKind, choice: u64, current: &[u8]) -> Vec<u8> {
    let c = choice as usize;
    match kind {
        FieldKind::F32 | FieldKind::F32s => {
            let cur = f32::from_le_bytes(current.try_into().unwrap());
            let v = match c % (F32_VALUES.len() + 3) {
                i if i < F32_VALUES.len() => F32_VALUES[i],
                i if i == F32_VALUES.len() => cur * 1e20,
                i if i == F32_VALUES.len() + 1 => -cur,
                _ => cur + 1.0,
            };
            v.to_le_bytes().to_vec()
        }
        FieldKind::F16s => F16_BITS[c % F16_BITS.len()].to_le_bytes().to_vec(),
        FieldKind::U32 | FieldKind::U32s | FieldKind::I32 => {
            let cur = u32::from_le_bytes(current.try_into().unwrap());
            let v = match c % (U32_VALUES.len() + 2) {
                i if i < U32_VALUES.len() => U32_VALUES[i],
                i if i == U32_VALUES.len() => cur.wrapping_add(1),
                _ => cur.wrapping_sub(1),
            };
            v.to_le_bytes().to_vec()
        }
        FieldKind::U64 => {
            let cur = u64::from_le_bytes(current.try_into().unwrap());
            let v = match c % (U64_VALUES.len() + 2) {
                i if i < U64_VALUES.len() => U64_VALUES[i],
                i if i == U64_VALUES.len() => cur.wrapping_add(1),
                _ => cur.wrapping_sub(1),
            };
            v.to_le_bytes().to_vec()
        }
        FieldKind::U8 => vec![[0u8, 1, 2, 5, 6, 7, 64, 65, 255][c % 9]],
        FieldKind::Tag => TAGS[c % TAGS.len()].to_vec(),
    }
}

/// Apply `ops` to a copy of `model` and return the framed file (correct payload length and CRC-32; slice counts
/// correct unless an op overrode one). Every op is total: any numbers give some mutation.
pub fn apply(model: &Model, ops: &[Op]) -> Vec<u8> {
    let mut m = model.clone();
    let mut raw_xors: Vec<(u64, u8)> = Vec::new();
    for op in ops {
        if m.fields.is_empty() {
            break;
        }
        let nf = m.fields.len();
        let fi = op.field as usize % nf;
        let size = m.fields[fi].element_size();
        let len = m.fields[fi].len();
        let at = if len == 0 { 0 } else { op.index as usize % len };
        let kind = m.fields[fi].kind;
        match op.kind % OP_KINDS {
            // set one element to an interesting value of its kind
            0 | 1 if len > 0 => {
                let cur = m.fields[fi].bytes[at * size..(at + 1) * size].to_vec();
                let v = interesting(kind, op.value, &cur);
                m.fields[fi].bytes[at * size..(at + 1) * size].copy_from_slice(&v);
            }
            // random bits
            2 if len > 0 => {
                let v = op.value.to_le_bytes();
                m.fields[fi].bytes[at * size..(at + 1) * size].copy_from_slice(&v[..size]);
            }
            // flip one bit
            3 if len > 0 => {
                let bit = (op.value % (8 * size as u64)) as usize;
                m.fields[fi].bytes[at * size + bit / 8] ^= 1 << (bit % 8);
            }
            // remove a run of 1, 2, 3 or 8 elements (a key, a node's coordinates, a block's corners)
            4 if len > 0 => {
                let run = [1, 2, 3, 8][(op.value % 4) as usize].min(len - at);
                m.fields[fi].bytes.drain(at * size..(at + run) * size);
            }
            // duplicate a run of elements in place, or append copies of the last one
            5 if len > 0 && m.fields[fi].is_slice() => {
                let run = [1, 2, 3, 8][(op.value % 4) as usize].min(len - at);
                let chunk = m.fields[fi].bytes[at * size..(at + run) * size].to_vec();
                let pos = if op.value & 4 != 0 {
                    m.fields[fi].bytes.len()
                } else {
                    at * size
                };
                m.fields[fi].bytes.splice(pos..pos, chunk);
            }
            // copy an element from another place of the same field
            6 if len > 1 => {
                let from = (op.value as usize) % len;
                let v = m.fields[fi].bytes[from * size..(from + 1) * size].to_vec();
                m.fields[fi].bytes[at * size..(at + 1) * size].copy_from_slice(&v);
            }
            // lie about a slice count (rare: the count check refuses it before anything is read)
            7 if m.fields[fi].is_slice() => {
                let delta = [1i64, -1, 2, -3, 1 << 40][(op.value % 5) as usize];
                m.fields[fi].count_override = Some((len as i64).wrapping_add(delta) as u64);
            }
            // xor one raw payload byte after the fields are written (desynchronises the following fields)
            8 => raw_xors.push((op.value >> 8, (op.value as u8) | 1)),
            // an op that does not apply to this field (e.g. set on an empty slice): grow the slice from nothing
            _ if m.fields[fi].is_slice() => {
                let v = interesting(kind, op.value, &vec![0u8; size]);
                m.fields[fi].bytes.extend_from_slice(&v);
            }
            _ => {}
        }
    }
    let mut payload = m.payload();
    for (pos, x) in raw_xors {
        if !payload.is_empty() {
            let i = (pos % payload.len() as u64) as usize;
            payload[i] ^= x;
        }
    }
    o2v_core::persist::frame(&payload)
}

/// What became of one input.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Outcome {
    /// Refused with a format error; the label says where (`CONF`, `OCTR`, `QUEU`, `INST`, or `frame`/`payload`).
    Refused(String),
    /// Loaded, and passed every check on the loaded map.
    Loaded,
}

fn label_of(message: &str) -> String {
    for s in ["CONF", "OCTR", "QUEU", "INST"] {
        if message.contains(&format!("section {s}")) || message.contains(&format!("expected section \"{s}\"")) {
            return s.to_string();
        }
    }
    if message.contains("after the last section") {
        "payload".into()
    } else {
        "frame".into()
    }
}

fn panic_text(p: Box<dyn std::any::Any + Send>) -> String {
    p.downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| p.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "a non-string panic".into())
}

/// The first non-finite value of a loaded map, if any.
pub fn first_non_finite(map: &VoxelMap) -> Option<String> {
    let c = &map.config;
    for (name, v) in [
        ("voxel_size", c.voxel_size),
        ("merge_threshold", c.merge_threshold),
        ("split_threshold", c.split_threshold),
        ("depth_min", c.depth_min),
        ("depth_max", c.depth_max),
        ("retrieval.alpha", c.retrieval.alpha),
        ("retrieval.distance_eps", c.retrieval.distance_eps),
    ] {
        if !v.is_finite() {
            return Some(format!("config {name} = {v}"));
        }
    }
    let parts = map.queues.to_parts();
    let rows_ok = match &parts.rows {
        o2v_core::features::FeatureRows::F16(v) => v.iter().all(|x| x.is_finite()),
        o2v_core::features::FeatureRows::F32(v) => v.iter().all(|x| x.is_finite()),
    };
    if !rows_ok {
        return Some("a queue row".into());
    }
    if let Some(w) = parts.weights.iter().find(|w| !w.is_finite()) {
        return Some(format!("a queue weight {w}"));
    }
    let t = map.instances.table();
    if let Some(v) = t.features.iter().chain(&t.weights).find(|v| !v.is_finite()) {
        return Some(format!("an instance feature or weight {v}"));
    }
    let points = t.centroids.iter().chain(&t.extent_min).chain(&t.extent_max);
    if let Some(p) = points.clone().find(|p| !p.is_finite()) {
        return Some(format!("an instance centroid or extent {p:?}"));
    }
    None
}

/// Use a loaded map the way the library does; returns a description of the first non-finite result.
fn exercise(map: &VoxelMap) -> Result<(), String> {
    let d = map.config.feature_dim;
    let text: Vec<f32> = (0..d).map(|i| if i % 3 == 0 { 1.0 } else { -0.5 }).collect();
    let negative: Vec<f32> = (0..d).map(|i| if i % 2 == 0 { 1.0 } else { 0.0 }).collect();
    if let Ok(hits) = map.query_instances(&text, Some(&negative), 5) {
        for h in &hits {
            if let Some(s) = h.scores.iter().find(|s| !s.is_finite()) {
                return Err(format!("query score {s}"));
            }
            if let Some(r) = h.relevancy.iter().find(|r| !r.is_finite()) {
                return Err(format!("query relevancy {r}"));
            }
        }
    }
    let t = &map.octree;
    let centers: Vec<Vec3> = (0..t.num_base_voxels() as u32).map(|b| t.base_center(b)).collect();
    for &p in &centers {
        t.leaf_of_point(p); // walks down the tree: must end
    }
    let lookup = t.trilinear(&centers);
    if let Some(w) = lookup.weights.iter().find(|w| !w.is_finite()) {
        return Err(format!("trilinear weight {w}"));
    }
    for leaf in t.leaf_ids() {
        for s in 0..map.config.num_scales {
            if let Some(f) = map.queues.fused(leaf, s) {
                if f.iter().any(|v| !v.is_finite()) {
                    return Err(format!("fused feature of leaf {leaf} scale {s}"));
                }
            }
        }
    }
    // grow the loaded map: a frame of points at the first voxels with two masks, one instance candidate
    let mut m = map.clone();
    let mut points: Vec<Vec3> = centers.iter().take(4).copied().collect();
    points.push(Vec3::new(0.3, -0.2, 1.0));
    let nodes = m.octree.num_nodes();
    let scales = m.config.num_scales;
    let labels: Vec<i32> = (0..scales * points.len()).map(|i| (i % 2) as i32).collect();
    let features: Vec<f32> = (0..2 * d)
        .map(|i| if i == 0 || i == d + d / 2 { 1.0 } else { 0.0 })
        .collect();
    let masks = MaskObservations {
        label_maps: &labels,
        features: &features,
        confidence: &[1.0, 0.5],
    };
    m.integrate_points(&points, &masks, 1_000)
        .map_err(|e| format!("integrating points into the loaded map failed: {e}"))?;
    if m.octree.num_nodes() < nodes {
        return Err("integration lost nodes".into());
    }
    let candidate = CandidateBox {
        centroid: points[0],
        extent_min: points[0] - Vec3::splat(0.1),
        extent_max: points[0] + Vec3::splat(0.1),
        point_count: 1_000,
    };
    m.observe_instance_boxes(&features[..d], &[1.0], &[candidate], 1_001)
        .map_err(|e| format!("observing an instance on the loaded map failed: {e}"))?;
    // a candidate equal to instance 0 (merges into it unless alpha is huge), with a large weight
    if let Ok(first) = m.instances.instance(0) {
        let feature = first.feature.to_vec();
        let same = CandidateBox {
            centroid: first.centroid,
            extent_min: first.extent_min,
            extent_max: first.extent_max,
            point_count: first.point_count.max(1),
        };
        m.observe_instance_boxes(&feature, &[1e30], &[same], 1_002)
            .map_err(|e| format!("observing instance 0 again failed: {e}"))?;
    }
    // a heavy vote into the first leaf's queues (weights saturate, never overflow)
    if let Some(&leaf) = m.octree.leaf_ids().first() {
        for s in 0..scales {
            m.queues
                .observe(leaf, s, &features[..d], f32::MAX, 1_003)
                .map_err(|e| format!("voting into the loaded map's queues failed: {e}"))?;
        }
    }
    let back = VoxelMap::from_bytes(&m.to_bytes()).map_err(|e| format!("the grown map does not load back: {e}"))?;
    if let Some(v) = first_non_finite(&back) {
        return Err(format!("the grown map holds {v}"));
    }
    Ok(())
}

/// The property of the map decoder on any input: `Ok` with the outcome, or `Err` describing the violation (a
/// panic, a non-format error, a loaded map with a non-finite value or that misbehaves).
pub fn check_map_bytes(bytes: &[u8]) -> Result<Outcome, String> {
    let decoded =
        catch_unwind(|| VoxelMap::from_bytes(bytes)).map_err(|p| format!("decoder panic: {}", panic_text(p)))?;
    let map = match decoded {
        Err(O2vError::Format(m)) => return Ok(Outcome::Refused(label_of(&m))),
        Err(other) => return Err(format!("refused with a non-format error: {other}")),
        Ok(map) => map,
    };
    if let Some(v) = first_non_finite(&map) {
        return Err(format!("loaded a map holding {v}"));
    }
    if map.to_bytes() != bytes {
        return Err("a loaded map does not re-encode to the same bytes".into());
    }
    catch_unwind(AssertUnwindSafe(|| exercise(&map)))
        .map_err(|p| format!("panic on the loaded map: {}", panic_text(p)))??;
    Ok(Outcome::Loaded)
}
