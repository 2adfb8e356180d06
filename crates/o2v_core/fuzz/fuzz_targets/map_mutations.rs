//! Structure-aware fuzzing of the map decoder: the input picks a seed map (first byte) and a list of field
//! mutations (17 bytes each, see `Op::parse`); the mutated map is written back with correct counts, length and
//! checksum so it reaches the section decoders, then checked (`check_map_bytes`: no panic, a refusal is a format
//! error, a loaded map holds no non-finite value and behaves when used).

#![no_main]

#[path = "../../tests/support/map_mutator.rs"]
mod map_mutator;

use libfuzzer_sys::fuzz_target;
use std::sync::OnceLock;

static SEEDS: OnceLock<Vec<(&'static str, map_mutator::Model)>> = OnceLock::new();

fuzz_target!(|data: &[u8]| {
    let seeds = SEEDS.get_or_init(map_mutator::seed_models);
    let Some((&first, rest)) = data.split_first() else {
        return;
    };
    let (name, model) = &seeds[first as usize % seeds.len()];
    let ops = map_mutator::Op::parse(rest);
    let bytes = map_mutator::apply(model, &ops);
    if let Err(why) = map_mutator::check_map_bytes(&bytes) {
        panic!("seed {name}, ops {ops:?}: {why}");
    }
});
