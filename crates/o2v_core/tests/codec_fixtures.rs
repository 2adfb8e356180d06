//! The saved-map format stays byte-identical: maps written by earlier code (the fixtures under `tests/data/maps/`,
//! format version 2) decode and re-encode to the same bytes, and maps of format version 1 (`tests/data/maps_v1/`,
//! written by the code of commit 5785c29 from the same builders) still load, into the same maps.

mod support;

use o2v_core::VoxelMap;
use std::path::PathBuf;

fn maps_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/maps")
}

/// Regenerate the fixtures (only when the format changes on purpose, with a new `FORMAT_VERSION`):
/// `O2V_WRITE_SEED_MAPS=1 cargo test -p o2v_core --test codec_fixtures -- --ignored write_seed_maps`.
#[test]
#[ignore]
fn write_seed_maps() {
    if std::env::var_os("O2V_WRITE_SEED_MAPS").is_none() {
        return;
    }
    std::fs::create_dir_all(maps_dir()).unwrap();
    for (name, map) in support::seed_maps::seed_maps() {
        map.save(&maps_dir().join(format!("{name}.o2vmap"))).unwrap();
    }
}

#[test]
#[ignore]
fn describe_seed_maps() {
    for (name, m) in support::seed_maps::seed_maps() {
        println!(
            "{name}: bases {} nodes {} leaves {} blocks {} instances {} bytes {}",
            m.octree.num_base_voxels(),
            m.octree.num_nodes(),
            m.octree.num_leaves(),
            m.queues.num_blocks(),
            m.instances.len(),
            m.to_bytes().len()
        );
    }
}

#[test]
fn saved_maps_decode_and_reencode_to_the_same_bytes() {
    let mut n = 0;
    for entry in std::fs::read_dir(maps_dir()).unwrap() {
        let path = entry.unwrap().path();
        let bytes = std::fs::read(&path).unwrap();
        let map = VoxelMap::load(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        assert_eq!(map.to_bytes(), bytes, "{} re-encodes differently", path.display());
        n += 1;
    }
    assert!(n >= 5, "expected the five seed maps, found {n}");
}

#[test]
fn version_1_maps_load_into_the_maps_their_builders_make() {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/maps_v1");
    let built: std::collections::BTreeMap<_, _> = support::seed_maps::seed_maps().into_iter().collect();
    let mut n = 0;
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        let bytes = std::fs::read(&path).unwrap();
        assert_eq!(
            bytes[8..12],
            1u32.to_le_bytes(),
            "{} is not a version 1 file",
            path.display()
        );
        let name = path.file_stem().unwrap().to_str().unwrap();
        let map = VoxelMap::load(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let expected = &built[name];
        assert_eq!(map.queues.to_parts(), expected.queues.to_parts(), "{name}: queues");
        assert_eq!(
            map.to_bytes(),
            expected.to_bytes(),
            "{name}: the version 2 encoding differs"
        );
        assert_eq!(map.to_bytes()[8..12], o2v_core::persist::FORMAT_VERSION.to_le_bytes());
        n += 1;
    }
    assert!(n >= 5, "expected the five version 1 seed maps, found {n}");
}

#[test]
fn saved_maps_hold_what_their_builders_made() {
    // the shapes the fuzz seeds are meant to cover (the builders use only long-standing API)
    let load = |name: &str| VoxelMap::load(&maps_dir().join(format!("{name}.o2vmap"))).unwrap();
    let empty = load("empty_default");
    assert_eq!((empty.octree.num_base_voxels(), empty.instances.len()), (0, 0));
    assert_eq!(empty.config, o2v_core::MapConfig::default());
    let split = load("split_voxels_f16");
    assert!(split.octree.num_nodes() > split.octree.num_base_voxels() + 8);
    assert!(split.octree.nodes().iter().any(|n| n.depth == 2));
    assert_eq!(split.config.feature_precision, o2v_core::FeaturePrecision::F16);
    let f32q = load("queues_f32");
    assert_eq!(f32q.config.feature_precision, o2v_core::FeaturePrecision::F32);
    assert!(f32q.queues.num_blocks() > 20);
    let fused = load("fused_with_instances");
    assert!(fused.instances.len() >= 2 && fused.queues.num_blocks() > 0);
    assert!(fused.instances.table().observations.iter().any(|&o| o > 1));
    let inst = load("instances_only_f32");
    assert_eq!(inst.octree.num_base_voxels(), 0);
    assert!(inst.instances.len() >= 10);
    // the builders still make maps the format round-trips
    for (name, map) in support::seed_maps::seed_maps() {
        let bytes = map.to_bytes();
        assert_eq!(VoxelMap::from_bytes(&bytes).unwrap().to_bytes(), bytes, "{name}");
    }
}
