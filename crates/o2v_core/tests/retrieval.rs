//! Retrieval map: the merge rule follows the score exactly, updates equal their closed forms, ids are stable and
//! append-only, queries are ordered, bad input is rejected with the argument's name.

use glam::Vec3;
use o2v_core::retrieval::{CandidateBox, ObservationResult, RetrievalMap, candidate_box};
use o2v_core::{MapConfig, O2vError, RetrievalConfig, VoxelMap};
use proptest::prelude::*;

fn config(alpha: f32, eps: f32, min_points: u32) -> RetrievalConfig {
    RetrievalConfig {
        alpha,
        distance_eps: eps,
        min_points,
    }
}

fn boxed(c: Vec3, n: u64) -> CandidateBox {
    CandidateBox {
        centroid: c,
        extent_min: c - Vec3::splat(0.1),
        extent_max: c + Vec3::splat(0.1),
        point_count: n,
    }
}

/// Unit feature in 8-d with cosine `cos` to e0.
fn feature_with_cos(cos: f32) -> Vec<f32> {
    let mut f = vec![0.0f32; 8];
    f[0] = cos;
    f[1] = (1.0 - cos * cos).max(0.0).sqrt();
    f
}

fn arg_name(e: O2vError) -> &'static str {
    match e {
        O2vError::InvalidArgument { name, .. } => name,
        other => panic!("expected InvalidArgument, got {other}"),
    }
}

/// Score of the second of two observed candidates against the first, as the map would compute it.
fn merges(alpha: f32, eps: f32, cos: f32, dist: f32) -> bool {
    let mut r = RetrievalMap::new(config(alpha, eps, 1), 8);
    let e0 = feature_with_cos(1.0);
    r.observe_instance_boxes(&e0, &[1.0], &[boxed(Vec3::ZERO, 10)], 0)
        .unwrap();
    let out = r
        .observe_instance_boxes(
            &feature_with_cos(cos),
            &[1.0],
            &[boxed(Vec3::new(0.0, dist, 0.0), 10)],
            1,
        )
        .unwrap();
    match out[0] {
        ObservationResult::Merged { id, score } => {
            assert_eq!(id, 0);
            assert!(score > alpha);
            true
        }
        ObservationResult::Created(id) => {
            assert_eq!(id, 1);
            assert_eq!(r.len(), 2);
            false
        }
        ObservationResult::Skipped | ObservationResult::Refused => panic!("neither skipped nor refused"),
    }
}

#[test]
fn distance_below_eps_uses_eps() {
    // cos 1 at 0.01 m with eps 0.1 m: score 1 / 0.1 = 10 (not 1 / 0.01 = 100)
    assert!(merges(9.99, 0.1, 1.0, 0.01));
    assert!(!merges(10.01, 0.1, 1.0, 0.01));
    // coincident centroids stay finite
    assert!(merges(9.99, 0.1, 1.0, 0.0));
    assert!(!merges(10.01, 0.1, 1.0, 0.0));
    // above eps the real distance counts: 1 / 0.5 = 2
    assert!(merges(1.99, 0.1, 1.0, 0.5));
    assert!(!merges(2.01, 0.1, 1.0, 0.5));
}

#[test]
fn score_is_strictly_greater_than_alpha() {
    // cos 1 at exactly 0.5 m: score exactly 2.0; alpha 2.0 does not merge (strict)
    assert!(!merges(2.0, 0.1, 1.0, 0.5));
}

#[test]
fn negative_cosine_never_merges() {
    assert!(!merges(0.0, 0.1, -0.5, 0.0));
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    #[test]
    fn merge_follows_the_score(cos in 0.05f32..1.0, dist in 0.0f32..2.0, eps in 0.01f32..0.5, above in any::<bool>()) {
        let f = feature_with_cos(cos);
        let cos_f32: f32 = f[0]; // the cosine the map computes (f is already unit)
        let score = cos_f32 / dist.max(eps);
        let alpha = if above { score * (1.0 - 1e-3) } else { score * (1.0 + 1e-3) };
        prop_assert_eq!(merges(alpha, eps, cos, dist), above);
    }

    #[test]
    fn merge_updates_equal_closed_forms(
        raw1 in prop::collection::vec(0.1f32..1.0, 8),
        raw2 in prop::collection::vec(0.1f32..1.0, 8),
        c1 in prop::array::uniform3(-1.0f32..1.0),
        c2 in prop::array::uniform3(-1.0f32..1.0),
        n1 in 1u64..1000, n2 in 1u64..1000,
        conf1 in 0.0f32..1.0, conf2 in 0.01f32..1.0,
    ) {
        // alpha 0 and all-positive features: the second always merges into the first
        let mut r = RetrievalMap::new(config(0.0, 0.1, 1), 8);
        let b1 = CandidateBox { centroid: Vec3::from(c1), extent_min: Vec3::from(c1) - 0.3, extent_max: Vec3::from(c1) + 0.2, point_count: n1 };
        let b2 = CandidateBox { centroid: Vec3::from(c2), extent_min: Vec3::from(c2) - 0.1, extent_max: Vec3::from(c2) + 0.4, point_count: n2 };
        let o1 = r.observe_instance_boxes(&raw1, &[conf1], &[b1], 3).unwrap();
        let o2 = r.observe_instance_boxes(&raw2, &[conf2], &[b2], 7).unwrap();
        prop_assert_eq!(o1[0], ObservationResult::Created(0));
        prop_assert!(o2[0].merged());
        let unit = |v: &[f32]| { let n = v.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt(); v.iter().map(|x| *x as f64 / n).collect::<Vec<f64>>() };
        let (u1, u2) = (unit(&raw1), unit(&raw2));
        let (w1, w2) = (n1 as f64 * conf1 as f64, n2 as f64 * conf2 as f64);
        let expect = unit(&u1.iter().zip(&u2).map(|(a, b)| (w1 * a + w2 * b) as f32).collect::<Vec<f32>>());
        let inst = r.instance(0).unwrap();
        for (got, want) in inst.feature.iter().zip(&expect) {
            prop_assert!((*got as f64 - want).abs() < 1e-5, "feature {} vs {}", got, want);
        }
        prop_assert!(((inst.weight as f64) - (w1 + w2)).abs() <= 1e-5 * (w1 + w2));
        let want_c = (Vec3::from(c1).as_dvec3() * n1 as f64 + Vec3::from(c2).as_dvec3() * n2 as f64) / (n1 + n2) as f64;
        prop_assert!((inst.centroid.as_dvec3() - want_c).abs().max_element() < 1e-6);
        prop_assert_eq!(inst.extent_min, b1.extent_min.min(b2.extent_min));
        prop_assert_eq!(inst.extent_max, b1.extent_max.max(b2.extent_max));
        prop_assert_eq!(inst.point_count, n1 + n2);
        prop_assert_eq!((inst.first_frame, inst.last_frame, inst.observations), (3, 7, 2));
        prop_assert_eq!(r.len(), 1);
    }

    #[test]
    fn ids_are_stable_and_append_only(
        frames in prop::collection::vec(prop::collection::vec((0usize..4, prop::array::uniform3(0i32..4), 0u64..40), 0..8), 1..6),
    ) {
        // 4 possible features (one-hot) on a coarse grid of centroids
        let dim = 4;
        let mut r = RetrievalMap::new(config(3.0, 0.1, 10), dim);
        let mut snapshot = r.table().clone();
        for (frame, cands) in frames.iter().enumerate() {
            let mut feats = vec![0.0f32; cands.len() * dim];
            let mut boxes = Vec::new();
            for (j, (k, c, n)) in cands.iter().enumerate() {
                feats[j * dim + k] = 1.0;
                boxes.push(boxed(Vec3::new(c[0] as f32, c[1] as f32, c[2] as f32) * 0.25, *n));
            }
            let conf = vec![1.0f32; cands.len()];
            let before = r.len();
            let out = r.observe_instance_boxes(&feats, &conf, &boxes, frame as u32).unwrap();
            let mut next_new = before as u32;
            let mut touched = std::collections::HashSet::new();
            for (o, (_, _, n)) in out.iter().zip(cands) {
                match *o {
                    ObservationResult::Skipped => prop_assert!(*n < 10),
                    ObservationResult::Created(id) => { prop_assert_eq!(id, next_new); next_new += 1; }
                    ObservationResult::Merged { id, .. } => { prop_assert!(id < next_new); touched.insert(id); }
                    ObservationResult::Refused => prop_assert!(false, "no budget, nothing is refused"),
                }
            }
            prop_assert_eq!(r.len() as u32, next_new);
            // instances that were not merged into keep every field
            for i in 0..before {
                if !touched.contains(&(i as u32)) {
                    prop_assert_eq!(&r.table().features[i * dim..(i + 1) * dim], &snapshot.features[i * dim..(i + 1) * dim]);
                    prop_assert_eq!(r.table().centroids[i], snapshot.centroids[i]);
                    prop_assert_eq!(r.table().observations[i], snapshot.observations[i]);
                }
            }
            snapshot = r.table().clone();
        }
    }

    #[test]
    fn query_is_sorted_with_ties_by_id(
        picks in prop::collection::vec(0usize..5, 1..30),
        text in prop::collection::vec(-1.0f32..1.0, 6),
        top_k in 0usize..40,
    ) {
        // few distinct features so that ties are common; far-apart centroids so nothing merges
        let dim = 6;
        let palette: Vec<Vec<f32>> = (0..5).map(|k| (0..dim).map(|i| ((k * 7 + i * 3) % 5) as f32 - 1.5).collect()).collect();
        let mut r = RetrievalMap::new(config(3.0, 0.1, 1), dim);
        let feats: Vec<f32> = picks.iter().flat_map(|&k| palette[k].clone()).collect();
        let boxes: Vec<CandidateBox> = (0..picks.len()).map(|j| boxed(Vec3::new(j as f32 * 10.0, 0.0, 0.0), 5)).collect();
        r.observe_instance_boxes(&feats, &vec![1.0; picks.len()], &boxes, 0).unwrap();
        prop_assert_eq!(r.len(), picks.len());
        prop_assume!(text.iter().any(|v| *v != 0.0));
        let hits = &r.query(&text, None, top_k).unwrap()[0];
        let tn = text.iter().map(|v| v * v).sum::<f32>().sqrt();
        let brute_all = |i: u32| r.instance(i).unwrap().feature.iter().zip(&text).map(|(a, b)| a * b / tn).sum::<f32>();
        let mut brute: Vec<(u32, f32)> = (0..r.len() as u32).map(|i| (i, brute_all(i))).collect();
        brute.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
        brute.truncate(top_k);
        prop_assert_eq!(hits.ids.len(), brute.len());
        for w in hits.ids.windows(2).zip(hits.scores.windows(2)) {
            let (ids, s) = w;
            prop_assert!(s[0] > s[1] || (s[0] == s[1] && ids[0] < ids[1]));
        }
        let brute_of = |id: u32| brute_all(id);
        for (k, (_, s)) in brute.iter().enumerate() {
            // the k-th best score is found (ids may differ only between scores equal up to rounding)
            prop_assert!((hits.scores[k] - s).abs() < 1e-5);
            // the reported score is the id's own score
            prop_assert!((brute_of(hits.ids[k]) - hits.scores[k]).abs() < 1e-5);
            let inst = r.instance(hits.ids[k]).unwrap();
            prop_assert_eq!(hits.centroids[k], inst.centroid);
            prop_assert_eq!(hits.extent_min[k], inst.extent_min);
            prop_assert_eq!(hits.extent_max[k], inst.extent_max);
        }
        if let Some(&last) = hits.scores.last() {
            for i in 0..r.len() as u32 {
                if !hits.ids.contains(&i) {
                    prop_assert!(brute_of(i) <= last + 1e-5);
                }
            }
        }
    }

    #[test]
    fn candidate_box_is_mean_and_percentiles(pts in prop::collection::vec(prop::array::uniform3(-5.0f32..5.0), 1..200)) {
        let pts: Vec<Vec3> = pts.into_iter().map(Vec3::from).collect();
        let b = candidate_box(&pts);
        let n = pts.len();
        prop_assert_eq!(b.point_count, n as u64);
        let mean = pts.iter().map(|p| p.as_dvec3()).sum::<glam::DVec3>() / n as f64;
        prop_assert!((b.centroid.as_dvec3() - mean).abs().max_element() < 1e-5);
        for axis in 0..3 {
            let mut v: Vec<f64> = pts.iter().map(|p| p[axis] as f64).collect();
            v.sort_by(f64::total_cmp);
            let q = |q: f64| { let pos = q * (n - 1) as f64; let lo = pos.floor() as usize; let hi = (lo + 1).min(n - 1); v[lo] + (v[hi] - v[lo]) * (pos - lo as f64) };
            prop_assert!((b.extent_min[axis] as f64 - q(0.02)).abs() < 1e-5);
            prop_assert!((b.extent_max[axis] as f64 - q(0.98)).abs() < 1e-5);
            prop_assert!(b.extent_min[axis] <= b.extent_max[axis]);
        }
    }
}

#[test]
fn same_frame_candidates_merge_in_order() {
    let mut r = RetrievalMap::new(config(3.0, 0.1, 1), 8);
    let f = feature_with_cos(1.0);
    let feats: Vec<f32> = [f.clone(), f.clone(), f].concat();
    // the second merges into the first (0.25 m: score 4 > 3), moving its centroid to 0.125; the third is scored
    // against that updated instance (0.25 m: 4 > 3), whereas against the original it would not merge (0.375 m: 2.67)
    let boxes = [
        boxed(Vec3::ZERO, 10),
        boxed(Vec3::new(0.25, 0.0, 0.0), 10),
        boxed(Vec3::new(0.375, 0.0, 0.0), 20),
    ];
    let out = r.observe_instance_boxes(&feats, &[1.0; 3], &boxes, 5).unwrap();
    assert_eq!(out[0], ObservationResult::Created(0));
    assert!(matches!(out[1], ObservationResult::Merged { id: 0, score } if (score - 4.0).abs() < 1e-5));
    assert!(matches!(out[2], ObservationResult::Merged { id: 0, score } if (score - 4.0).abs() < 1e-5));
    let inst = r.instance(0).unwrap();
    assert_eq!(inst.observations, 3);
    assert!((inst.centroid.x - 0.25).abs() < 1e-6);
    assert_eq!(inst.point_count, 40);
}

#[test]
fn best_scoring_instance_wins() {
    let mut r = RetrievalMap::new(config(3.0, 0.1, 1), 8);
    let f = feature_with_cos(1.0);
    let feats: Vec<f32> = [f.clone(), f.clone()].concat();
    r.observe_instance_boxes(&feats, &[1.0; 2], &[boxed(Vec3::X, 10), boxed(-Vec3::X, 10)], 0)
        .unwrap();
    assert_eq!(r.len(), 2);
    let out = r
        .observe_instance_boxes(&f, &[1.0], &[boxed(Vec3::new(0.0, 0.0, 0.0), 10)], 1)
        .unwrap();
    assert_eq!(out[0].id(), Some(2)); // 1 m away from both: score 1 < 3, new
    let out = r
        .observe_instance_boxes(&f, &[1.0], &[boxed(Vec3::new(-0.8, 0.0, 0.0), 10)], 1)
        .unwrap();
    assert_eq!(out[0].id(), Some(1)); // nearer to instance 1 (0.2 m: 5) than to 2 (0.8 m: 1.25)
    assert!(out[0].merged());
    assert_eq!(r.len(), 3);
}

#[test]
fn equal_scores_pick_the_lowest_id() {
    let mut r = RetrievalMap::new(config(1.0, 0.1, 1), 8);
    let f = feature_with_cos(1.0);
    let feats: Vec<f32> = [f.clone(), f.clone()].concat();
    // 1.0 m apart: score 1 (not > alpha 1) -> two instances
    r.observe_instance_boxes(
        &feats,
        &[1.0; 2],
        &[boxed(Vec3::X * 0.5, 10), boxed(-Vec3::X * 0.5, 10)],
        0,
    )
    .unwrap();
    assert_eq!(r.len(), 2);
    // at the origin both are 0.5 m away: score 2 for both
    let out = r
        .observe_instance_boxes(&f, &[1.0], &[boxed(Vec3::ZERO, 10)], 1)
        .unwrap();
    assert_eq!(out[0], ObservationResult::Merged { id: 0, score: 2.0 });
}

#[test]
fn points_path_skips_small_candidates_and_matches_boxes() {
    let dim = 4;
    let mut a = RetrievalMap::new(config(3.0, 0.1, 20), dim);
    let mut b = RetrievalMap::new(config(3.0, 0.1, 20), dim);
    let pts: Vec<Vec3> = (0..75)
        .map(|i| Vec3::new((i % 7) as f32 * 0.01, (i % 5) as f32 * 0.02, i as f32 * 0.001))
        .collect();
    let offsets = [0usize, 30, 40, 40, 75]; // sizes 30, 10, 0, 35
    let feats: Vec<f32> = (0..16).map(|i| ((i * 5) % 7) as f32 + 0.5).collect();
    let conf = [0.9f32, 1.0, 1.0, 0.5];
    let out = a.observe_instances(&feats, &conf, &offsets, &pts, 2).unwrap();
    assert_eq!(out[1], ObservationResult::Skipped);
    assert_eq!(out[2], ObservationResult::Skipped);
    let boxes: Vec<CandidateBox> = offsets.windows(2).map(|w| candidate_box(&pts[w[0]..w[1]])).collect();
    let out_b = b.observe_instance_boxes(&feats, &conf, &boxes, 2).unwrap();
    assert_eq!(out, out_b);
    assert_eq!(a.table(), b.table());
    // all-positive features on nearby points: the 4th candidate merges into the 1st
    assert_eq!(out[0], ObservationResult::Created(0));
    assert!(out[3].merged() && out[3].id() == Some(0));
    assert_eq!(a.table().point_counts[0], 65);
}

#[test]
fn large_maps_score_in_parallel_like_brute_force() {
    // 700 instances x 64 dims crosses the parallel threshold
    let dim = 64;
    let n = 700;
    let mut r = RetrievalMap::new(config(3.0, 0.1, 1), dim);
    let feats: Vec<f32> = (0..n * dim)
        .map(|i| (((i * 2654435761usize) >> 7) % 1000) as f32 / 1000.0 - 0.5)
        .collect();
    let boxes: Vec<CandidateBox> = (0..n)
        .map(|j| boxed(Vec3::new((j % 30) as f32, (j / 30) as f32, 0.0) * 2.0, 5))
        .collect();
    r.observe_instance_boxes(&feats, &vec![1.0; n], &boxes, 0).unwrap();
    assert_eq!(r.len(), n);
    let q: Vec<f32> = feats[..dim].to_vec();
    let s = r.scores(r.instance(0).unwrap().feature, Vec3::ZERO);
    for (i, si) in s.iter().enumerate() {
        let inst = r.instance(i as u32).unwrap();
        let want: f32 = inst
            .feature
            .iter()
            .zip(r.instance(0).unwrap().feature)
            .map(|(a, b)| a * b)
            .sum::<f32>()
            / inst.centroid.length().max(0.1);
        assert!((si - want).abs() < 1e-5);
    }
    let hits = &r.query(&q, None, 3).unwrap()[0];
    assert_eq!(hits.ids[0], 0);
    assert!((hits.scores[0] - 1.0).abs() < 1e-5);
}

#[test]
fn bad_inputs_name_the_argument() {
    let mut r = RetrievalMap::new(config(3.0, 0.1, 1), 4);
    let f = [1.0f32, 0.0, 0.0, 0.0];
    let b = [boxed(Vec3::ZERO, 5)];
    assert_eq!(
        arg_name(r.observe_instance_boxes(&f[..3], &[1.0], &b, 0).unwrap_err()),
        "mask_features"
    );
    assert_eq!(
        arg_name(r.observe_instance_boxes(&[0.0; 4], &[1.0], &b, 0).unwrap_err()),
        "mask_features"
    );
    assert_eq!(
        arg_name(
            r.observe_instance_boxes(&[f32::NAN, 0.0, 0.0, 1.0], &[1.0], &b, 0)
                .unwrap_err()
        ),
        "mask_features"
    );
    assert_eq!(
        arg_name(r.observe_instance_boxes(&f, &[-1.0], &b, 0).unwrap_err()),
        "mask_confidence"
    );
    assert_eq!(
        arg_name(r.observe_instance_boxes(&f, &[f32::INFINITY], &b, 0).unwrap_err()),
        "mask_confidence"
    );
    assert_eq!(
        arg_name(r.observe_instance_boxes(&f, &[1.0, 1.0], &b, 0).unwrap_err()),
        "mask_confidence"
    );
    let nan_c = [CandidateBox {
        centroid: Vec3::NAN,
        ..b[0]
    }];
    assert_eq!(
        arg_name(r.observe_instance_boxes(&f, &[1.0], &nan_c, 0).unwrap_err()),
        "centroids"
    );
    let inverted = [CandidateBox {
        extent_min: Vec3::ONE,
        ..b[0]
    }];
    assert_eq!(
        arg_name(r.observe_instance_boxes(&f, &[1.0], &inverted, 0).unwrap_err()),
        "extents"
    );
    let pts = [Vec3::ZERO, Vec3::ONE];
    assert_eq!(
        arg_name(r.observe_instances(&f, &[1.0], &[0, 1], &pts, 0).unwrap_err()),
        "point_offsets"
    );
    assert_eq!(
        arg_name(r.observe_instances(&f, &[1.0], &[1, 2], &pts, 0).unwrap_err()),
        "point_offsets"
    );
    assert_eq!(
        arg_name(r.observe_instances(&f, &[1.0], &[0, 2, 2], &pts, 0).unwrap_err()),
        "point_offsets"
    );
    let ff = [f, f].concat();
    assert_eq!(
        arg_name(r.observe_instances(&ff, &[1.0, 1.0], &[0, 2, 1], &pts, 0).unwrap_err()),
        "point_offsets"
    );
    assert_eq!(
        arg_name(
            r.observe_instances(&f, &[1.0], &[0, 2], &[Vec3::ZERO, Vec3::INFINITY], 0)
                .unwrap_err()
        ),
        "points"
    );
    assert_eq!(
        arg_name(r.query(&[1.0, 0.0, 0.0], None, 3).unwrap_err()),
        "text_features"
    );
    assert_eq!(arg_name(r.query(&[0.0; 4], None, 3).unwrap_err()), "text_features");
    assert!(r.is_empty(), "failed calls must not change the map");
    assert!(matches!(r.instance(0), Err(O2vError::NotFound { .. })));
    r.config.distance_eps = 0.0;
    assert_eq!(
        arg_name(r.observe_instance_boxes(&f, &[1.0], &b, 0).unwrap_err()),
        "retrieval.distance_eps"
    );
}

#[test]
fn voxel_map_delegates_to_its_instances() {
    let mut map = VoxelMap::new(MapConfig {
        feature_dim: 4,
        ..Default::default()
    })
    .unwrap();
    let pts: Vec<Vec3> = (0..25).map(|i| Vec3::new(i as f32 * 0.01, 1.0, 2.0)).collect();
    let out = map
        .observe_instances(&[0.0, 1.0, 0.0, 0.0], &[1.0], &[0, 25], &pts, 0)
        .unwrap();
    assert_eq!(out[0], ObservationResult::Created(0));
    assert_eq!(map.instances.len(), 1);
    let hits = map.query_instances(&[0.0, 1.0, 0.0, 0.0], None, 4).unwrap();
    assert_eq!(hits[0].ids, vec![0]);
    assert_eq!(hits[0].scores, vec![1.0]);
}

#[test]
fn from_table_round_trips_and_checks_lengths() {
    let mut r = RetrievalMap::new(config(3.0, 0.1, 1), 4);
    r.observe_instance_boxes(&[1.0, 2.0, 3.0, 4.0], &[0.5], &[boxed(Vec3::ONE, 9)], 4)
        .unwrap();
    let copy = RetrievalMap::from_table(r.config.clone(), 4, r.table().clone()).unwrap();
    assert_eq!(copy.table(), r.table());
    let mut broken = r.table().clone();
    broken.centroids.clear();
    assert_eq!(
        arg_name(RetrievalMap::from_table(r.config.clone(), 4, broken).unwrap_err()),
        "table"
    );
}

#[test]
fn zero_weights_merge_unweighted() {
    // confidence 0 on both: W_i + w_j = 0, so the feature becomes normalise(f_i + f_j)
    let mut r = RetrievalMap::new(config(0.0, 0.1, 1), 2);
    r.observe_instance_boxes(&[1.0, 0.0], &[0.0], &[boxed(Vec3::ZERO, 5)], 0)
        .unwrap();
    let out = r
        .observe_instance_boxes(&[0.0, 1.0], &[0.0], &[boxed(Vec3::ZERO, 5)], 0)
        .unwrap();
    // cos 0 is not > alpha 0: a new instance; a positive cosine merges
    assert_eq!(out[0], ObservationResult::Created(1));
    let out = r
        .observe_instance_boxes(&[1.0, 1.0], &[0.0], &[boxed(Vec3::ZERO, 5)], 1)
        .unwrap();
    assert_eq!(out[0].id(), Some(0));
    let f = r.instance(0).unwrap().feature.to_vec();
    let want = [1.0 + 0.5f64.sqrt(), 0.5f64.sqrt()];
    let n = (want[0] * want[0] + want[1] * want[1]).sqrt();
    assert!((f[0] as f64 - want[0] / n).abs() < 1e-6 && (f[1] as f64 - want[1] / n).abs() < 1e-6);
    assert_eq!(r.instance(0).unwrap().weight, 0.0);
}

#[test]
fn save_load_round_trips_instances_bit_for_bit() {
    let mut map = VoxelMap::new(MapConfig {
        feature_dim: 8,
        ..Default::default()
    })
    .unwrap();
    let feats: Vec<f32> = (0..24).map(|i| ((i * 7) % 11) as f32 - 4.5).collect();
    let boxes = [
        boxed(Vec3::ZERO, 30),
        boxed(Vec3::new(0.05, 0.0, 0.0), 1 << 33),
        boxed(Vec3::splat(4.0), 25),
    ];
    map.observe_instance_boxes(&feats, &[0.3, 0.7, 1.0], &boxes, 9).unwrap();
    assert!(map.instances.len() >= 2);
    let bytes = map.to_bytes();
    let back = VoxelMap::from_bytes(&bytes).unwrap();
    assert_eq!(back.instances.table(), map.instances.table());
    assert_eq!(back.to_bytes(), bytes);
    assert!(VoxelMap::from_bytes(&bytes[..bytes.len() - 9]).is_err());
    // a section whose columns disagree in length is rejected with a format error
    let section = |observations: &[u32]| {
        let mut e = o2v_core::persist::Encoder::default();
        e.tag(b"INST");
        e.u64(1);
        e.f32s(&[1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]); // a unit feature (the decoder checks)
        e.f32s(&[1.0]);
        for _ in 0..3 {
            e.f32s(&[0.0; 3]);
        }
        e.u32s(&[5, 0]);
        e.u32s(&[0]);
        e.u32s(&[0]);
        e.u32s(observations);
        e.buf
    };
    let ok = section(&[1]);
    let back = RetrievalMap::decode(&mut o2v_core::persist::Decoder::new(&ok), &map.config).unwrap();
    assert_eq!(back.table().point_counts, vec![5]);
    let bad = section(&[]);
    let err = RetrievalMap::decode(&mut o2v_core::persist::Decoder::new(&bad), &map.config).unwrap_err();
    assert!(matches!(err, O2vError::Format(_)), "{err}");
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(32))]

    /// The BVH-accelerated merge search (maps of 64+ instances) chooses what scoring every instance chooses, through
    /// a sequence of frames whose merges move centroids (the BVH leaves move with them).
    #[test]
    fn indexed_merge_search_equals_the_full_scan(
        seed in 0u64..10_000,
        alpha in prop_oneof![Just(3.0f32), 2.0f32..20.0],
        eps in 0.01f32..0.5,
    ) {
        let u = |i: u64, k: u64| o2v_core::raycast::uniform01(seed, i, k);
        let dim = 6;
        let mut r = RetrievalMap::new(config(alpha, eps, 1), dim);
        let mut step = 0u64;
        for frame in 0..6u32 {
            let m = 60;
            let mut feats = Vec::new();
            let mut boxes = Vec::new();
            for _ in 0..m {
                step += 1;
                // a few feature families so that merges happen, positions in a 3 m cube
                let family = (u(step, 0) * 4.0) as usize;
                for d in 0..dim {
                    feats.push(if d == family { 1.0 } else { 0.0 } + 0.3 * (u(step, 1 + d as u64) - 0.5));
                }
                let c = Vec3::new(u(step, 10), u(step, 11), u(step, 12)) * 3.0;
                boxes.push(boxed(c, 10));
            }
            // the decision of every candidate against the map as it is, before this frame changes it
            let unit: Vec<f32> = feats
                .chunks(dim)
                .flat_map(|row| {
                    let n = row.iter().map(|x| x * x).sum::<f32>().sqrt();
                    row.iter().map(move |x| x / n).collect::<Vec<_>>()
                })
                .collect();
            for (j, b) in boxes.iter().enumerate() {
                let f = &unit[j * dim..(j + 1) * dim];
                prop_assert_eq!(r.best_match(f, b.centroid), r.best_match_by_scan(f, b.centroid));
            }
            let before = r.len();
            let out = r.observe_instance_boxes(&feats, &vec![1.0; m], &boxes, frame).unwrap();
            prop_assert!(out.iter().all(|o| o.id().is_some()));
            prop_assert!(r.len() >= before);
        }
        prop_assert!(r.len() >= 64, "the indexed path was exercised ({} instances)", r.len());
    }
}
