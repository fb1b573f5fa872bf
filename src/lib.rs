//! ppsurf-stream: streaming, tiled PPSurf reconstruction of huge raw scans into one watertight mesh.
//!
//! Data flow (DESIGN.md §2), one direction:
//!
//! ```text
//! source ──► plan ──► bin ──► tile ──► infer ──► field ──► mesh ──► write
//! ```
//!
//! Modules follow it: [`io`] (sources and the PLY writer), [`mesh`] (lattice, region growing,
//! marching cubes, validation), plus [`config`], [`cli`], [`error`].
#![warn(missing_docs)]

pub mod app;
pub mod cli;
pub mod config;
pub mod error;
#[cfg(feature = "model")]
pub mod eval;
pub mod info;
pub mod io;
pub mod logging;
pub mod mesh;
#[cfg(feature = "model")]
pub mod model;
pub mod pipeline;
#[cfg(feature = "model")]
pub mod recon;
pub mod signal;
#[cfg(feature = "model")]
pub mod synth;
