//! Save -> load round trips bit for bit; truncated, corrupt and other-version files are rejected.

use glam::Vec3;
use o2v_core::{MapConfig, O2vError, VoxelMap};
use proptest::prelude::*;

fn sample_map(points: &[Vec3]) -> VoxelMap {
    let mut m = VoxelMap::new(MapConfig {
        feature_dim: 8,
        max_depth: 2,
        ..MapConfig::default()
    })
    .unwrap();
    m.octree.allocate_points(points);
    let n = m.octree.num_base_voxels() as u32;
    for b in (0..n).step_by(3) {
        let root = m.octree.bases()[b as usize].root;
        let kids = m.split_node(root).unwrap();
        m.split_node(kids[5]).unwrap();
    }
    m
}

fn is_format(r: Result<VoxelMap, O2vError>, needle: &str) -> bool {
    matches!(r, Err(O2vError::Format(ref s)) if s.contains(needle))
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(32))]

    #[test]
    fn round_trip_is_bit_exact(raw in prop::collection::vec((-3.0f32..3.0, -3.0f32..3.0, -1.0f32..1.0), 1..300)) {
        let pts: Vec<Vec3> = raw.into_iter().map(|(x, y, z)| Vec3::new(x, y, z)).collect();
        let m = sample_map(&pts);
        let bytes = m.to_bytes();
        let back = VoxelMap::from_bytes(&bytes).unwrap();
        prop_assert_eq!(back.to_bytes(), bytes);
        prop_assert_eq!(back.octree.nodes(), m.octree.nodes());
        prop_assert_eq!(back.octree.bases(), m.octree.bases());
        prop_assert_eq!(back.octree.corner_keys(), m.octree.corner_keys());
        prop_assert_eq!(back.octree.num_leaves(), m.octree.num_leaves());
        prop_assert_eq!(&back.config, &m.config);
        // lookups work on the loaded map (hash maps rebuilt)
        for &p in &pts {
            prop_assert_eq!(back.octree.leaf_of_point(p), m.octree.leaf_of_point(p));
        }
    }

    #[test]
    fn any_flipped_byte_is_detected(pos in 0usize..10_000, bit in 0u8..8) {
        let m = sample_map(&[Vec3::splat(0.1), Vec3::new(1.0, 0.5, 0.2)]);
        let mut bytes = m.to_bytes();
        let i = pos % bytes.len();
        bytes[i] ^= 1 << bit;
        prop_assert!(VoxelMap::from_bytes(&bytes).is_err());
    }
}

#[test]
fn truncation_version_and_trailing_bytes_are_rejected() {
    let m = sample_map(&[Vec3::splat(0.1), Vec3::new(1.0, 0.5, 0.2)]);
    let bytes = m.to_bytes();
    for cut in [0, 5, 23, bytes.len() / 2, bytes.len() - 1] {
        assert!(VoxelMap::from_bytes(&bytes[..cut]).is_err(), "cut at {cut}");
    }
    assert!(is_format(VoxelMap::from_bytes(&bytes[..bytes.len() - 1]), "truncated"));
    let mut longer = bytes.clone();
    longer.push(0);
    assert!(is_format(VoxelMap::from_bytes(&longer), "trailing"));
    let mut other = bytes.clone();
    other[8] = 99;
    assert!(is_format(VoxelMap::from_bytes(&other), "version 99"));
    let mut corrupt = bytes.clone();
    let mid = bytes.len() / 2;
    corrupt[mid] ^= 0xff;
    assert!(is_format(VoxelMap::from_bytes(&corrupt), "checksum"));
    assert!(is_format(
        VoxelMap::from_bytes(b"not a map at all, just some text"),
        "magic"
    ));
}

#[test]
fn save_is_atomic_and_load_round_trips() {
    let dir = std::env::temp_dir().join(format!("o2v_persist_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("map.o2v");
    let m = sample_map(&[Vec3::splat(0.1)]);
    m.save(&path).unwrap();
    let first = std::fs::read(&path).unwrap();
    assert_eq!(VoxelMap::load(&path).unwrap().to_bytes(), first);
    // a failing save (target is a directory) leaves no temp file and the old map intact
    let bad = dir.join("sub");
    std::fs::create_dir_all(&bad).unwrap();
    assert!(m.save(&bad).is_err());
    let leftovers: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().contains(".tmp-"))
        .collect();
    assert!(leftovers.is_empty(), "temporary files left: {leftovers:?}");
    assert_eq!(std::fs::read(&path).unwrap(), first);
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Re-frame `payload` with a correct length and checksum, so only the section decoders can refuse it.
fn framed(payload: &[u8]) -> Vec<u8> {
    o2v_core::persist::frame(payload)
}

/// The payload of `m` with the `index`-th f32 written by the encoder inside `section` replaced by `value`.
fn with_float(m: &VoxelMap, section: &[u8; 4], field: usize, element: usize, value: f32) -> Vec<u8> {
    use o2v_core::codec::{Encoder, FieldKind};
    let mut e = Encoder::recording();
    m.encode_payload(&mut e);
    let spans = e.layout().unwrap().to_vec();
    let tag = spans
        .iter()
        .position(|s| s.kind == FieldKind::Tag && &e.buf[s.start..s.end] == section)
        .unwrap();
    let s = spans[tag + 1 + field];
    let at = match s.kind {
        FieldKind::F32 => s.start,
        FieldKind::F32s => s.start + 8 + 4 * element,
        k => panic!("field {field} of {section:?} is {k:?}, not f32"),
    };
    let mut payload = e.buf.clone();
    payload[at..at + 4].copy_from_slice(&value.to_le_bytes());
    framed(&payload)
}

fn format_message(bytes: &[u8]) -> String {
    match VoxelMap::from_bytes(bytes) {
        Err(O2vError::Format(m)) => m,
        Err(e) => panic!("not a format error: {e}"),
        Ok(_) => panic!("the map loaded"),
    }
}

fn map_with_instances() -> VoxelMap {
    let mut m = VoxelMap::new(MapConfig {
        feature_dim: 2,
        ..MapConfig::default()
    })
    .unwrap();
    let pts = vec![Vec3::ONE; 30];
    m.observe_instances(&[0.6, 0.8], &[0.5], &[0, 30], &pts, 4).unwrap();
    m
}

#[test]
fn nan_in_an_instance_record_with_a_valid_checksum_is_refused() {
    // issue 17: such files loaded and queries returned NaN scores
    let m = map_with_instances();
    // INST fields after the tag: 0 count, 1 features, 2 weights, 3 centroids, 4 extent_min, 5 extent_max
    for (field, name) in [
        (1, "features"),
        (2, "weights"),
        (3, "centroids"),
        (4, "extent_min"),
        (5, "extent_max"),
    ] {
        for v in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            let msg = format_message(&with_float(&m, b"INST", field, 0, v));
            assert!(msg.contains(&format!("section INST, {name}: {name}[0] = ")), "{msg}");
            assert!(msg.contains("expected finite"), "{msg}");
        }
    }
}

#[test]
fn out_of_range_floats_are_refused_naming_the_field() {
    let m = map_with_instances();
    let cases: [(&[u8; 4], usize, usize, f32, &str); 6] = [
        (b"INST", 1, 0, 0.1, "features: instance 0 has a feature of norm"),
        (
            b"INST",
            2,
            0,
            -1.0,
            "weights: weights[0] = -1 (expected finite and >= 0)",
        ),
        (b"INST", 4, 0, 5.0, "extent: instance 0 has extent_min"),
        (b"CONF", 0, 0, -0.16, "voxel_size"),
        (b"CONF", 0, 0, f32::NAN, "section CONF, voxel_size: NaN is not finite"),
        (
            b"CONF",
            10,
            0,
            f32::INFINITY,
            "section CONF, depth_max: inf is not finite",
        ),
    ];
    for (section, field, element, v, needle) in cases {
        let msg = format_message(&with_float(&m, section, field, element, v));
        assert!(msg.contains(needle), "{needle:?} not in {msg:?}");
    }
    // queue weights and rows
    let mut q = VoxelMap::new(MapConfig {
        feature_dim: 2,
        feature_precision: o2v_core::FeaturePrecision::F32,
        ..MapConfig::default()
    })
    .unwrap();
    q.octree.allocate_points(&[Vec3::splat(0.1)]);
    q.queues.observe(0, 0, &[1.0, 0.0], 2.0, 0).unwrap();
    // QUEU fields after the tag: 0 precision, 1 rows, 2 slots, 3 lengths, 4 entry rows, 5 weights, 6 last-seen
    let msg = format_message(&with_float(&q, b"QUEU", 5, 0, -2.0));
    assert!(msg.contains("section QUEU, weights: weights[0] = -2"), "{msg}");
    let msg = format_message(&with_float(&q, b"QUEU", 1, 0, 3.0));
    assert!(
        msg.contains("section QUEU, rows: entry 0 of block 0 has norm 3"),
        "{msg}"
    );
    let msg = format_message(&with_float(&q, b"QUEU", 1, 1, f32::NAN));
    assert!(msg.contains("section QUEU, rows: rows[1] = NaN"), "{msg}");
    // format version 2 stores only the rows in use: one row of D = 2 values for this block of 4 rows
    let mut e = o2v_core::codec::Encoder::recording();
    q.encode_payload(&mut e);
    let spans = e.layout().unwrap().to_vec();
    let tag = spans
        .iter()
        .position(|s| s.kind == o2v_core::codec::FieldKind::Tag && &e.buf[s.start..s.end] == b"QUEU")
        .unwrap();
    let rows = spans[tag + 2];
    assert_eq!(rows.end - rows.start, 8 + 2 * 4);
}

#[test]
fn overflowing_weights_saturate_so_the_map_still_loads() {
    use o2v_core::fusion::MaskObservations;
    use o2v_core::retrieval::CandidateBox;
    let mut m = VoxelMap::new(MapConfig {
        feature_dim: 2,
        num_scales: 1,
        ..MapConfig::default()
    })
    .unwrap();
    let pts = vec![Vec3::splat(0.05); 50];
    let labels = vec![0; 50];
    for frame in 0..2 {
        let masks = MaskObservations {
            label_maps: &labels,
            features: &[0.6, 0.8],
            confidence: &[3e38], // 50 pixels x 3e38 overflows f32
        };
        m.integrate_points(&pts, &masks, frame).unwrap();
        let b = CandidateBox {
            centroid: Vec3::ZERO,
            extent_min: Vec3::splat(-1.0),
            extent_max: Vec3::ONE,
            point_count: 1 << 40,
        };
        m.observe_instance_boxes(&[0.6, 0.8], &[3e38], &[b], frame).unwrap();
    }
    let back = VoxelMap::from_bytes(&m.to_bytes()).expect("a map the code built must load");
    let entries = back.queues.entries(0, 0);
    assert_eq!(entries.weights, vec![f32::MAX]);
    assert!(entries.features.iter().all(|v| v.is_finite()));
    assert!((entries.features[0] - 0.6).abs() < 1e-3 && (entries.features[1] - 0.8).abs() < 1e-3);
    assert_eq!(back.instances.table().weights, vec![f32::MAX]);
    assert_eq!(back.instances.len(), 1);
}

#[test]
fn an_infinite_depth_max_is_refused_when_the_map_is_made() {
    // a map that could be made but not loaded back would lose its data at the first save
    let config = MapConfig {
        depth_max: f32::INFINITY,
        ..MapConfig::default()
    };
    let err = VoxelMap::new(config).unwrap_err().to_string();
    assert!(err.contains("depth_min/depth_max") && err.contains("inf"), "{err}");
}

/// Node links that the octree could never have built, each with a correct checksum.
#[test]
fn an_inconsistent_octree_is_refused_without_hanging() {
    use o2v_core::codec::{Encoder, FieldKind};
    let m = sample_map(&[Vec3::splat(0.1), Vec3::new(1.0, 0.5, 0.2)]);
    let mut e = Encoder::recording();
    m.encode_payload(&mut e);
    let spans = e.layout().unwrap().to_vec();
    let octr = spans
        .iter()
        .position(|s| s.kind == FieldKind::Tag && &e.buf[s.start..s.end] == b"OCTR")
        .unwrap();
    // OCTR fields: 0 base keys, 1 base corners, 2 base roots, 3 corner keys, 4 node bases, 5 node depths,
    // 6 node coords, 7 node parents, 8 node children
    let set = |field: usize, element: usize, value: u32| {
        let s = spans[octr + 1 + field];
        let at = s.start + 8 + 4 * element;
        let mut payload = e.buf.clone();
        payload[at..at + 4].copy_from_slice(&value.to_le_bytes());
        framed(&payload)
    };
    let root = m.octree.bases()[0].root as usize;
    let first = m.octree.nodes()[root].first_child;
    assert_ne!(first, o2v_core::NO_NODE, "the sample map splits base voxel 0");
    let cases = [
        (set(8, root, root as u32), "node children"), // a node that is its own first child
        (set(7, first as usize, first + 1), "node children"), // a child naming a sibling as parent
        (set(6, first as usize * 3, 12345), "node parents"), // a child at the wrong coordinates
        (set(5, first as usize, 0), "node parents"),  // a child at depth 0
        (set(2, 0, first), "base roots"),             // a base whose root is a child node
        (set(1, 3, 0), "base corners"),               // a corner at the wrong lattice point
        (set(0, 0, 20_000_000), "base"),              // a key beyond the grid range
        (set(8, first as usize, 0), "node children"), // a leaf pointing back at node 0
    ];
    for (bytes, needle) in cases {
        let msg = format_message(&bytes);
        assert!(
            msg.contains("section OCTR") && msg.contains(needle),
            "{needle:?} not in {msg:?}"
        );
    }
}

#[test]
fn the_old_encoder_names_still_work() {
    // `persist::{Encoder, Decoder, crc32}` are the codec's, re-exported for existing callers
    let mut e = o2v_core::persist::Encoder::default();
    e.u32(5);
    assert_eq!(o2v_core::persist::Decoder::new(&e.buf).u32("x").unwrap(), 5);
    assert_eq!(
        o2v_core::persist::crc32(b"123456789"),
        o2v_core::codec::crc32(b"123456789")
    );
}

#[test]
fn counters_loaded_at_their_limits_saturate_when_merged() {
    use o2v_core::codec::{Encoder, FieldKind};
    use o2v_core::retrieval::CandidateBox;
    let m = map_with_instances();
    let mut e = Encoder::recording();
    m.encode_payload(&mut e);
    let spans = e.layout().unwrap().to_vec();
    let inst = spans
        .iter()
        .position(|s| s.kind == FieldKind::Tag && &e.buf[s.start..s.end] == b"INST")
        .unwrap();
    // INST fields after the tag: 6 point counts as (low, high) u32 pairs, 9 observations
    let mut payload = e.buf.clone();
    for (field, words) in [(6, vec![u32::MAX, u32::MAX]), (9, vec![u32::MAX])] {
        let start = spans[inst + 1 + field].start + 8;
        for (k, w) in words.iter().enumerate() {
            payload[start + 4 * k..start + 4 * k + 4].copy_from_slice(&w.to_le_bytes());
        }
    }
    let mut loaded = VoxelMap::from_bytes(&framed(&payload)).unwrap();
    let first = loaded.instances.instance(0).unwrap();
    let again = CandidateBox {
        centroid: first.centroid,
        extent_min: first.extent_min,
        extent_max: first.extent_max,
        point_count: 30,
    };
    let feature = first.feature.to_vec();
    let out = loaded.observe_instance_boxes(&feature, &[1.0], &[again], 5).unwrap();
    assert!(out[0].merged());
    let t = loaded.instances.table();
    assert_eq!((t.point_counts[0], t.observations[0]), (u64::MAX, u32::MAX));
    assert!(VoxelMap::from_bytes(&loaded.to_bytes()).is_ok());
}
