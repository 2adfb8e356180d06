//! Byte-level fuzzing of the map decoder: the input is a map file (seed corpus: `tests/data/maps/`). It is checked
//! as it is (the frame checks) and with its payload re-framed with a correct length and checksum, so libFuzzer's
//! byte mutations reach the section decoders. Property: `check_map_bytes` (no panic, a refusal is a format error,
//! a loaded map holds no non-finite value and behaves when used).

#![no_main]

#[path = "../../tests/support/map_mutator.rs"]
mod map_mutator;

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Err(why) = map_mutator::check_map_bytes(data) {
        panic!("as given: {why}");
    }
    let payload = if data.len() >= 24 {
        &data[20..data.len() - 4]
    } else {
        data
    };
    let framed = o2v_core::persist::frame(payload);
    if let Err(why) = map_mutator::check_map_bytes(&framed) {
        panic!("re-framed: {why}");
    }
});
