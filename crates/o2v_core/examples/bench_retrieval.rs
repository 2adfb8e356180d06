//! Measures the retrieval map's merge search, in one process: the BVH of instance centroids (parry3d,
//! [`RetrievalMap::best_match`]) against scoring every instance ([`RetrievalMap::scores`], the code it replaced),
//! on the same candidates, after checking that both choose the same instance for every candidate.
//! Usage: `bench_retrieval [repeats]`; prints one JSON line per map size.

use glam::Vec3;
use o2v_core::RetrievalConfig;
use o2v_core::retrieval::{CandidateBox, RetrievalMap};
use std::time::Instant;

const DIM: usize = 512;
const CANDIDATES: usize = 200;

struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f32 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 40) as f32 / (1u64 << 24) as f32
    }
    fn unit(&mut self, n: usize) -> Vec<f32> {
        let v: Vec<f32> = (0..n).map(|_| self.next() - 0.5).collect();
        let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
        v.into_iter().map(|x| x / norm).collect()
    }
}

fn boxed(c: Vec3) -> CandidateBox {
    CandidateBox {
        centroid: c,
        extent_min: c - Vec3::splat(0.2),
        extent_max: c + Vec3::splat(0.2),
        point_count: 100,
    }
}

/// The merge decision of the code before the BVH: score all instances, keep the best (ties: lowest id) above alpha.
fn scan(r: &RetrievalMap, f: &[f32], c: Vec3) -> Option<(u32, f32)> {
    r.scores(f, c)
        .into_iter()
        .enumerate()
        .fold(None, |acc: Option<(u32, f32)>, (i, s)| match acc {
            Some((_, bs)) if bs >= s => acc,
            _ => Some((i as u32, s)),
        })
        .filter(|&(_, s)| s > r.config.alpha)
}

/// The same scan on one thread with the vectorised dot product (the scan above goes parallel from 64 instances at
/// D = 512): what a tuned scan costs without threads.
fn scan_serial(r: &RetrievalMap, f: &[f32], c: Vec3) -> Option<(u32, f32)> {
    let t = r.table();
    let eps = r.config.distance_eps;
    let mut best: Option<(u32, f32)> = None;
    for (i, (row, ci)) in t.features.chunks_exact(DIM).zip(&t.centroids).enumerate() {
        let s = o2v_core::features::dot(row, f) / ci.distance(c).max(eps);
        if best.is_none_or(|(_, bs)| s > bs) {
            best = Some((i as u32, s));
        }
    }
    best.filter(|&(_, s)| s > r.config.alpha)
}

fn median_ns(repeats: usize, mut f: impl FnMut() -> usize) -> (f64, usize) {
    let mut times = Vec::new();
    let mut out = 0;
    for _ in 0..repeats {
        let t = Instant::now();
        out = f();
        times.push(t.elapsed().as_nanos() as f64);
    }
    times.sort_by(f64::total_cmp);
    (times[times.len() / 2], out)
}

fn main() {
    let repeats: usize = std::env::args().nth(1).and_then(|a| a.parse().ok()).unwrap_or(5);
    let mut rng = Rng(0x9e37_79b9_7f4a_7c15);
    for instances in [16usize, 64, 256, 1024, 4096, 16384] {
        // instances on a grid 0.5 m apart (none merge at alpha = 3 / m), random features
        let side = (instances as f32).cbrt().ceil() as usize;
        let mut r = RetrievalMap::new(
            RetrievalConfig {
                min_points: 1,
                ..Default::default()
            },
            DIM,
        );
        let mut centers = Vec::new();
        let mut feats = Vec::new();
        for i in 0..instances {
            let (x, y, z) = (i % side, (i / side) % side, i / (side * side));
            centers.push(Vec3::new(x as f32, y as f32, z as f32) * 0.5);
            feats.extend(rng.unit(DIM));
        }
        let boxes: Vec<CandidateBox> = centers.iter().map(|&c| boxed(c)).collect();
        r.observe_instance_boxes(&feats, &vec![1.0; instances], &boxes, 0)
            .unwrap();
        assert_eq!(r.len(), instances);
        // candidates: near an instance with a similar feature (merge), or with another feature (new)
        let mut cands: Vec<(Vec<f32>, Vec3)> = Vec::new();
        for j in 0..CANDIDATES {
            let i = (rng.next() * instances as f32) as usize % instances;
            let jitter = Vec3::new(rng.next(), rng.next(), rng.next()) * 0.1;
            let f = if j % 3 == 0 {
                rng.unit(DIM)
            } else {
                let noise = rng.unit(DIM);
                let mixed: Vec<f32> = feats[i * DIM..(i + 1) * DIM]
                    .iter()
                    .zip(&noise)
                    .map(|(a, b)| a + 0.3 * b)
                    .collect();
                let n = mixed.iter().map(|x| x * x).sum::<f32>().sqrt();
                mixed.into_iter().map(|x| x / n).collect()
            };
            cands.push((f, centers[i] + jitter));
        }
        let mut merges = 0;
        for (f, c) in &cands {
            let (a, b) = (scan(&r, f, *c), r.best_match(f, *c));
            assert_eq!(a, b, "the BVH search and the full scan disagree");
            merges += a.is_some() as usize;
        }
        let (scan_ns, _) = median_ns(repeats, || {
            cands.iter().filter(|(f, c)| scan(&r, f, *c).is_some()).count()
        });
        let (serial_ns, serial_merges) = median_ns(repeats, || {
            cands.iter().filter(|(f, c)| scan_serial(&r, f, *c).is_some()).count()
        });
        assert_eq!(serial_merges, merges);
        let (bvh_ns, _) = median_ns(repeats, || {
            cands.iter().filter(|(f, c)| r.best_match(f, *c).is_some()).count()
        });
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
