//! Profiling driver: integrates a synthetic 640x480 frame (50 masks, D=512, 3 scales) like `o2vmap bench core`,
//! and raycasts 100k rays through a room-sized map. Usage: `bench_frame [integrate|raycast|both] [repeats]`.

use glam::Vec3;
use o2v_core::fusion::{DepthFrame, MaskObservations};
use o2v_core::{FeaturePrecision, MapConfig, VoxelMap};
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

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let what = args.get(1).map_or("both", |s| s.as_str());
    let reps = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(10);
    if what != "raycast" {
        integrate(reps);
    }
    if what != "integrate" {
        raycast(reps);
    }
}
