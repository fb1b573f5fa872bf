//! The work directory's manifest (`manifest.json`): effective config and its hash, the inputs
//! (size, mtime, fast content hash), the plan, and the tile list with per-tile keys, states and
//! timings. It is the contract between `plan`, `tile --index N` and `stitch` (DESIGN.md §6),
//! which may run as separate processes on separate machines sharing the work directory.
//!
//! Tile state lives in files, not in the manifest, so that concurrent `tile` processes never
//! write the same file: a tile is done when its tile file parses and carries the tile's key,
//! failed when its status file says so for that key, pending otherwise. `plan`, `run` and
//! `stitch` (which hold the work-directory lock) copy those states into the manifest.

use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::plan::{Plan, TileId};
use crate::config::Config;
use crate::error::{ReadError, WriteError};
use crate::io::ReadStats;

/// Manifest format version.
pub const FORMAT: u32 = 1;

/// One input file as the plan saw it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct InputRecord {
    /// Path as given.
    pub path: PathBuf,
    /// Size in bytes.
    pub size: u64,
    /// Modification time, nanoseconds since the epoch (0 when unknown).
    pub mtime_ns: u64,
    /// Fast content hash: the size and 16 blocks of 64 KiB spread over the file.
    pub fast_hash: String,
}

/// Where a tile stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TileState {
    /// Not run (or its result belongs to another key).
    Pending,
    /// Its tile file is complete and current.
    Done,
    /// It ran and failed (for example its evaluation cap); see `error`.
    Failed,
}

/// One tile of the plan.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TileRecord {
    /// Array index (`tile --index N`).
    pub index: usize,
    /// Tile grid position.
    pub id: TileId,
    /// Input points in the tile's core.
    pub core_points: u64,
    /// Key of everything the tile's result depends on: binary version, field and weights,
    /// plan, growth settings, and the content of the spill cells its gather box touches.
    pub key: String,
    /// State.
    pub state: TileState,
    /// Seconds the tile took (when done or failed).
    pub secs: Option<f64>,
    /// Why it failed.
    pub error: Option<String>,
}

/// The status file a tile run leaves beside its result (`tiles/tile_X_Y_Z.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TileStatus {
    /// The key the run was for.
    pub key: String,
    /// Done or failed.
    pub state: TileState,
    /// Seconds.
    pub secs: f64,
    /// Why it failed.
    pub error: Option<String>,
    /// `pid@host` of the process that ran it.
    pub by: String,
}

/// The manifest.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Manifest {
    /// Format version ([`FORMAT`]).
    pub format: u32,
    /// Binary version that planned.
    pub version: String,
    /// The field: network and weights hash, or the stand-in.
    pub field: String,
    /// The effective configuration (tile and stitch processes use it, not their own flags).
    pub config: Config,
    /// FNV-64 of the effective configuration (TOML).
    pub config_hash: String,
    /// Inputs.
    pub inputs: Vec<InputRecord>,
    /// Key of the spill: inputs, input filters, fine-cell size, version.
    pub spill_key: String,
    /// The output mesh.
    pub output: PathBuf,
    /// CRS of the first input (WKT), copied to `OUTPUT.prj`.
    pub crs: Option<String>,
    /// Reader counters.
    pub read: ReadStats,
    /// Key shared by every tile (version, field, plan, growth settings).
    pub tile_key: String,
    /// The plan.
    pub plan: Plan,
    /// Tiles in plan order; `tiles[i].index == i`.
    pub tiles: Vec<TileRecord>,
}

/// FNV-1a 64 of bytes, as 16 hex digits.
pub fn hex_hash(bytes: &[u8]) -> String {
    format!("{:016x}", super::fnv64(bytes))
}

/// Describes an input file for the manifest: size, mtime and a content hash that reads at most
/// 1 MiB whatever the file size (16 blocks of 64 KiB at evenly spaced offsets, plus the size).
pub fn input_record(path: &Path) -> Result<InputRecord, ReadError> {
    let io = |e: std::io::Error| ReadError::Io { path: path.to_path_buf(), source: e };
    let mut f = std::fs::File::open(path).map_err(io)?;
    let meta = f.metadata().map_err(io)?;
    let size = meta.len();
    let mtime_ns = meta.modified().ok().and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok()).map_or(0, |d| d.as_nanos() as u64);
    const BLOCK: u64 = 64 << 10;
    const BLOCKS: u64 = 16;
    // At most 8 + 16 × 64 KiB bytes, hashed once with the manifest's FNV.
    let mut sampled = size.to_le_bytes().to_vec();
    let mut buf = vec![0u8; BLOCK as usize];
    for i in 0..BLOCKS {
        let off = if size > BLOCK { (size - BLOCK) * i / (BLOCKS - 1) } else { 0 };
        f.seek(SeekFrom::Start(off)).map_err(io)?;
        let mut n = 0;
        while n < buf.len() {
            let r = f.read(&mut buf[n..]).map_err(io)?;
            if r == 0 {
                break;
            }
            n += r;
        }
        sampled.extend_from_slice(&buf[..n]);
        if size <= BLOCK {
            break;
        }
    }
    Ok(InputRecord { path: path.to_path_buf(), size, mtime_ns, fast_hash: hex_hash(&sampled) })
}

/// Path of the manifest in a work directory.
pub fn path(dir: &Path) -> PathBuf {
    dir.join("manifest.json")
}

impl Manifest {
    /// Reads the manifest of a work directory.
    pub fn load(dir: &Path) -> Result<Manifest, ReadError> {
        let p = path(dir);
        let bytes = std::fs::read(&p).map_err(|e| {
            if e.kind() == std::io::ErrorKind::NotFound {
                ReadError::NotFound { path: p.clone() }
            } else {
                ReadError::Io { path: p.clone(), source: e }
            }
        })?;
        let m: Manifest =
            serde_json::from_slice(&bytes).map_err(|e| ReadError::BadData { path: p.clone(), what: format!("not a manifest: {e}") })?;
        if m.format != FORMAT {
            return Err(ReadError::BadData {
                path: p,
                what: format!("manifest format {} (this binary reads {FORMAT}); rerun `plan`", m.format),
            });
        }
        Ok(m)
    }

    /// Writes it atomically.
    pub fn save(&self, dir: &Path) -> Result<(), WriteError> {
        let json = serde_json::to_vec_pretty(self).expect("manifest serialises");
        crate::io::atomic_write(&path(dir), &json)
    }

    /// Indices of tiles that are not done.
    pub fn unfinished(&self) -> Vec<usize> {
        self.tiles.iter().filter(|t| t.state != TileState::Done).map(|t| t.index).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_lattice_survives_the_manifest_bit_for_bit_at_utm_like_coordinates() {
        // serde_json's default float parser can be one unit in the last place off; the
        // 2M-point block's origin (x = 511999.93335420685) came back one ulp high, so a
        // separate `stitch` placed every vertex 5.8e-11 m off the run's (BENCHMARKS.md,
        // session 17). Manifests are written and read as below (`save`, `load`).
        let mut x = 0x2545_f491_4f6c_dd1d_u64;
        let mut values = vec![511_999.933_354_206_85];
        for _ in 0..20_000 {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            values.push(5e5 + (x >> 11) as f64 / (1u64 << 53) as f64 * 5e6);
        }
        for v in values {
            let l = crate::mesh::Lattice { origin: [v, v * 10.0, v / 1e3], h: v / 1e7 };
            let back: crate::mesh::Lattice = serde_json::from_slice(&serde_json::to_vec_pretty(&l).unwrap()).unwrap();
            assert_eq!(back.origin.map(f64::to_bits), l.origin.map(f64::to_bits), "{v:e}");
            assert_eq!(back.h.to_bits(), l.h.to_bits(), "{v:e}");
        }
    }

    #[test]
    fn fast_hash_sees_a_change_in_the_middle_of_a_large_file() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.bin");
        let mut data: Vec<u8> = (0..4_000_000u32).map(|i| (i * 7 % 251) as u8).collect();
        std::fs::write(&p, &data).unwrap();
        let a = input_record(&p).unwrap();
        assert_eq!(a.size, 4_000_000);
        assert_eq!(input_record(&p).unwrap().fast_hash, a.fast_hash);
        // A byte inside the 8th sampled block.
        let off = ((4_000_000 - 65_536) * 7 / 15) as usize + 100;
        data[off] ^= 1;
        std::fs::write(&p, &data).unwrap();
        assert_ne!(input_record(&p).unwrap().fast_hash, a.fast_hash);
    }
}
