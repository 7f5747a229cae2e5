//! Registration (work in progress).
