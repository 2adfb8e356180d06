//! Deterministic maps of different shapes: the saved fixtures under `tests/data/maps/` were written from these by
//! the code of the time (`write_seed_maps` in `tests/codec_fixtures.rs`), and the fuzz runs mutate them.
//! Only public, long-standing API is used (allocate, split, observe, integrate_points, observe_instance_boxes).

use glam::Vec3;
use o2v_core::fusion::MaskObservations;
use o2v_core::retrieval::CandidateBox;
use o2v_core::{FeaturePrecision, MapConfig, VoxelMap};

/// A small deterministic generator (SplitMix64), so the maps need no RNG crate.
pub struct SplitMix(pub u64);

impl SplitMix {
    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
    /// Uniform in `[lo, hi)`.
    pub fn uniform(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * ((self.next_u64() >> 40) as f32 / (1u64 << 24) as f32)
    }
    /// A vector of `n` values uniform in `[-1, 1)`.
    pub fn vector(&mut self, n: usize) -> Vec<f32> {
        (0..n).map(|_| self.uniform(-1.0, 1.0)).collect()
    }
}

/// Empty map with the default (paper) settings: D = 512, f16 rows.
fn empty_default() -> VoxelMap {
    VoxelMap::new(MapConfig::default()).unwrap()
}

/// Base voxels split to two levels, queues on some leaves at two scales (f16), one queue full so it evicts.
fn split_voxels_f16() -> VoxelMap {
    let mut rng = SplitMix(1);
    let mut m = VoxelMap::new(MapConfig {
        feature_dim: 8,
        max_depth: 2,
        num_scales: 2,
        queue_capacity: 3,
        ..MapConfig::default()
    })
    .unwrap();
    let pts: Vec<Vec3> = (0..60)
        .map(|_| Vec3::new(rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(0.0, 0.3)))
        .collect();
    m.octree.allocate_points(&pts);
    let n = m.octree.num_base_voxels() as u32;
    for b in (0..n).step_by(3) {
        let root = m.octree.bases()[b as usize].root;
        let kids = m.split_node(root).unwrap();
        m.split_node(kids[5]).unwrap();
    }
    let leaves = m.octree.leaf_ids();
    for (i, &leaf) in leaves.iter().enumerate().step_by(4) {
        for t in 0..(1 + i % 5) {
            let f = rng.vector(8);
            m.queues
                .observe(leaf, i % 2, &f, rng.uniform(0.5, 4.0), t as u32)
                .unwrap();
        }
    }
    m
}

/// f32 queue rows, three scales, merges and inherited queues after a split.
fn queues_f32() -> VoxelMap {
    let mut rng = SplitMix(2);
    let mut m = VoxelMap::new(MapConfig {
        feature_dim: 16,
        num_scales: 3,
        queue_capacity: 4,
        feature_precision: FeaturePrecision::F32,
        ..MapConfig::default()
    })
    .unwrap();
    let pts: Vec<Vec3> = (0..12).map(|i| Vec3::new(0.17 * i as f32, 0.05, -0.3)).collect();
    m.octree.allocate_points(&pts);
    let base = rng.vector(16);
    for leaf in m.octree.leaf_ids() {
        for s in 0..3 {
            for t in 0..3 {
                let f: Vec<f32> = base.iter().zip(rng.vector(16)).map(|(a, b)| a + 0.2 * b).collect();
                m.queues.observe(leaf, s, &f, 1.0 + t as f32, t).unwrap();
            }
        }
    }
    let root = m.octree.bases()[0].root;
    m.split_node(root).unwrap();
    m
}

/// Points on two planes integrated with masks at three scales (the fusion path: splits and votes), then instances
/// observed from the masks' points (merges and new instances).
fn fused_with_instances() -> VoxelMap {
    let mut rng = SplitMix(3);
    let d = 16;
    let mut m = VoxelMap::new(MapConfig {
        feature_dim: d,
        num_scales: 3,
        split_min_pixels: 2,
        retrieval: o2v_core::RetrievalConfig {
            min_points: 5,
            ..Default::default()
        },
        ..MapConfig::default()
    })
    .unwrap();
    let masks = 4;
    let features: Vec<f32> = (0..masks).flat_map(|_| rng.vector(d)).collect();
    let confidence = [0.9, 0.5, 1.0, 0.7];
    for frame in 0..2u32 {
        let mut pts = Vec::new();
        let mut labels = vec![Vec::new(); 3];
        for i in 0..200 {
            let (x, y) = (rng.uniform(-0.35, 0.35), rng.uniform(-0.35, 0.35));
            let z = if i % 2 == 0 { 1.0 } else { 0.4 + 0.1 * x };
            pts.push(Vec3::new(x, y, z));
            let mask = (if x < 0.05 { 0 } else { 1 }) + if z > 0.7 { 2 } else { 0 };
            labels[0].push(mask);
            labels[1].push(if i % 7 == 0 { -1 } else { mask / 2 });
            labels[2].push(if y < 0.0 { -1 } else { mask });
        }
        let label_maps: Vec<i32> = labels.concat();
        let obs = MaskObservations {
            label_maps: &label_maps,
            features: &features,
            confidence: &confidence,
        };
        m.integrate_points(&pts, &obs, frame).unwrap();
        let boxes: Vec<CandidateBox> = (0..masks)
            .map(|j| {
                let c = Vec3::new(
                    if j % 2 == 0 { -0.3 } else { 0.3 },
                    0.0,
                    if j >= 2 { 1.0 } else { 0.45 },
                );
                CandidateBox {
                    centroid: c + Vec3::splat(0.01 * frame as f32),
                    extent_min: c - Vec3::splat(0.25),
                    extent_max: c + Vec3::splat(0.25),
                    point_count: 50 + 10 * j as u64,
                }
            })
            .collect();
        m.observe_instance_boxes(&features, &confidence, &boxes, frame).unwrap();
    }
    m
}

/// A map with instances only (no voxels), f32 rows, one candidate skipped by `min_points`.
fn instances_only_f32() -> VoxelMap {
    let mut rng = SplitMix(4);
    let d = 4;
    let mut m = VoxelMap::new(MapConfig {
        feature_dim: d,
        feature_precision: FeaturePrecision::F32,
        ..MapConfig::default()
    })
    .unwrap();
    for frame in 0..3u32 {
        let n = 5;
        let features: Vec<f32> = (0..n).flat_map(|_| rng.vector(d)).collect();
        let boxes: Vec<CandidateBox> = (0..n)
            .map(|j| {
                let c = Vec3::new(rng.uniform(-2.0, 2.0), rng.uniform(-2.0, 2.0), rng.uniform(0.0, 3.0));
                CandidateBox {
                    centroid: c,
                    extent_min: c - Vec3::splat(0.1 + 0.05 * j as f32),
                    extent_max: c + Vec3::splat(0.2),
                    point_count: if j == 4 { 3 } else { 20 + (1u64 << (8 * j)) },
                }
            })
            .collect();
        let confidence: Vec<f32> = (0..n).map(|_| rng.uniform(0.0, 1.0)).collect();
        m.observe_instance_boxes(&features, &confidence, &boxes, 10 * frame)
            .unwrap();
    }
    m
}

/// The seed maps, by file stem.
pub fn seed_maps() -> Vec<(&'static str, VoxelMap)> {
    vec![
        ("empty_default", empty_default()),
        ("split_voxels_f16", split_voxels_f16()),
        ("queues_f32", queues_f32()),
        ("fused_with_instances", fused_with_instances()),
        ("instances_only_f32", instances_only_f32()),
    ]
}
