//! Spatial ordering and neighbour search.
//!
//! - [`morton`]: Morton (Z-order) keys and the octree blocks they imply.
//! - [`knn`]: exact k-nearest-neighbour distances for every point of a cloud,
//!   the inner loop of Statistical Outlier Removal.

pub mod knn;
pub mod morton;
