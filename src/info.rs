//! `info`: header facts plus counts and bounds computed from the data (headers can be wrong).

use std::path::Path;

use serde::Serialize;

use crate::error::ReadError;
use crate::io::{self, PointBatch, ReadOptions, ReadStats, SourceInfo};

/// What `info --json` prints per file.
#[derive(Debug, Clone, Serialize)]
pub struct FileInfo {
    /// The path as given.
    pub path: String,
    /// Format name.
    pub format: io::Format,
    /// Version / encoding.
    pub version: String,
    /// LAS point format.
    pub point_format: Option<u8>,
    /// Records actually readable (with finite coordinates).
    pub point_count: u64,
    /// Records the header declares.
    pub header_point_count: Option<u64>,
    /// Bounds computed from the data.
    pub bounds_min: Option<[f64; 3]>,
    /// Bounds computed from the data.
    pub bounds_max: Option<[f64; 3]>,
    /// Header bounds.
    pub header_bounds_min: Option<[f64; 3]>,
    /// Header bounds.
    pub header_bounds_max: Option<[f64; 3]>,
    /// LAS scale.
    pub scale: Option<[f64; 3]>,
    /// LAS offset.
    pub offset: Option<[f64; 3]>,
    /// Horizontal unit of the CRS.
    pub unit: io::LengthUnit,
    /// CRS WKT.
    pub crs_wkt: Option<String>,
    /// GeoTIFF keys.
    pub geotiff_keys: Vec<(u16, String)>,
    /// Attributes present.
    pub attributes: Vec<String>,
    /// Records with NaN/inf coordinates (not counted in `point_count`).
    pub nonfinite_records: u64,
}

/// Reads a whole file in chunks and reports.
pub fn file_info(path: &Path, allow_truncated: bool) -> Result<FileInfo, ReadError> {
    let opts = ReadOptions { classes_dropped: Vec::new(), allow_truncated, keep_all_records: true };
    let mut src = io::open(path, &opts)?;
    let mut batch = PointBatch::default();
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    while src.fill(&mut batch, 1 << 20)? > 0 {
        for p in &batch.positions {
            for a in 0..3 {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
            }
        }
    }
    let stats: ReadStats = src.stats();
    let info: SourceInfo = src.info().clone();
    let have = stats.points_delivered > 0;
    Ok(FileInfo {
        path: path.display().to_string(),
        format: info.format,
        version: info.version,
        point_format: info.point_format,
        point_count: stats.points_delivered,
        header_point_count: info.header_point_count,
        bounds_min: have.then_some(lo),
        bounds_max: have.then_some(hi),
        header_bounds_min: info.header_bounds_min,
        header_bounds_max: info.header_bounds_max,
        scale: info.scale,
        offset: info.offset,
        unit: info.unit,
        crs_wkt: info.crs_wkt,
        geotiff_keys: info.geotiff_keys,
        attributes: info.attributes,
        nonfinite_records: stats.dropped_nonfinite,
    })
}

impl FileInfo {
    /// Human-readable report.
    pub fn to_text(&self) -> String {
        let mut s = format!("{}\n  format: {:?} {}", self.path, self.format, self.version);
        if let Some(pf) = self.point_format {
            s += &format!(", point format {pf}");
        }
        s += &format!("\n  points: {}", self.point_count);
        if let Some(h) = self.header_point_count {
            s += &format!(" (header: {h})");
        }
        if self.nonfinite_records > 0 {
            s += &format!(", {} records with NaN/inf coordinates dropped", self.nonfinite_records);
        }
        if let (Some(a), Some(b)) = (self.bounds_min, self.bounds_max) {
            s += &format!("\n  bounds: [{:.6}, {:.6}, {:.6}] .. [{:.6}, {:.6}, {:.6}]", a[0], a[1], a[2], b[0], b[1], b[2]);
        }
        if let (Some(a), Some(b)) = (self.header_bounds_min, self.header_bounds_max) {
            s += &format!("\n  header bounds: [{:.6}, {:.6}, {:.6}] .. [{:.6}, {:.6}, {:.6}]", a[0], a[1], a[2], b[0], b[1], b[2]);
        }
        if let (Some(sc), Some(o)) = (self.scale, self.offset) {
            s += &format!("\n  scale: {:?}  offset: {:?}", sc, o);
        }
        s += &format!("\n  unit: {:?}", self.unit);
        if let Some(w) = &self.crs_wkt {
            let short: String = w.chars().take(100).collect();
            s += &format!("\n  crs (wkt): {short}{}", if w.len() > 100 { "..." } else { "" });
        }
        if !self.geotiff_keys.is_empty() {
            s += &format!("\n  geotiff keys: {:?}", self.geotiff_keys);
        }
        if !self.attributes.is_empty() {
            s += &format!("\n  attributes: {}", self.attributes.join(", "));
        }
        s
    }
}
