//! Relevance: cosines and LERF relevancy against a direct f64 computation.

use glam::Vec3;
use o2v_core::relevance::{lerf_relevancy, sigmoid};
use o2v_core::{FeaturePrecision, MapConfig, VoxelMap};
use proptest::prelude::*;

const D: usize = 5;
const S: usize = 2;

fn unit(v: &[f32]) -> Vec<f64> {
    let n: f64 = v.iter().map(|&x| (x as f64).powi(2)).sum::<f64>().sqrt();
    v.iter().map(|&x| x as f64 / n).collect()
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

fn vec_strategy() -> impl Strategy<Value = Vec<f32>> {
    prop::collection::vec(-1.0f32..1.0, D).prop_filter("non-zero", |v| v.iter().map(|x| x * x).sum::<f32>() > 0.01)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    #[test]
    fn relevance_matches_direct_computation(
        leaves in prop::collection::vec(prop::collection::vec(prop::option::of(vec_strategy()), S), 1..6),
        text in prop::collection::vec(vec_strategy(), 1..4),
        negatives in prop::collection::vec(vec_strategy(), 1..4),
    ) {
        let mut map = VoxelMap::new(MapConfig {
            feature_dim: D, num_scales: S, feature_precision: FeaturePrecision::F32, ..Default::default()
        }).unwrap();
        let pts: Vec<Vec3> = (0..leaves.len()).map(|i| Vec3::new(i as f32, 0.0, 0.0)).collect();
        map.octree.allocate_points(&pts);
        for (node, scales) in leaves.iter().enumerate() {
            for (s, f) in scales.iter().enumerate() {
                if let Some(f) = f {
                    map.queues.observe(node as u32, s, f, 1.0, 0).unwrap();
                }
            }
        }
        let flat = |v: &[Vec<f32>]| v.iter().flatten().copied().collect::<Vec<f32>>();
        let scores = map.leaf_scores(&flat(&text)).unwrap();
        let rel = map.leaf_relevance(&flat(&text), &flat(&negatives)).unwrap();
        let l = leaves.len();
        prop_assert_eq!(&scores.leaf_ids, &(0..l as u32).collect::<Vec<_>>());
        for (j, t) in text.iter().enumerate() {
            let t = unit(t);
            for (i, scales) in leaves.iter().enumerate() {
                let mut best: Option<(f64, i32)> = None;
                for (s, f) in scales.iter().enumerate() {
                    let c = scores.cosine[(j * l + i) * S + s];
                    prop_assert_eq!(scores.observed[i * S + s], f.is_some());
                    let Some(f) = f else {
                        prop_assert_eq!(c, f32::NEG_INFINITY);
                        continue;
                    };
                    let f = unit(f);
                    let cp = dot(&t, &f);
                    prop_assert!((c as f64 - cp).abs() < 1e-5);
                    let r = negatives.iter().map(|n| {
                        let cn = dot(&unit(n), &f);
                        (10.0 * cp).exp() / ((10.0 * cp).exp() + (10.0 * cn).exp())
                    }).fold(f64::INFINITY, f64::min);
                    if best.is_none_or(|(b, _)| r > b + 1e-6) {
                        best = Some((r, s as i32));
                    }
                }
                let (want, want_s) = best.unwrap_or((0.0, -1));
                prop_assert!((rel.relevancy[j * l + i] as f64 - want).abs() < 1e-5);
                if want_s < 0 || scales.iter().flatten().count() == 1 {
                    prop_assert_eq!(rel.best_scale[j * l + i], want_s);
                }
            }
        }
    }
}

#[test]
fn stable_at_extremes() {
    assert_eq!(sigmoid(200.0), 1.0);
    assert_eq!(sigmoid(-200.0), 0.0);
    assert!((sigmoid(0.0) - 0.5).abs() < 1e-7);
    assert!(lerf_relevancy(1.0, &[-1.0]) > 0.99999);
    assert_eq!(lerf_relevancy(0.2, &[]), 1.0);
}

#[test]
fn rejects_bad_text() {
    let map = VoxelMap::new(MapConfig { feature_dim: D, num_scales: S, ..Default::default() }).unwrap();
    assert!(map.leaf_scores(&[0.0; D]).is_err());
    assert!(map.leaf_scores(&[1.0; D + 1]).is_err());
    assert!(map.leaf_relevance(&[1.0; D], &[]).is_err());
    assert!(map.leaf_relevance(&[1.0; D], &[f32::NAN; D]).is_err());
    assert!(map.fused_features(Some(S)).is_err());
    let s = map.leaf_scores(&[1.0; D]).unwrap();
    assert!(s.leaf_ids.is_empty() && s.cosine.is_empty());
}
