//! Profiling driver: integrates a synthetic 640x480 frame (50 masks, D=512, 3 scales) like `o2vmap bench core`,
//! and raycasts 100k rays through a room-sized map. Usage: `bench_frame [integrate|raycast|both|retrieval]
//! [repeats]`.
//!
//! `retrieval` measures the retrieval map's merge search in one process: the BVH of instance centroids (parry3d,
//! [`RetrievalMap::best_match`]) against scoring every instance ([`RetrievalMap::best_match_by_scan`], the code it
//! replaced, parallel from 64 instances at D = 512) and a one-thread scan, on the same candidates, after checking
//! that all choose the same instance for every candidate; one JSON line per map size.

use glam::Vec3;
use o2v_core::fusion::{DepthFrame, MaskObservations};
use o2v_core::retrieval::{CandidateBox, RetrievalMap};
use o2v_core::{FeaturePrecision, MapConfig, RetrievalConfig, VoxelMap};
use std::time::Instant;

struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f32 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 40) as f32 / (1u64 << 24) as f32
    }
    fn normal(&mut self) -> f32 {
        let (a, b) = (self.next().max(1e-7), self.next());
        (-2.0 * a.ln()).sqrt() * (std::f32::consts::TAU * b).cos()
    }
    fn unit(&mut self, n: usize) -> Vec<f32> {
        let v: Vec<f32> = (0..n).map(|_| self.normal()).collect();
        let norm = o2v_core::features::dot(&v, &v).sqrt();
        v.into_iter().map(|x| x / norm).collect()
    }
}

fn integrate(reps: usize) {
    let (h, w) = (480usize, 640usize);
    let mut rng = Rng(0x1234_5678_9abc_def1);
    let mut depth = vec![0f32; h * w];
    let mut labels = vec![0i32; 3 * h * w];
    for v in 0..h {
        for u in 0..w {
            let mut d = 2.5 + 0.4 * (u as f32 / 90.0).sin() + 0.3 * (v as f32 / h as f32);
            let (du, dv) = (u as i64 - 320, v as i64 - 260);
            if du * du + dv * dv < 120 * 120 {
                d -= 0.8;
            }
            if rng.next() < 0.05 {
                d = 0.0;
            }
            depth[v * w + u] = d;
            let i = v * w + u;
            let unl = rng.next() < 0.03;
            labels[i] = if unl { -1 } else { ((v * 5 / h) * 6 + u * 6 / w) as i32 };
            labels[h * w + i] = if unl {
                -1
            } else {
                (30 + (v * 3 / h) * 5 + u * 5 / w) as i32
            };
            labels[2 * h * w + i] = if unl { -1 } else { (45 + u * 5 / w) as i32 };
        }
    }
    let feats: Vec<f32> = (0..50 * 512).map(|_| rng.normal()).collect();
    let conf: Vec<f32> = (0..50).map(|_| 0.5 + 0.5 * rng.next()).collect();
    let frame = DepthFrame {
        depth: &depth,
        width: w,
        height: h,
        intrinsics: [585.0, 0.0, 320.0, 0.0, 585.0, 240.0, 0.0, 0.0, 1.0],
        pose: [
            1.0, 0.0, 0.0, 0.3, 0.0, 1.0, 0.0, -0.2, 0.0, 0.0, 1.0, 0.1, 0.0, 0.0, 0.0, 1.0,
        ],
    };
    let masks = MaskObservations {
        label_maps: &labels,
        features: &feats,
        confidence: &conf,
    };
    let config = MapConfig {
        voxel_size: 0.16,
        max_depth: 1,
        feature_dim: 512,
        num_scales: 3,
        feature_precision: FeaturePrecision::F32,
        ..Default::default()
    };
    let mut times = Vec::new();
    for _ in 0..reps {
        let t = Instant::now();
        let mut map = VoxelMap::new(config.clone()).unwrap();
        let stats = map.integrate_frame(&frame, &masks, 0).unwrap();
        times.push(t.elapsed().as_secs_f64() * 1e3);
        std::hint::black_box(stats);
    }
    times.sort_by(f64::total_cmp);
    println!(
        "integrate_frame median {:.2} ms, min {:.2} ms",
        times[reps / 2],
        times[0]
    );
}

fn raycast(reps: usize) {
    let mut rng = Rng(0x9e37_79b9_7f4a_7c15);
    let mut pts = Vec::new();
    for _ in 0..300_000 {
        let mut p = Vec3::new(rng.next() * 6.0, rng.next() * 5.0, rng.next() * 3.0);
        match (rng.next() * 5.0) as u32 {
            0 => p.x = 0.0,
            1 => p.x = 6.0,
            2 => p.y = 0.0,
            3 => p.y = 5.0,
            _ => p.z = 0.0,
        }
        pts.push(p);
    }
    let mut map = VoxelMap::new(MapConfig {
        voxel_size: 0.16,
        ..Default::default()
    })
    .unwrap();
    map.octree.allocate_points(&pts);
    let n = 100_000;
    let mut o = Vec::with_capacity(n);
    let mut d = Vec::with_capacity(n);
    for _ in 0..n {
        o.push(Vec3::new(
            0.5 + 5.0 * rng.next(),
            0.5 + 4.0 * rng.next(),
            0.3 + 2.4 * rng.next(),
        ));
        d.push(Vec3::new(rng.normal(), rng.normal(), rng.normal()).normalize());
    }
    let tmax = vec![12.0f32; n];
    let mut times = Vec::new();
    for _ in 0..reps {
        let t = Instant::now();
        let r = map.raycast(&o, &d, &tmax);
        times.push(t.elapsed().as_secs_f64() * 1e3);
        std::hint::black_box(r.unwrap());
    }
    times.sort_by(f64::total_cmp);
    println!("raycast median {:.2} ms, min {:.2} ms", times[reps / 2], times[0]);
}

/// The scan on one thread with the vectorised dot product: what a scan costs without threads.
fn scan_serial(r: &RetrievalMap, f: &[f32], c: Vec3) -> Option<(u32, f32)> {
    let t = r.table();
    let eps = r.config.distance_eps;
    let mut best: Option<(u32, f32)> = None;
    for (i, (row, ci)) in t.features.chunks_exact(r.dim()).zip(&t.centroids).enumerate() {
        let s = o2v_core::features::dot(row, f) / ci.distance(c).max(eps);
        if best.is_none_or(|(_, bs)| s > bs) {
            best = Some((i as u32, s));
        }
    }
    best.filter(|&(_, s)| s > r.config.alpha)
}

/// A merge search: the instance a candidate (unit feature, centroid) merges into, with its score.
type MergeSearch<'a> = dyn Fn(&[f32], Vec3) -> Option<(u32, f32)> + 'a;

fn median_ns(reps: usize, mut f: impl FnMut() -> usize) -> f64 {
    let mut times = Vec::new();
    for _ in 0..reps {
        let t = Instant::now();
        std::hint::black_box(f());
        times.push(t.elapsed().as_nanos() as f64);
    }
    times.sort_by(f64::total_cmp);
    times[times.len() / 2]
}

fn retrieval(reps: usize) {
    const DIM: usize = 512;
    const CANDIDATES: usize = 200;
    let mut rng = Rng(0x9e37_79b9_7f4a_7c15);
    for instances in [16usize, 64, 256, 1024, 4096, 16384] {
        // instances on a grid 0.5 m apart (none merge at alpha = 3 / m), random features
        let side = (instances as f32).cbrt().ceil() as usize;
        let config = RetrievalConfig {
            min_points: 1,
            ..Default::default()
        };
        let mut r = RetrievalMap::new(config, DIM);
        let mut boxes = Vec::new();
        let mut feats = Vec::new();
        for i in 0..instances {
            let (x, y, z) = (i % side, (i / side) % side, i / (side * side));
            let c = Vec3::new(x as f32, y as f32, z as f32) * 0.5;
            boxes.push(CandidateBox {
                centroid: c,
                extent_min: c - Vec3::splat(0.2),
                extent_max: c + Vec3::splat(0.2),
                point_count: 100,
            });
            feats.extend(rng.unit(DIM));
        }
        r.observe_instance_boxes(&feats, &vec![1.0; instances], &boxes, 0)
            .unwrap();
        assert_eq!(r.len(), instances);
        // candidates near an instance: two thirds with a similar feature (they merge), a third with another one
        let mut cands: Vec<(Vec<f32>, Vec3)> = Vec::new();
        for j in 0..CANDIDATES {
            let i = (rng.next() * instances as f32) as usize % instances;
            let jitter = Vec3::new(rng.next(), rng.next(), rng.next()) * 0.1;
            let noise = rng.unit(DIM);
            let own = &feats[i * DIM..(i + 1) * DIM];
            let mixed: Vec<f32> = own.iter().zip(&noise).map(|(a, b)| a + 0.3 * b).collect();
            let f = if j % 3 == 0 { noise } else { mixed };
            let norm = o2v_core::features::dot(&f, &f).sqrt();
            cands.push((f.into_iter().map(|x| x / norm).collect(), boxes[i].centroid + jitter));
        }
        let mut merges = 0;
        for (f, c) in &cands {
            let want = r.best_match_by_scan(f, *c);
            assert_eq!(r.best_match(f, *c), want, "the BVH search and the full scan disagree");
            assert_eq!(scan_serial(&r, f, *c).map(|m| m.0), want.map(|m| m.0));
            merges += want.is_some() as usize;
        }
        let count =
            |search: &MergeSearch| median_ns(reps, || cands.iter().filter(|(f, c)| search(f, *c).is_some()).count());
        let scan_ns = count(&|f, c| r.best_match_by_scan(f, c));
        let serial_ns = count(&|f, c| scan_serial(&r, f, c));
        let bvh_ns = count(&|f, c| r.best_match(f, c));
        let us = |ns: f64| ns / CANDIDATES as f64 / 1e3;
        println!(
            "{{\"instances\": {instances}, \"candidates\": {CANDIDATES}, \"merges\": {merges}, \
             \"scan_us_per_candidate\": {:.2}, \"serial_scan_us_per_candidate\": {:.2}, \
             \"bvh_us_per_candidate\": {:.2}, \"ratio_vs_scan\": {:.1}, \"ratio_vs_serial_scan\": {:.1}}}",
            us(scan_ns),
            us(serial_ns),
            us(bvh_ns),
            scan_ns / bvh_ns,
            serial_ns / bvh_ns
        );
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let what = args.get(1).map_or("both", |s| s.as_str());
    let reps = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(10);
    if what == "retrieval" {
        retrieval(reps);
        return;
    }
    if what != "raycast" {
        integrate(reps);
    }
    if what != "integrate" {
        raycast(reps);
    }
}
