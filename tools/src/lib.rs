//! mobiscan's tools: benchmarks, data generators, and (later) the hardware
//! simulator and the end-to-end demo.
