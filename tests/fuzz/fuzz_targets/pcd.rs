//! Fuzz target: PCD point clouds (ascii, binary, binary_compressed with LZF).
//! The check, shared with the regression tests, is
//! `mobiscan_tests::fuzz::pcd` (tests/src/fuzz.rs).
#![no_main]

#[global_allocator]
static ALLOC: mobiscan_tests::fuzz::CappedAlloc = mobiscan_tests::fuzz::CappedAlloc;

libfuzzer_sys::fuzz_target!(|data: &[u8]| mobiscan_tests::fuzz::pcd(data));
