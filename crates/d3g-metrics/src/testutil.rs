//! Helpers of the unit tests.

/// A seeded linear congruential generator: each call gives the next number below `m`.
/// Small and without dependencies; the tests only need a fixed, varied sequence.
pub(crate) fn lcg(seed: u64) -> impl FnMut(u64) -> u64 {
    let mut state = seed;
    move |m: u64| {
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (state >> 33) % m
    }
}
