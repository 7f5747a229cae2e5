//! Fuzz target: XYZ and XYZN text clouds.
//! The check, shared with the regression tests, is
//! `mobiscan_tests::fuzz::xyz` (tests/src/fuzz.rs).
#![no_main]

#[global_allocator]
static ALLOC: mobiscan_tests::fuzz::CappedAlloc = mobiscan_tests::fuzz::CappedAlloc;

libfuzzer_sys::fuzz_target!(|data: &[u8]| mobiscan_tests::fuzz::xyz(data));
