//! Frame integration: the split rule, rejected-pixel counts, back-projection, input validation.

use glam::Vec3;
use o2v_core::fusion::{DepthFrame, MaskObservations};
use o2v_core::{FeaturePrecision, MapConfig, O2vError, VoxelMap};
use proptest::prelude::*;

const IDENTITY: [f32; 16] = [
    1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0,
];

fn map(max_depth: u8, min_pixels: u32, scales: usize) -> VoxelMap {
    VoxelMap::new(MapConfig {
        voxel_size: 1.0,
        max_depth,
        feature_dim: 2,
        num_scales: scales,
        split_threshold: 0.5,
        split_min_pixels: min_pixels,
        feature_precision: FeaturePrecision::F32,
        ..Default::default()
    })
    .unwrap()
}

/// `na` points of mask 0 in the low-x half of voxel 0 and `nb` points of mask 1 in the high-x half.
fn two_mask_points(na: usize, nb: usize) -> (Vec<Vec3>, Vec<i32>) {
    let mut pts = Vec::new();
    let mut labels = Vec::new();
    for i in 0..na {
        pts.push(Vec3::new(0.25, 0.1 + 0.01 * i as f32, 0.3));
        labels.push(0);
    }
    for i in 0..nb {
        pts.push(Vec3::new(0.75, 0.1 + 0.01 * i as f32, 0.3));
        labels.push(1);
    }
    (pts, labels)
}

fn angle_features(angle: f32) -> [f32; 4] {
    [1.0, 0.0, angle.cos(), angle.sin()]
}

fn integrate(m: &mut VoxelMap, pts: &[Vec3], labels: &[i32], feats: &[f32]) -> o2v_core::fusion::IntegrationStats {
    let conf = vec![1.0; feats.len() / 2];
    let masks = MaskObservations {
        label_maps: labels,
        features: feats,
        confidence: &conf,
    };
    m.integrate_points(pts, &masks, 0).unwrap()
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    /// A leaf splits exactly when two masks of one scale each cover >= split_min_pixels of it and their features'
    /// cosine is below split_threshold.
    #[test]
    fn splits_exactly_when_the_rule_says(na in 0usize..8, nb in 0usize..8, min in 1u32..6, angle in 0.0f32..3.1) {
        let mut m = map(1, min, 1);
        let (pts, labels) = two_mask_points(na, nb);
        let feats = angle_features(angle);
        let stats = integrate(&mut m, &pts, &labels, &feats);
        let cos = angle.cos();
        let expect = na as u32 >= min && nb as u32 >= min && cos < 0.5;
        // skip the knife edge where f32 rounding decides
        prop_assume!((cos - 0.5).abs() > 1e-4);
        prop_assert_eq!(stats.splits, expect as u64);
        prop_assert_eq!(m.octree.num_leaves(), if expect { 8 } else { (na + nb > 0) as usize });
        if expect {
            // each half's pixels voted into its own child: children 0 (x low) and 1 (x high)
            let first = m.octree.nodes()[0].first_child;
            prop_assert_eq!(m.queues.entries(first, 0).weights, vec![na as f32]);
            prop_assert_eq!(m.queues.entries(first + 1, 0).weights, vec![nb as f32]);
            prop_assert_eq!(m.queues.len_of(0, 0), 0);
            prop_assert_eq!(stats.votes, 2);
        } else if na + nb > 0 {
            prop_assert_eq!(stats.votes, (na > 0) as u64 + (nb > 0) as u64);
        }
    }
}

#[test]
fn no_split_at_max_depth_or_across_scales() {
    let (pts, labels) = two_mask_points(6, 6);
    let feats = angle_features(std::f32::consts::FRAC_PI_2);
    let mut m = map(0, 2, 1);
    assert_eq!(integrate(&mut m, &pts, &labels, &feats).splits, 0);
    // the same masks but at different scales: mask 0 at scale 0, mask 1 at scale 1 -> no split
    let mut m = map(1, 2, 2);
    let n = pts.len();
    let mut two = vec![-1; 2 * n];
    for (i, &l) in labels.iter().enumerate() {
        two[(l as usize) * n + i] = l;
    }
    assert_eq!(integrate(&mut m, &pts, &two, &feats).splits, 0);
    // same features -> no split
    let mut m = map(1, 2, 1);
    assert_eq!(integrate(&mut m, &pts, &labels, &angle_features(0.0)).splits, 0);
}

#[test]
fn splits_recursively_down_to_max_depth() {
    // masks disagree inside child 0 of child 0: the voxel splits twice
    let mut m = map(2, 1, 1);
    let pts = [Vec3::new(0.1, 0.1, 0.1), Vec3::new(0.4, 0.1, 0.1)];
    let stats = integrate(&mut m, &pts, &[0, 1], &angle_features(2.0));
    assert_eq!(stats.splits, 2);
    assert_eq!(m.octree.num_leaves(), 15);
    let deep = m.octree.leaves_of_points(&pts);
    assert_ne!(deep[0], deep[1]);
    assert!(deep.iter().all(|l| m.octree.nodes()[l.unwrap() as usize].depth == 2));
    // at depth 2 (max), the same disagreement in one leaf no longer splits
    let pts = [Vec3::new(0.1, 0.1, 0.1), Vec3::new(0.12, 0.1, 0.1)];
    assert_eq!(integrate(&mut m, &pts, &[0, 1], &angle_features(2.0)).splits, 0);
}

#[test]
fn split_children_keep_earlier_frames() {
    let mut m = map(1, 1, 1);
    let (pts, _) = two_mask_points(3, 3);
    // frame 0: one mask everywhere
    integrate(&mut m, &pts, &[0; 6], &angle_features(0.0)[..2]);
    // frame 1: two disagreeing masks -> split; every child inherits the frame-0 entry
    let s = integrate(&mut m, &pts, &[0, 0, 0, 1, 1, 1], &angle_features(2.5));
    assert_eq!(s.splits, 1);
    let first = m.octree.nodes()[0].first_child;
    assert_eq!(m.queues.entries(first + 1, 0).weights, vec![6.0, 3.0]); // inherited (6) + new mask 1 (3)
    assert_eq!(m.queues.entries(first, 0).weights, vec![9.0]); // mask 0 merged into the inherited entry
    assert_eq!(m.queues.entries(first + 2, 0).weights, vec![6.0]); // no pixels: only the inherited entry
}

fn frame(depth: &[f32], w: usize, h: usize, pose: [f32; 16]) -> DepthFrame<'_> {
    DepthFrame {
        depth,
        width: w,
        height: h,
        intrinsics: [10.0, 0.0, 1.5, 0.0, 20.0, 0.5, 0.0, 0.0, 1.0],
        pose,
    }
}

#[test]
fn counts_rejected_pixels() {
    let mut m = map(1, 1, 1);
    let depth = [1.0, f32::NAN, f32::INFINITY, -1.0, 0.0, 0.01, 50.0, 2.0];
    let labels = [0, 0, 0, 0, 0, 0, 0, -1];
    let masks = MaskObservations {
        label_maps: &labels,
        features: &[1.0, 0.0],
        confidence: &[0.5],
    };
    let s = m.integrate_frame(&frame(&depth, 4, 2, IDENTITY), &masks, 0).unwrap();
    assert_eq!(s.pixels_total, 8);
    assert_eq!(
        (s.rejected_invalid, s.rejected_nonpositive, s.rejected_out_of_range),
        (2, 2, 2)
    );
    assert_eq!((s.pixels_used, s.rejected_unlabeled, s.votes, s.pairs), (2, 1, 1, 1));
    assert_eq!(m.queues.entries(0, 0).weights, vec![0.5]);
}

#[test]
fn back_projects_with_opencv_pixel_centers() {
    // pixel (u=3, v=1) at depth 2 with fx=10, cx=1.5, fy=20, cy=0.5: camera point (0.3, 0.05, 2)
    let mut pose = IDENTITY;
    pose[3] = 5.0; // world = camera + (5, 0, 0)
    let mut depth = [0.0; 8];
    depth[4 + 3] = 2.0;
    let masks = MaskObservations {
        label_maps: &[-1; 8],
        features: &[],
        confidence: &[],
    };
    let mut m = map(0, 1, 1);
    let s = m.integrate_frame(&frame(&depth, 4, 2, pose), &masks, 0).unwrap();
    assert_eq!((s.pixels_used, s.voxels_allocated, s.rejected_unlabeled), (1, 1, 1));
    assert_eq!(m.octree.base_of_point(Vec3::new(5.3, 0.05, 2.0)), Some(0));
    assert_eq!(m.octree.bases()[0].key, glam::IVec3::new(5, 0, 2));
}

fn err_name(r: o2v_core::Result<o2v_core::fusion::IntegrationStats>) -> &'static str {
    match r {
        Err(O2vError::InvalidArgument { name, .. }) => name,
        other => panic!("expected an invalid-argument error, got {other:?}"),
    }
}

#[test]
fn rejects_bad_inputs_without_changing_the_map() {
    let depth = [1.0; 8];
    let labels = [0; 8];
    let masks = MaskObservations {
        label_maps: &labels,
        features: &[1.0, 0.0],
        confidence: &[1.0],
    };
    let mut m = map(1, 1, 1);
    let mut pose = IDENTITY;
    pose[5] = f32::NAN;
    assert_eq!(
        err_name(m.integrate_frame(&frame(&depth, 4, 2, pose), &masks, 0)),
        "T_wc"
    );
    let mut pose = IDENTITY;
    pose[0] = 1.01; // not orthonormal
    assert_eq!(
        err_name(m.integrate_frame(&frame(&depth, 4, 2, pose), &masks, 0)),
        "T_wc"
    );
    let mut pose = IDENTITY;
    pose[10] = -1.0; // reflection
    assert_eq!(
        err_name(m.integrate_frame(&frame(&depth, 4, 2, pose), &masks, 0)),
        "T_wc"
    );
    let mut f = frame(&depth, 4, 2, IDENTITY);
    f.intrinsics[1] = 0.5; // skew
    assert_eq!(err_name(m.integrate_frame(&f, &masks, 0)), "K");
    f.intrinsics = [0.0, 0.0, 1.0, 0.0, 1.0, 1.0, 0.0, 0.0, 1.0];
    assert_eq!(err_name(m.integrate_frame(&f, &masks, 0)), "K");
    let f = frame(&depth[..7], 4, 2, IDENTITY);
    assert_eq!(err_name(m.integrate_frame(&f, &masks, 0)), "depth");
    let f = frame(&depth, 4, 2, IDENTITY);
    let bad = MaskObservations {
        label_maps: &[1; 8],
        ..masks
    };
    assert_eq!(err_name(m.integrate_frame(&f, &bad, 0)), "label_maps");
    let bad = MaskObservations {
        label_maps: &[0; 7],
        ..masks
    };
    assert_eq!(err_name(m.integrate_frame(&f, &bad, 0)), "label_maps");
    let bad = MaskObservations {
        confidence: &[-1.0],
        ..masks
    };
    assert_eq!(err_name(m.integrate_frame(&f, &bad, 0)), "mask_confidence");
    let bad = MaskObservations {
        features: &[f32::NAN, 0.0],
        ..masks
    };
    assert_eq!(err_name(m.integrate_frame(&f, &bad, 0)), "mask_features");
    let bad = MaskObservations {
        features: &[1.0],
        ..masks
    };
    assert_eq!(err_name(m.integrate_frame(&f, &bad, 0)), "mask_features");
    assert_eq!(m.octree.num_base_voxels(), 0);
    assert!(m.integrate_frame(&f, &masks, 0).is_ok());
    assert_eq!(m.octree.num_base_voxels(), 4); // camera x and y straddle 0: 2 x 2 voxels at z = 1
}

/// Random labelled points in a 4 m cube (with voxel size 0.25 m): many voxels, disagreeing masks, splits.
fn random_cloud(seed: u64, n: usize, masks: usize) -> (Vec<Vec3>, Vec<i32>, Vec<f32>) {
    let u = |i: u64, k: u64| o2v_core::raycast::uniform01(seed, i, k);
    let pts: Vec<Vec3> = (0..n as u64)
        .map(|i| Vec3::new(u(i, 0), u(i, 1), u(i, 2)) * 4.0)
        .collect();
    let labels: Vec<i32> = (0..n as u64).map(|i| (u(i, 3) * masks as f32) as i32).collect();
    let feats: Vec<f32> = (0..masks as u64 * 2).map(|i| u(i, 9) - 0.5).collect();
    (pts, labels, feats)
}

fn budget_map(max_leaves: Option<usize>, max_feature_bytes: Option<usize>) -> VoxelMap {
    VoxelMap::new(MapConfig {
        voxel_size: 0.25,
        max_depth: 2,
        feature_dim: 2,
        num_scales: 1,
        split_min_pixels: 1,
        split_threshold: 0.9,
        max_leaves,
        max_feature_bytes,
        ..Default::default()
    })
    .unwrap()
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(24))]

    /// Whatever arrives, the map never holds more leaves or feature bytes than its budget, every refusal is
    /// counted, and a budget that is never reached changes nothing.
    #[test]
    fn the_budget_bounds_the_map(seed in 0u64..1000, max_leaves in 1usize..400, kib in 1usize..64) {
        let max_bytes = kib * 1024 / 8;
        let mut bounded = budget_map(Some(max_leaves), Some(max_bytes));
        let mut free = budget_map(None, None);
        let mut refused = 0;
        for frame in 0..6u64 {
            let (pts, labels, feats) = random_cloud(seed * 31 + frame, 400, 6);
            let conf = vec![1.0; 6];
            let masks = MaskObservations { label_maps: &labels, features: &feats, confidence: &conf };
            let s = bounded.integrate_points(&pts, &masks, frame as u32).unwrap();
            free.integrate_points(&pts, &masks, frame as u32).unwrap();
            prop_assert!(bounded.octree.num_leaves() <= max_leaves);
            prop_assert!(bounded.feature_bytes() <= max_bytes);
            prop_assert_eq!(s.pixels_used + s.budget_refused_points, 400);
            let b = s.budget_refused_voxels + s.budget_refused_splits + s.budget_refused_votes;
            prop_assert_eq!(s.budget_reached(), b > 0);
            refused += b;
        }
        if refused == 0 {
            prop_assert_eq!(bounded.to_bytes(), free.to_bytes());
        } else {
            prop_assert!(bounded.budget_status().max_leaves == Some(max_leaves));
        }
    }
}

#[test]
fn the_leaf_budget_keeps_the_voxels_nearest_to_the_camera() {
    // a 1 x 3 image looking down +z: pixels at depth 1 m (near) and 10 m (far), voxels of 1 m
    let mut m = VoxelMap::new(MapConfig {
        voxel_size: 1.0,
        feature_dim: 2,
        num_scales: 1,
        max_leaves: Some(1),
        ..Default::default()
    })
    .unwrap();
    let depth = [10.0, 1.5, 10.0];
    let f = DepthFrame {
        depth: &depth,
        width: 3,
        height: 1,
        intrinsics: [100.0, 0.0, 1.0, 0.0, 100.0, 0.0, 0.0, 0.0, 1.0],
        pose: IDENTITY,
    };
    let masks = MaskObservations {
        label_maps: &[0, 0, 0],
        features: &[1.0, 0.0],
        confidence: &[1.0],
    };
    let s = m.integrate_frame(&f, &masks, 0).unwrap();
    // the far pixels fall in two voxels (x = -0.1 and x = 0.1 m): both refused
    assert_eq!(
        (s.voxels_allocated, s.budget_refused_voxels, s.budget_refused_points),
        (1, 2, 2)
    );
    assert_eq!(s.pixels_used, 1);
    assert_eq!(m.octree.base_of_point(Vec3::new(0.0, 0.0, 1.5)), Some(0));
    // the map is full: the next frame adds no voxel but still votes into the one it has
    let s = m.integrate_frame(&f, &masks, 1).unwrap();
    assert_eq!((s.voxels_allocated, s.votes, s.budget_refused_voxels), (0, 1, 2));
    assert!(m.budget_status().is_full());
}

#[test]
fn a_refused_split_leaves_the_leaf_whole_with_the_votes() {
    let (pts, labels) = two_mask_points(5, 5);
    let feats = angle_features(std::f32::consts::FRAC_PI_2); // orthogonal: the voxel wants to split
    let mut m = map(1, 1, 1);
    m.config.max_leaves = Some(7); // one leaf now, a split would make 8
    let s = integrate(&mut m, &pts, &labels, &feats);
    assert_eq!((s.splits, s.budget_refused_splits, s.votes), (0, 1, 2));
    assert_eq!(m.octree.num_leaves(), 1);
    assert_eq!(m.queues.entries(0, 0).weights, vec![5.0, 5.0]);
}

#[test]
fn the_feature_budget_admits_the_heaviest_new_queues() {
    // two voxels: 6 points of mask 0 in voxel 0, 2 points of mask 1 in voxel 1; room for one queue block
    let mut m = map(0, 1, 1);
    let block = o2v_core::budget::block_bytes(&m.config);
    m.config.max_feature_bytes = Some(block);
    let mut pts = vec![Vec3::new(0.5, 0.5, 0.5); 6];
    pts.extend([Vec3::new(1.5, 0.5, 0.5); 2]);
    let labels = [0, 0, 0, 0, 0, 0, 1, 1];
    let s = integrate(&mut m, &pts, &labels, &[1.0, 0.0, 0.0, 1.0]);
    assert_eq!((s.votes, s.budget_refused_votes), (1, 1));
    assert_eq!(m.queues.entries(0, 0).weights, vec![6.0]);
    assert!(m.queues.entries(1, 0).weights.is_empty());
    assert_eq!(m.feature_bytes(), block);
    // an instance no longer fits either
    let out = m
        .observe_instances(&[1.0, 0.0], &[1.0], &[0, 30], &[Vec3::ONE; 30], 0)
        .unwrap();
    assert_eq!(out[0], o2v_core::ObservationResult::Refused);
}
