//! Ray traversal against a brute-force slab test of every allocated voxel, and the sampling helpers' contracts.

use glam::{IVec3, Vec3};
use o2v_core::raycast::{RayHits, RaySampling};
use o2v_core::Octree;
use proptest::prelude::*;

/// Brute force: slab test of every allocated voxel's box with the same plane formula as the traversal, keep the
/// positive-length ones, sort by entry.
fn brute_force(t: &Octree, o: Vec3, d: Vec3, t_max: f32) -> Vec<(i64, f32, f32)> {
    let s = t.voxel_size();
    let plane = |k: i32| k as f32 * s;
    let (oa, da) = (o.to_array(), d.to_array());
    let mut hits = Vec::new();
    'voxels: for (id, b) in t.bases().iter().enumerate() {
        let k = b.key.to_array();
        let (mut near, mut far) = (0.0f32, t_max);
        for i in 0..3 {
            let inv = 1.0 / da[i];
            if da[i] == 0.0 || !inv.is_finite() {
                if !(plane(k[i]) <= oa[i] && oa[i] < plane(k[i] + 1)) {
                    continue 'voxels;
                }
                continue;
            }
            let a = (plane(k[i]) - oa[i]) * inv;
            let c = (plane(k[i] + 1) - oa[i]) * inv;
            near = near.max(a.min(c));
            far = far.min(a.max(c));
        }
        if near < far {
            hits.push((id as i64, near, far));
        }
    }
    hits.sort_by(|a, b| a.1.total_cmp(&b.1));
    hits
}

fn ray_hits(h: &RayHits, r: usize) -> Vec<(i64, f32, f32)> {
    let (a, b) = (h.offsets[r] as usize, h.offsets[r + 1] as usize);
    (a..b).map(|i| (h.voxel_ids[i], h.t_near[i], h.t_far[i])).collect()
}

fn octree(voxel_size: f32, keys: &[(i32, i32, i32)]) -> Octree {
    let mut t = Octree::new(voxel_size, 1).unwrap();
    t.allocate_keys(keys.iter().map(|&(x, y, z)| IVec3::new(x, y, z)));
    t
}

/// A random ray: origin near the map (sometimes exactly on grid planes), direction with some components zeroed
/// (axis-parallel rays) and any length, and t_max.
fn ray_strategy(s: f32) -> impl Strategy<Value = (Vec3, Vec3, f32)> {
    let coord = prop_oneof![
        3 => (-7.0f32..7.0).prop_map(move |x| x * s),
        1 => (-7i32..7).prop_map(move |k| k as f32 * s),
    ];
    let comp = prop_oneof![3 => -2.0f32..2.0, 1 => Just(0.0f32)];
    (
        coord.clone(),
        coord.clone(),
        coord,
        comp.clone(),
        comp.clone(),
        comp,
        0.0f32..30.0,
    )
        .prop_filter("non-zero direction", |r| r.3 != 0.0 || r.4 != 0.0 || r.5 != 0.0)
        .prop_map(|(x, y, z, a, b, c, t)| (Vec3::new(x, y, z), Vec3::new(a, b, c), t))
}

fn map_strategy() -> impl Strategy<Value = (f32, Vec<(i32, i32, i32)>)> {
    (
        prop_oneof![Just(0.16f32), Just(0.1), Just(0.25), Just(1.0)],
        prop::collection::vec((-4i32..4, -4i32..4, -4i32..4), 0..80),
    )
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    #[test]
    fn traversal_equals_brute_force(
        (s, keys) in map_strategy(),
        rays in prop::collection::vec(ray_strategy(0.16), 1..40),
        far in any::<bool>(),
    ) {
        // a far voxel makes the bounding box too large for the occupancy bitmap: the hash-only path
        let mut keys = keys;
        if far {
            keys.push((700, -700, 700));
        }
        let t = octree(s, &keys);
        // scale the rays to this voxel size
        let k = s / 0.16;
        let origins: Vec<Vec3> = rays.iter().map(|r| r.0 * k).collect();
        let dirs: Vec<Vec3> = rays.iter().map(|r| r.1).collect();
        let t_max: Vec<f32> = rays.iter().map(|r| r.2 * k).collect();
        let h = t.raycast(&origins, &dirs, &t_max).unwrap();
        prop_assert_eq!(h.num_rays(), rays.len());
        prop_assert_eq!(h.truncated_rays, 0);
        for r in 0..rays.len() {
            let want = brute_force(&t, origins[r], dirs[r], t_max[r]);
            // same voxels, same order, bit-identical parameters (one plane formula for both)
            prop_assert_eq!(ray_hits(&h, r), want, "ray {} o={} d={} t_max={}", r, origins[r], dirs[r], t_max[r]);
        }
    }

    #[test]
    fn dense_block_is_crossed_without_gaps(
        o in (-1.0f32..5.0, -1.0f32..5.0, -1.0f32..5.0),
        d in (-1.0f32..1.0, -1.0f32..1.0, -1.0f32..1.0),
    ) {
        // inside a fully allocated block the crossed intervals are contiguous: t_far of one = t_near of the next
        let keys: Vec<(i32, i32, i32)> =
            (0..4).flat_map(|x| (0..4).flat_map(move |y| (0..4).map(move |z| (x, y, z)))).collect();
        let t = octree(1.0, &keys);
        let d = Vec3::new(d.0, d.1, d.2);
        prop_assume!(d.length() > 1e-3);
        let h = t.raycast(&[Vec3::new(o.0, o.1, o.2)], &[d], &[100.0]).unwrap();
        for w in 0..h.len().saturating_sub(1) {
            prop_assert_eq!(h.t_far[w], h.t_near[w + 1]);
        }
        for w in 0..h.len() {
            prop_assert!(h.t_near[w] < h.t_far[w]);
        }
    }

    #[test]
    fn sampling_contracts(
        (s, keys) in map_strategy(),
        rays in prop::collection::vec(ray_strategy(0.16), 1..30),
        k in 0usize..12,
        j in 0usize..6,
        band in 0.0f32..0.3,
        seed in any::<u64>(),
        jitter in any::<bool>(),
    ) {
        let t = octree(s, &keys);
        let sc = s / 0.16;
        let origins: Vec<Vec3> = rays.iter().map(|r| r.0 * sc).collect();
        let dirs: Vec<Vec3> = rays.iter().map(|r| r.1).collect();
        let t_max: Vec<f32> = rays.iter().map(|r| r.2 * sc).collect();
        // some rays without a depth
        let depth: Vec<f32> = (0..rays.len())
            .map(|i| match i % 4 { 0 => f32::NAN, 1 => 0.0, _ => 0.5 + i as f32 * 0.1 })
            .collect();
        let cfg = RaySampling { n_stratified: k, n_surface: j, surface_band: band, seed, jitter };
        let smp = t.sample_rays(&origins, &dirs, &t_max, &depth, &cfg).unwrap();
        let n = k + j;
        prop_assert_eq!(smp.samples_per_ray, n);
        prop_assert_eq!(smp.t.len(), rays.len() * n);
        prop_assert_eq!(smp.valid.len(), rays.len() * n);
        // stratified-only and surface-only runs identify which sample is which
        let strat = t.sample_rays(&origins, &dirs, &t_max, &depth, &RaySampling { n_surface: 0, ..cfg.clone() }).unwrap();
        let hits = t.raycast(&origins, &dirs, &t_max).unwrap();
        for r in 0..rays.len() {
            let row = &smp.t[r * n..(r + 1) * n];
            let vrow = &smp.valid[r * n..(r + 1) * n];
            let m = vrow.iter().filter(|&&v| v).count();
            // valid first and sorted, invalid last at t_max
            prop_assert!(vrow[..m].iter().all(|&v| v));
            prop_assert!(row[..m].windows(2).all(|w| w[0] <= w[1]), "row {:?}", row);
            prop_assert!(row[m..].iter().all(|&x| x == t_max[r]));
            let iv = ray_hits(&hits, r);
            let has_depth = depth[r].is_finite() && depth[r] > 0.0;
            let want_valid = if iv.is_empty() { 0 } else { k } + if has_depth { j } else { 0 };
            prop_assert_eq!(m, want_valid);
            // stratified: inside the crossed intervals, one per bin of crossed length
            let srow = &strat.t[r * k..(r + 1) * k];
            let svalid = &strat.valid[r * k..(r + 1) * k];
            if iv.is_empty() {
                prop_assert!(svalid.iter().all(|&v| !v));
                continue;
            }
            prop_assert!(svalid.iter().all(|&v| v));
            let total: f64 = iv.iter().map(|h| (h.2 - h.1) as f64).sum();
            for (b, &x) in srow.iter().enumerate() {
                let inside = iv.iter().position(|h| h.1 <= x && x <= h.2);
                prop_assert!(inside.is_some(), "sample {} outside {:?}", x, iv);
                let v = inside.unwrap();
                let cum: f64 = iv[..v].iter().map(|h| (h.2 - h.1) as f64).sum::<f64>() + (x - iv[v].1) as f64;
                let bin = total / k as f64;
                let tol = 1e-5 * (1.0 + iv.last().unwrap().2 as f64);
                prop_assert!(cum >= b as f64 * bin - tol && cum <= (b + 1) as f64 * bin + tol,
                    "sample {} at crossed length {} not in bin {} of {}", x, cum, b, bin);
                if !jitter {
                    prop_assert!((cum - (b as f64 + 0.5) * bin).abs() <= tol);
                }
            }
            // surface samples: the valid samples not stratified lie in the band, one per sub-bin
            if has_depth && j > 0 {
                let d = depth[r] as f64;
                let (lo, hi) = ((1.0 - band as f64) * d, (1.0 + band as f64) * d);
                let mut rest: Vec<f32> = row[..m].to_vec();
                for &x in srow {
                    let p = rest.iter().position(|&y| y == x).unwrap();
                    rest.remove(p);
                }
                prop_assert_eq!(rest.len(), j);
                let w = (hi - lo) / j as f64;
                for (b, &x) in rest.iter().enumerate() {
                    let x = x as f64;
                    prop_assert!(x >= lo + b as f64 * w - 1e-5 * d && x <= lo + (b + 1) as f64 * w + 1e-5 * d);
                }
            }
        }
        // determinism: same inputs and seed -> same samples, also on a single thread
        let again = t.sample_rays(&origins, &dirs, &t_max, &depth, &cfg).unwrap();
        prop_assert_eq!(&again, &smp);
        let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
        let single = pool.install(|| t.sample_rays(&origins, &dirs, &t_max, &depth, &cfg).unwrap());
        prop_assert_eq!(&single, &smp);
    }
}

#[test]
fn axis_parallel_ray_on_a_grid_plane_takes_the_upper_cell() {
    // voxels (0,0,0) and (0,-1,0): a ray along +x on the plane y = 0 lies in the half-open cell y in [0, s)
    let t = octree(0.5, &[(0, 0, 0), (0, -1, 0)]);
    let h = t.raycast(&[Vec3::new(-1.0, 0.0, 0.25)], &[Vec3::X], &[5.0]).unwrap();
    assert_eq!(h.voxel_ids, vec![0]);
    assert_eq!((h.t_near[0], h.t_far[0]), (1.0, 1.5));
}

#[test]
fn ray_starting_inside_a_voxel_and_ending_inside_another() {
    let t = octree(1.0, &[(0, 0, 0), (1, 0, 0), (2, 0, 0)]);
    let h = t
        .raycast(&[Vec3::new(0.25, 0.5, 0.5)], &[Vec3::new(1.0, 0.0, 0.0)], &[1.5])
        .unwrap();
    assert_eq!(h.voxel_ids, vec![0, 1]);
    assert_eq!(h.t_near, vec![0.0, 0.75]);
    assert_eq!(h.t_far, vec![0.75, 1.5]);
    // backwards along -x from inside voxel 2
    let h = t
        .raycast(&[Vec3::new(2.5, 0.5, 0.5)], &[Vec3::new(-2.0, 0.0, 0.0)], &[10.0])
        .unwrap();
    assert_eq!(h.voxel_ids, vec![2, 1, 0]);
    assert_eq!(h.t_near, vec![0.0, 0.25, 0.75]);
    assert_eq!(h.t_far, vec![0.25, 0.75, 1.25]);
}

#[test]
fn diagonal_through_an_edge_skips_the_zero_length_cells() {
    // all four cells around the edge x = y = 1 are allocated; the diagonal crosses only (0,0) and (1,1)
    let t = octree(1.0, &[(0, 0, 0), (1, 0, 0), (0, 1, 0), (1, 1, 0)]);
    let h = t
        .raycast(&[Vec3::new(0.5, 0.5, 0.5)], &[Vec3::new(1.0, 1.0, 0.0)], &[1.0])
        .unwrap();
    assert_eq!(h.voxel_ids, vec![0, 3]);
    assert_eq!(h.t_near, vec![0.0, 0.5]);
    assert_eq!(h.t_far, vec![0.5, 1.0]);
    assert_eq!(h.steps, 3); // (0,0), the zero-length (1,0), then (1,1)
}

#[test]
fn rays_missing_the_map_and_empty_maps_cost_no_steps() {
    let t = octree(0.16, &[(0, 0, 0)]);
    let h = t.raycast(&[Vec3::new(10.0, 10.0, 10.0)], &[Vec3::X], &[100.0]).unwrap();
    assert_eq!((h.offsets.clone(), h.steps), (vec![0, 0], 0));
    let empty = Octree::new(0.16, 1).unwrap();
    let h = empty
        .raycast(&[Vec3::ZERO, Vec3::ONE], &[Vec3::X, Vec3::Y], &[1.0, 1.0])
        .unwrap();
    assert_eq!(h.offsets, vec![0, 0, 0]);
    let s = empty
        .sample_rays(&[Vec3::ZERO], &[Vec3::X], &[3.0], &[1.0], &RaySampling::default())
        .unwrap();
    assert_eq!(s.valid.iter().filter(|&&v| v).count(), 8); // only the surface samples
    assert!(s.t[8..].iter().all(|&x| x == 3.0));
}

#[test]
fn long_rays_through_a_far_spread_map_stop_at_the_step_limit() {
    let t = octree(0.01, &[(0, 0, 0), (100_000, 0, 0)]);
    let h = t
        .raycast(&[Vec3::new(-1.0, 0.005, 0.005)], &[Vec3::X], &[2000.0])
        .unwrap();
    assert_eq!(h.truncated_rays, 1);
    assert_eq!(h.steps, o2v_core::raycast::MAX_STEPS_PER_RAY as u64);
    assert_eq!(h.voxel_ids, vec![0]);
}

#[test]
fn bad_inputs_name_the_argument() {
    let t = octree(0.16, &[(0, 0, 0)]);
    let err = |r: o2v_core::Result<RayHits>| r.unwrap_err().to_string();
    assert!(err(t.raycast(&[Vec3::ZERO], &[Vec3::ZERO], &[1.0])).contains("`directions`"));
    assert!(err(t.raycast(&[Vec3::ZERO], &[Vec3::new(f32::INFINITY, 0.0, 0.0)], &[1.0])).contains("`directions`"));
    assert!(err(t.raycast(&[Vec3::new(f32::NAN, 0.0, 0.0)], &[Vec3::X], &[1.0])).contains("`origins`"));
    assert!(err(t.raycast(&[Vec3::ZERO], &[Vec3::X], &[f32::NAN])).contains("`t_max`"));
    assert!(err(t.raycast(&[Vec3::ZERO], &[Vec3::X], &[-1.0])).contains("`t_max`"));
    assert!(err(t.raycast(&[Vec3::ZERO], &[Vec3::X, Vec3::Y], &[1.0])).contains("`directions`"));
    assert!(err(t.raycast(&[Vec3::ZERO], &[Vec3::X], &[1.0, 2.0])).contains("`t_max`"));
    let cfg = RaySampling::default();
    let e = t
        .sample_rays(&[Vec3::ZERO], &[Vec3::X], &[1.0], &[], &cfg)
        .unwrap_err()
        .to_string();
    assert!(e.contains("`depth`"));
    let bad = RaySampling {
        surface_band: 1.5,
        ..cfg
    };
    let e = t
        .sample_rays(&[Vec3::ZERO], &[Vec3::X], &[1.0], &[1.0], &bad)
        .unwrap_err()
        .to_string();
    assert!(e.contains("`surface_band`"));
}
