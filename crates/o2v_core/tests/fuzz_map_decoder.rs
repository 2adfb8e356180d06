//! Fuzzing of the map decoder on the stable toolchain: structure-aware mutations of the seed maps
//! (`tests/data/maps/`), written back with correct counts, length and checksum so they reach the section decoders
//! (see `support/map_mutator.rs`). Property: never a panic, every refusal a format error, and no map that loads
//! holds a non-finite value (or misbehaves when used). How to run longer: `crates/o2v_core/FUZZING.md`.
//!
//! - `mutated_maps_never_panic_nor_load_non_finite`: part of `cargo test`, `O2V_FUZZ_CASES` cases (default 400)
//!   from a fixed seed (`O2V_FUZZ_SEED` to change it).
//! - `fuzz_map_decoder_for_a_while` (ignored): runs for `O2V_FUZZ_SECONDS` (default 30) from a random seed and
//!   prints the counts; a failing input is written under the test's temporary folder and named in the panic.

mod support;

use proptest::prelude::*;
use proptest::strategy::ValueTree;
use proptest::test_runner::{Config, RngAlgorithm, TestRng, TestRunner};
use std::collections::BTreeMap;
use std::time::{Duration, Instant};
use support::map_mutator::{self, Model, Op, Outcome};

fn op() -> impl Strategy<Value = Op> {
    (any::<u8>(), any::<u32>(), any::<u32>(), any::<u64>()).prop_map(|(kind, field, index, value)| Op {
        kind,
        field,
        index,
        value,
    })
}

fn env_u64(name: &str) -> Option<u64> {
    std::env::var(name).ok().map(|v| {
        v.parse()
            .unwrap_or_else(|_| panic!("{name} must be a non-negative integer, got {v:?}"))
    })
}

#[derive(Debug, Default)]
struct Stats {
    cases: u64,
    loaded: u64,
    refused: BTreeMap<String, u64>,
}

impl Stats {
    fn report(&self, seed: u64, elapsed: Duration) -> String {
        format!(
            "map decoder fuzz: seed {seed}, {} cases in {:.1} s, 0 crashes, 0 loads with non-finite values; \
             loaded {}, refused by where: {:?}",
            self.cases,
            elapsed.as_secs_f64(),
            self.loaded,
            self.refused
        )
    }

    /// Every decoder was reached: refusals in each section and some loads.
    fn assert_reached_every_section(&self) {
        for s in ["CONF", "OCTR", "QUEU", "INST"] {
            assert!(
                self.refused.get(s).copied().unwrap_or(0) > 0,
                "no mutation was refused in {s}: {self:?}"
            );
        }
        assert!(self.loaded > 0, "no mutated map loaded: {self:?}");
    }
}

/// Mutate and check until `cases` cases or `duration` are done; panics on the first violation.
fn fuzz(seed: u64, cases: Option<u64>, duration: Option<Duration>) -> Stats {
    let seeds = map_mutator::seed_models();
    let mut key = [0u8; 32];
    key[..8].copy_from_slice(&seed.to_le_bytes());
    let mut runner = TestRunner::new_with_rng(Config::default(), TestRng::from_seed(RngAlgorithm::ChaCha, &key));
    let strategy = (0..seeds.len(), prop::collection::vec(op(), 1..8));
    let start = Instant::now();
    let mut stats = Stats::default();
    while cases.is_none_or(|n| stats.cases < n) && duration.is_none_or(|d| start.elapsed() < d) {
        let (which, ops) = strategy.new_tree(&mut runner).expect("strategy").current();
        let (name, model) = &seeds[which];
        let bytes = map_mutator::apply(model, &ops);
        match map_mutator::check_map_bytes(&bytes) {
            Ok(Outcome::Loaded) => stats.loaded += 1,
            Ok(Outcome::Refused(label)) => *stats.refused.entry(label).or_default() += 1,
            Err(why) => {
                let dir = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("fuzz-failures");
                std::fs::create_dir_all(&dir).unwrap();
                let path = dir.join(format!("seed{seed}-case{}.o2vmap", stats.cases));
                std::fs::write(&path, &bytes).unwrap();
                panic!(
                    "case {} (fuzz seed {seed}) from seed map {name} with ops {ops:?}: {why}\ninput written to {}",
                    stats.cases,
                    path.display()
                );
            }
        }
        stats.cases += 1;
    }
    stats
}

#[test]
fn mutated_maps_never_panic_nor_load_non_finite() {
    let seed = env_u64("O2V_FUZZ_SEED").unwrap_or(17);
    let cases = env_u64("O2V_FUZZ_CASES").unwrap_or(400);
    let start = Instant::now();
    let stats = fuzz(seed, Some(cases), None);
    println!("{}", stats.report(seed, start.elapsed()));
    if cases >= 400 {
        stats.assert_reached_every_section();
    }
}

/// The bounded run of CI (`O2V_FUZZ_SECONDS`, default 30) and the long run of FUZZING.md.
#[test]
#[ignore]
fn fuzz_map_decoder_for_a_while() {
    let seconds = env_u64("O2V_FUZZ_SECONDS").unwrap_or(30);
    let seed = env_u64("O2V_FUZZ_SEED").unwrap_or_else(|| {
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos() as u64)
            .unwrap_or(1)
    });
    let start = Instant::now();
    let stats = fuzz(seed, None, Some(Duration::from_secs(seconds)));
    println!("{}", stats.report(seed, start.elapsed()));
    stats.assert_reached_every_section();
}

/// Inputs the fuzz once failed on, each refused now by the decoder (tests/data/regressions).
#[test]
fn past_fuzz_failures_are_refused() {
    // seed 1797553324584439761, case 3315: an instance extent at 1e30 m loaded, then observing it again failed
    let bytes = include_bytes!("data/regressions/instance_extent_outside_grid.o2vmap");
    match o2v_core::VoxelMap::from_bytes(bytes) {
        Err(o2v_core::O2vError::Format(m)) => assert!(m.contains("extent_max") && m.contains("grid range"), "{m}"),
        other => panic!(
            "expected a format error naming extent_max, got {:?}",
            other.map(|_| "a map")
        ),
    }
    assert!(matches!(map_mutator::check_map_bytes(bytes), Ok(Outcome::Refused(_))));
}

#[test]
fn the_seed_maps_load_and_pass_the_checks() {
    for (name, bytes) in map_mutator::SEED_FILES {
        assert_eq!(map_mutator::check_map_bytes(bytes), Ok(Outcome::Loaded), "{name}");
    }
}

/// Indices of up to `n` elements spread over `0..len` (first and last included).
fn spread(len: usize, n: usize) -> Vec<usize> {
    if len <= n {
        return (0..len).collect();
    }
    (0..n).map(|i| i * (len - 1) / (n - 1)).collect()
}

/// Every float of every seed, set to NaN, +inf or -inf (with correct checksum), is refused by its section.
#[test]
fn a_non_finite_float_anywhere_is_refused_by_its_section() {
    use o2v_core::codec::FieldKind;
    let mut checked = 0;
    for (name, model) in map_mutator::seed_models() {
        let mut section = String::new();
        for (fi, field) in model.fields.iter().enumerate() {
            if field.kind == FieldKind::Tag {
                section = String::from_utf8_lossy(&field.bytes).into_owned();
                continue;
            }
            let values: [Vec<u8>; 3] = match field.kind {
                FieldKind::F32 | FieldKind::F32s => {
                    [f32::NAN, f32::INFINITY, f32::NEG_INFINITY].map(|v| v.to_le_bytes().to_vec())
                }
                FieldKind::F16s => [0x7E00u16, 0x7C00, 0xFC00].map(|v| v.to_le_bytes().to_vec()),
                _ => continue,
            };
            let size = field.element_size();
            for at in spread(field.len(), 16) {
                for v in &values {
                    let mut m: Model = model.clone();
                    m.fields[fi].bytes[at * size..(at + 1) * size].copy_from_slice(v);
                    let bytes = o2v_core::persist::frame(&m.payload());
                    let err = match o2v_core::VoxelMap::from_bytes(&bytes) {
                        Ok(_) => panic!("{name}: field {fi} ({:?}) element {at} = {v:?} loaded", field.kind),
                        Err(e) => e.to_string(),
                    };
                    assert!(
                        err.contains(&format!("section {section}")) && err.contains("finite"),
                        "{name}: field {fi} element {at}: {err}"
                    );
                    checked += 1;
                }
            }
        }
    }
    assert!(checked > 300, "only {checked} floats were checked");
}
