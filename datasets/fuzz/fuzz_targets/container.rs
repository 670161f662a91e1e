//! Raw bytes into the container reader: never a panic; accepted files behave.
#![no_main]
use libfuzzer_sys::fuzz_target;
use sago_datasets::{ReadOptions, SceneFile};

#[path = "common.rs"]
mod common;

fuzz_target!(|data: &[u8]| {
    for verify in [true, false] {
        if let Ok(f) = SceneFile::from_bytes("fuzz.sago", data, ReadOptions { verify }) {
            common::exercise(&f);
        }
    }
});
