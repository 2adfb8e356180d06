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
