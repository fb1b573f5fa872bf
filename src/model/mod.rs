//! The PPSurf model: network, neighbour searches, weights, inference.

pub mod batch;
pub mod knn;
pub mod net;
pub mod train;
pub mod weights;
