//! The PPSurf model: network, neighbour searches, weights, inference.

pub mod batch;
pub mod engine;
pub mod fused;
pub mod fused_encoder;
pub mod knn;
pub mod net;
pub mod train;
pub mod trainloop;
pub mod weights;
