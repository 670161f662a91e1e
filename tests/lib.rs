//! Helpers shared by the integration tests: every test opens its own context (with the
//! validation layer when SAGO_VALIDATE=1, as in CI) and ends with [`finish`], which fails
//! on leaked buffers and validation errors.

use rand::SeedableRng;
use sago_engine::Context;

pub fn context() -> Context {
    match Context::new() {
        Ok(c) => c,
        Err(e) => panic!("these tests need a Vulkan device (lavapipe is enough): {e}"),
    }
}

/// Closes the context: no buffer may outlive the test, no validation error may have occurred.
pub fn finish(ctx: Context) {
    if let Err(e) = ctx.close() {
        panic!("teardown: {e}");
    }
}

pub fn rng(seed: u64) -> rand_pcg::Pcg64 {
    rand_pcg::Pcg64::seed_from_u64(seed)
}
