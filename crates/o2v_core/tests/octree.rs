//! Octree allocation, ids, splitting and trilinear lookup properties.

use glam::{IVec3, Vec3};
use o2v_core::Octree;
use o2v_core::key::{corner_offset, voxel_key};
use proptest::prelude::*;
use std::collections::HashSet;

fn pt() -> impl Strategy<Value = Vec3> {
    (-2.0f32..2.0, -2.0f32..2.0, -1.0f32..1.0).prop_map(|(x, y, z)| Vec3::new(x, y, z))
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    /// Allocation creates exactly the distinct keys, corners are shared and unique, ids are append-only.
    #[test]
    fn allocation_matches_distinct_keys(points in prop::collection::vec(pt(), 1..200), more in prop::collection::vec(pt(), 1..50)) {
        let s = 0.16;
        let mut t = Octree::new(s, 1).unwrap();
        t.allocate_points(&points);
        let keys: HashSet<IVec3> = points.iter().map(|&p| voxel_key(p, s).unwrap()).collect();
        prop_assert_eq!(t.num_base_voxels(), keys.len());
        let corners: HashSet<IVec3> = keys.iter().flat_map(|&k| (0..8).map(move |i| k + corner_offset(i))).collect();
        prop_assert_eq!(t.num_corners(), corners.len());
        for (b, base) in t.bases().iter().enumerate() {
            prop_assert_eq!(t.base_id(base.key), Some(b as u32));
            for i in 0..8 {
                prop_assert_eq!(t.corner_keys()[base.corners[i] as usize], base.key + corner_offset(i));
            }
        }
        // append-only: old ids keep their keys after more allocation
        let before: Vec<IVec3> = t.bases().iter().map(|b| b.key).collect();
        let corners_before: Vec<IVec3> = t.corner_keys().to_vec();
        t.allocate_points(&more);
        for (b, k) in before.iter().enumerate() {
            prop_assert_eq!(t.bases()[b].key, *k);
        }
        prop_assert_eq!(&t.corner_keys()[..corners_before.len()], &corners_before[..]);
    }

    /// Trilinear weights sum to 1 and reproduce any linear function of the corner positions exactly.
    #[test]
    fn trilinear_reproduces_linear_functions(points in prop::collection::vec(pt(), 1..100), a in -3.0f32..3.0, b in -3.0f32..3.0, c in -3.0f32..3.0, d in -1.0f32..1.0) {
        let mut t = Octree::new(0.16, 1).unwrap();
        t.allocate_points(&points);
        let f = |p: Vec3| a * p.x + b * p.y + c * p.z + d;
        let r = t.trilinear(&points);
        for (n, &p) in points.iter().enumerate() {
            prop_assert!(r.valid[n]);
            let w = &r.weights[n * 8..n * 8 + 8];
            prop_assert!((w.iter().sum::<f32>() - 1.0).abs() < 1e-5);
            prop_assert!(w.iter().all(|&x| (0.0..=1.0).contains(&x)));
            let interp: f32 = (0..8).map(|i| w[i] * f(t.corner_position(r.corner_ids[n * 8 + i] as u32))).sum();
            prop_assert!((interp - f(p)).abs() < 1e-4, "interp {} vs {}", interp, f(p));
        }
    }

    /// Points in split voxels map to the child that contains them.
    #[test]
    fn split_children_contain_their_points(points in prop::collection::vec(pt(), 1..100)) {
        let mut t = Octree::new(0.16, 2).unwrap();
        t.allocate_points(&points);
        for b in 0..t.num_base_voxels() as u32 {
            let root = t.bases()[b as usize].root;
            let kids = t.split(root).unwrap();
            if b % 2 == 0 {
                t.split(kids[3]).unwrap();
            }
        }
        for &p in &points {
            let leaf = t.leaf_of_point(p).unwrap();
            prop_assert!(t.nodes()[leaf as usize].is_leaf());
            let c = t.node_center(leaf);
            let h = 0.5 * t.node_size(leaf) + 1e-5;
            prop_assert!((p - c).abs().max_element() <= h, "point {:?} outside leaf {} at {:?}", p, leaf, c);
        }
    }
}

/// The child of `node` that holds `point` by the floor-and-clamp rule of the numpy reference
/// (`clip(floor(p / child_size) - 2 * coord, 0, 1)` per axis).
fn child_by_floor(t: &Octree, node: u32, point: Vec3) -> u32 {
    let n = &t.nodes()[node as usize];
    let q = point / (t.voxel_size() / (1u32 << (n.depth + 1)) as f32);
    let g = IVec3::new(q.x.floor() as i32, q.y.floor() as i32, q.z.floor() as i32);
    let rel = (g - n.coord * 2).clamp(IVec3::ZERO, IVec3::ONE);
    n.first_child + (rel.x | (rel.y << 1) | (rel.z << 2)) as u32
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    /// The comparison-based child locator agrees with floor-and-clamp at every level, near the origin and far from it
    /// (where child coordinates no longer fit f32 integers exactly), for points inside and just outside the node.
    #[test]
    fn child_locator_matches_floor_and_clamp(
        offsets in prop::collection::vec((-0.1f32..1.1, -0.1f32..1.1, -0.1f32..1.1), 1..40),
        far in prop::sample::select(vec![0.0f32, 3.0e4, -1.2e5, 9.0e5]),
    ) {
        let s = 0.16;
        let mut t = Octree::new(s, 6).unwrap();
        let base_point = Vec3::new(far, -far, 0.5 * far);
        let key = voxel_key(base_point, s).unwrap();
        t.allocate_keys([key]);
        let mut node = t.bases()[0].root;
        for _ in 0..6 {
            let kids = t.split(node).unwrap();
            let size = t.node_size(node);
            let origin = t.node_center(node) - Vec3::splat(0.5 * size);
            for &(x, y, z) in &offsets {
                let p = origin + Vec3::new(x, y, z) * size;
                prop_assert_eq!(t.child_containing(node, p), child_by_floor(&t, node, p), "point {:?}", p);
            }
            node = kids[(offsets[0].0 > 0.5) as usize];
        }
    }
}

#[test]
fn split_errors_and_leaf_counts() {
    let mut t = Octree::new(0.5, 1).unwrap();
    t.allocate_points(&[Vec3::splat(0.1)]);
    assert_eq!(t.num_leaves(), 1);
    let kids = t.split(0).unwrap();
    assert_eq!(t.num_leaves(), 8);
    assert!(t.split(0).is_err(), "already split");
    assert!(t.split(kids[0]).is_err(), "at max_depth");
    assert!(t.split(99).is_err(), "unknown node");
    assert_eq!(t.leaf_ids(), (1..9).collect::<Vec<u32>>());
    assert!((t.node_size(kids[7]) - 0.25).abs() < 1e-7);
    assert!((t.node_center(kids[7]) - Vec3::splat(0.375)).length() < 1e-6);
}

#[test]
fn invalid_points_are_rejected() {
    let mut t = Octree::new(0.16, 1).unwrap();
    assert_eq!(
        t.allocate_points(&[
            Vec3::new(f32::NAN, 0.0, 0.0),
            Vec3::splat(f32::INFINITY),
            Vec3::splat(1e30)
        ]),
        0
    );
    let r = t.trilinear(&[Vec3::new(f32::NAN, 0.0, 0.0)]);
    assert_eq!(r.valid, vec![false]);
    assert!(Octree::new(0.0, 1).is_err());
    assert!(Octree::new(f32::NAN, 1).is_err());
    assert!(Octree::new(0.16, 9).is_err());
}
