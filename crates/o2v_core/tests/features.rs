//! Feature queues: the voting rule's closed form, eviction, batching, inheritance, lazy allocation.

use o2v_core::features::{FeatureQueues, Vote};
use o2v_core::{FeaturePrecision, MapConfig, VoxelMap};
use proptest::prelude::*;

fn config(dim: usize, q: usize, merge: f32, precision: FeaturePrecision) -> MapConfig {
    MapConfig {
        feature_dim: dim,
        num_scales: 2,
        queue_capacity: q,
        merge_threshold: merge,
        feature_precision: precision,
        ..Default::default()
    }
}

fn unit(v: &[f32]) -> Vec<f64> {
    let n: f64 = v.iter().map(|&x| (x as f64) * (x as f64)).sum::<f64>().sqrt();
    v.iter().map(|&x| x as f64 / n).collect()
}

fn basis(dim: usize, i: usize) -> Vec<f32> {
    let mut v = vec![0.0; dim];
    v[i] = 1.0;
    v
}

fn vec_strategy(dim: usize) -> impl Strategy<Value = Vec<f32>> {
    prop::collection::vec(-1.0f32..1.0, dim).prop_filter("non-zero", |v| v.iter().map(|x| x * x).sum::<f32>() > 0.01)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    /// With merge_threshold = -1 every observation merges into one entry, which must hold exactly
    /// M = sum k_i f^_i / sum k_i and K = sum k_i; the fused feature is normalise(sum k_i f^_i).
    #[test]
    fn merged_entry_is_the_weighted_mean(
        obs in prop::collection::vec((vec_strategy(8), 0.01f32..10.0), 1..12),
        f16 in any::<bool>(),
    ) {
        let precision = if f16 { FeaturePrecision::F16 } else { FeaturePrecision::F32 };
        let tol = if f16 { 3e-3 } else { 1e-5 };
        let mut q = FeatureQueues::new(&config(8, 3, -1.0, precision));
        let mut sum = [0f64; 8];
        let mut total = 0f64;
        for (i, (f, k)) in obs.iter().enumerate() {
            q.observe(7, 1, f, *k, i as u32).unwrap();
            for (s, x) in sum.iter_mut().zip(unit(f)) {
                *s += *k as f64 * x;
            }
            total += *k as f64;
        }
        let e = q.entries(7, 1);
        prop_assert_eq!(e.weights.len(), 1);
        prop_assert!((e.weights[0] as f64 - total).abs() <= 1e-5 * total);
        prop_assert_eq!(e.last_seen[0], obs.len() as u32 - 1);
        for (m, s) in e.features.iter().zip(sum) {
            prop_assert!((*m as f64 - s / total).abs() < tol, "{} vs {}", m, s / total);
        }
        let n = sum.iter().map(|x| x * x).sum::<f64>().sqrt();
        if n > 1e-3 * total {
            let fused = q.fused(7, 1).unwrap();
            for (a, s) in fused.iter().zip(sum) {
                prop_assert!((*a as f64 - s / n).abs() < 20.0 * tol * total / n);
            }
        }
        prop_assert_eq!(q.num_blocks(), 1);
        prop_assert!(q.entries(7, 0).weights.is_empty());
    }

    /// A batch of votes (parallel path) equals the same votes observed one by one.
    #[test]
    fn batch_equals_sequential(
        obs in prop::collection::vec((0u32..4, 0u32..2, 0usize..6, 0.0f32..5.0), 0..40),
        feats in prop::collection::vec(vec_strategy(6), 6),
    ) {
        let cfg = config(6, 3, 0.5, FeaturePrecision::F32);
        let mut sorted = obs.clone();
        sorted.sort_by_key(|o| (o.0, o.1));
        let unit_feats: Vec<f32> = feats.iter().flat_map(|f| unit(f).into_iter().map(|x| x as f32)).collect();
        let votes: Vec<Vote> = sorted.iter().map(|&(node, scale, f, k)| Vote { node, scale, feature: f as u32, k }).collect();
        let mut batch = FeatureQueues::new(&cfg);
        batch.apply_votes(&votes, &unit_feats, 3);
        let mut seq = FeatureQueues::new(&cfg);
        for v in &votes {
            let f = &unit_feats[v.feature as usize * 6..][..6];
            seq.observe(v.node, v.scale as usize, f, v.k, 3).unwrap();
        }
        for node in 0..4 {
            for s in 0..2 {
                let (a, b) = (batch.entries(node, s), seq.entries(node, s));
                prop_assert_eq!(&a.weights, &b.weights);
                for (x, y) in a.features.iter().zip(&b.features) {
                    prop_assert!((x - y).abs() < 1e-6);
                }
            }
        }
    }
}

#[test]
fn opens_entries_and_evicts_the_lowest_weight() {
    let mut q = FeatureQueues::new(&config(4, 2, 0.9, FeaturePrecision::F32));
    q.observe(0, 0, &basis(4, 0), 5.0, 0).unwrap();
    q.observe(0, 0, &basis(4, 1), 1.0, 1).unwrap();
    assert_eq!(q.entries(0, 0).weights, vec![5.0, 1.0]);
    q.observe(0, 0, &basis(4, 2), 3.0, 2).unwrap(); // full: replaces entry 1 (K = 1)
    let e = q.entries(0, 0);
    assert_eq!(e.weights, vec![5.0, 3.0]);
    assert_eq!(e.last_seen, vec![0, 2]);
    assert_eq!(&e.features[4..], &basis(4, 2)[..]);
    q.observe(0, 0, &basis(4, 3), 10.0, 3).unwrap(); // replaces entry 1 again (K = 3 < 5)
    assert_eq!(q.entries(0, 0).weights, vec![5.0, 10.0]);
    q.observe(0, 0, &[2.0, 0.0, 0.0, 0.1], 1.0, 4).unwrap(); // cosine 0.9988 with entry 0: merges
    let e = q.entries(0, 0);
    assert_eq!(e.weights, vec![6.0, 10.0]);
    assert_eq!(e.last_seen, vec![4, 3]);
    let (strong, k) = q.strongest(0, 0).unwrap();
    assert_eq!(k, 10.0);
    assert!((strong[3] - 1.0).abs() < 1e-6);
}

#[test]
fn merges_into_the_most_similar_entry() {
    let mut q = FeatureQueues::new(&config(3, 4, 0.5, FeaturePrecision::F32));
    q.observe(2, 0, &[1.0, 0.0, 0.0], 1.0, 0).unwrap();
    q.observe(2, 0, &[0.0, 1.0, 0.0], 1.0, 0).unwrap();
    // cosine 0.6 with entry 0, 0.8 with entry 1: merges into entry 1
    q.observe(2, 0, &[0.6, 0.8, 0.0], 2.0, 1).unwrap();
    let e = q.entries(2, 0);
    assert_eq!(e.weights, vec![1.0, 3.0]);
    let m = &e.features[3..6];
    assert!((m[0] - 0.4).abs() < 1e-6 && (m[1] - (1.0 + 1.6) / 3.0).abs() < 1e-6);
}

#[test]
fn zero_weight_is_ignored_and_bad_input_is_rejected() {
    let mut q = FeatureQueues::new(&config(3, 2, 0.5, FeaturePrecision::F16));
    q.observe(0, 0, &[1.0, 0.0, 0.0], 0.0, 0).unwrap();
    assert_eq!(q.num_blocks(), 0);
    assert!(q.observe(0, 2, &[1.0, 0.0, 0.0], 1.0, 0).is_err());
    assert!(q.observe(0, 0, &[1.0, 0.0], 1.0, 0).is_err());
    assert!(q.observe(0, 0, &[0.0, 0.0, 0.0], 1.0, 0).is_err());
    assert!(q.observe(0, 0, &[f32::NAN, 0.0, 0.0], 1.0, 0).is_err());
    assert!(q.observe(0, 0, &[1.0, 0.0, 0.0], -1.0, 0).is_err());
    assert!(q.fused(0, 0).is_none() && q.strongest(0, 0).is_none());
}

#[test]
fn lazy_blocks_and_parts_round_trip() {
    let cfg = config(16, 4, 0.8, FeaturePrecision::F16);
    let mut q = FeatureQueues::new(&cfg);
    q.observe(1000, 1, &basis(16, 3), 1.0, 0).unwrap();
    q.observe(3, 0, &basis(16, 4), 2.0, 1).unwrap();
    assert_eq!(q.num_blocks(), 2);
    assert_eq!(q.len_of(1000, 1), 1);
    assert_eq!(q.len_of(1000, 0), 0);
    // two blocks of 4 x 16 f16 rows; the slot table is the only per-node cost
    assert!(q.memory_bytes() < 2 * (4 * 16 * 2 + 4 * 8 + 1) + 4 * 2 * 1600);
    let back = FeatureQueues::from_parts(&cfg, q.to_parts()).unwrap();
    assert_eq!(back.entries(1000, 1), q.entries(1000, 1));
    let mut bad = q.to_parts();
    bad.lens.push(0);
    assert!(FeatureQueues::from_parts(&cfg, bad).is_err());
    let f32cfg = MapConfig {
        feature_precision: FeaturePrecision::F32,
        ..cfg
    };
    assert!(FeatureQueues::from_parts(&f32cfg, q.to_parts()).is_err());
}

#[test]
fn children_inherit_the_parent_queues() {
    let mut map = VoxelMap::new(config(4, 3, 0.8, FeaturePrecision::F32)).unwrap();
    map.octree.allocate_points(&[glam::Vec3::splat(0.01)]);
    map.queues.observe(0, 1, &basis(4, 0), 2.0, 0).unwrap();
    map.queues.observe(0, 1, &basis(4, 1), 1.0, 1).unwrap();
    let children = map.split_node(0).unwrap();
    for c in children {
        assert_eq!(map.queues.entries(c, 1), map.queues.entries(0, 1));
        assert_eq!(map.queues.len_of(c, 0), 0);
    }
    // the copies are independent
    map.queues.observe(children[0], 1, &basis(4, 2), 1.0, 2).unwrap();
    assert_eq!(map.queues.len_of(children[0], 1), 3);
    assert_eq!(map.queues.len_of(children[1], 1), 2);
}

#[test]
fn queues_survive_save_and_load_bit_for_bit() {
    for precision in [FeaturePrecision::F16, FeaturePrecision::F32] {
        let mut map = VoxelMap::new(config(4, 3, 0.8, precision)).unwrap();
        map.octree
            .allocate_points(&[glam::Vec3::splat(0.01), glam::Vec3::splat(1.0)]);
        map.queues.observe(0, 1, &[0.3, 0.1, 0.0, 0.2], 2.0, 4).unwrap();
        map.queues.observe(0, 1, &[0.3, 0.2, 0.0, 0.2], 1.0, 5).unwrap();
        map.queues.observe(1, 0, &basis(4, 2), 1.5, 6).unwrap();
        let bytes = map.to_bytes();
        let back = VoxelMap::from_bytes(&bytes).unwrap();
        assert_eq!(back.queues.to_parts(), map.queues.to_parts());
        assert_eq!(back.to_bytes(), bytes);
    }
}

#[test]
fn slot_table_stays_whole_nodes_and_round_trips() {
    // regression: growing the slot table by 3/2 left a length that is not a multiple of num_scales (3), so
    // from_parts rejected the saved map ("queue arena sizes do not match the block count")
    let cfg = MapConfig {
        feature_dim: 4,
        num_scales: 3,
        queue_capacity: 2,
        ..Default::default()
    };
    let mut q = FeatureQueues::new(&cfg);
    let f = [1.0, 0.0, 0.0, 0.0];
    for node in (0u32..12).chain([30, 31, 70]) {
        q.observe(node, 2, &f, 1.0, 0).unwrap();
        let parts = q.to_parts();
        assert_eq!(
            parts.slots.len() % 3,
            0,
            "slot table of {} entries after node {node}",
            parts.slots.len()
        );
        let back = FeatureQueues::from_parts(&cfg, parts.clone()).unwrap();
        assert_eq!(back.to_parts(), parts);
    }
}

/// Rounding lifts a merged row's norm above 1 only a little, far below the decoder's bound `MAX_ROW_NORM`.
#[test]
fn long_runs_keep_rows_unit_ish() {
    use o2v_core::features::MAX_ROW_NORM;
    let mut state = 0x2545_f491_4f6c_dd1du64;
    let mut uniform = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 40) as f32 / (1u64 << 24) as f32
    };
    for precision in [FeaturePrecision::F16, FeaturePrecision::F32] {
        for dim in [8usize, 512] {
            let mut q = FeatureQueues::new(&config(dim, 4, 0.85, precision));
            let centers: Vec<Vec<f32>> = (0..3).map(|_| (0..dim).map(|_| uniform() - 0.5).collect()).collect();
            let mut worst = 0f64;
            for t in 0..4000u32 {
                let c = &centers[t as usize % 3];
                let noise = 0.02 + 0.3 * uniform();
                let f: Vec<f32> = c.iter().map(|&x| x + noise * (uniform() - 0.5)).collect();
                // weights spanning pixel counts x confidences, some tiny against a heavy entry
                let k = if t % 7 == 0 { 1e-3 } else { 1.0 + 5000.0 * uniform() };
                q.observe(0, 0, &f, k, t).unwrap();
                if t % 50 == 0 || t == 3999 {
                    let e = q.entries(0, 0);
                    for row in e.features.chunks_exact(dim) {
                        worst = worst.max(row.iter().map(|&v| v as f64 * v as f64).sum::<f64>().sqrt());
                    }
                }
            }
            println!("{precision:?} D={dim}: largest row norm {worst}");
            assert!(
                worst < 1.0 + 0.2 * (MAX_ROW_NORM - 1.0),
                "{precision:?} D={dim}: norm {worst}"
            );
        }
    }
}
