//! Fuzz target: PLAN.yaml (load, steps, YAML round trip).
//! The check, shared with the regression tests, is
//! `mobiscan_tests::fuzz::plan_yaml` (tests/src/fuzz.rs).
#![no_main]

#[global_allocator]
static ALLOC: mobiscan_tests::fuzz::CappedAlloc = mobiscan_tests::fuzz::CappedAlloc;

libfuzzer_sys::fuzz_target!(|data: &[u8]| mobiscan_tests::fuzz::plan_yaml(data));
