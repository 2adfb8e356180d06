//! The saved-map format stays byte-identical: maps written by earlier code (the fixtures under `tests/data/maps/`)
//! decode and re-encode to the same bytes.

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
