//! The PPSurf model: network, neighbour searches, weights, inference.

pub mod knn;
pub mod net;
