//! Point sources: format detection and one chunked reader interface for LAS, LAZ, PLY and XYZ.
//!
//! Every reader fills a caller-owned [`PointBatch`] (cleared, capacity kept) with at most a given
//! number of records per call, so memory is set by the caller's chunk size, not by the file.
//! World coordinates are `f64` with the LAS scale/offset applied exactly once, here.

pub mod las;
#[allow(unsafe_code)]
pub mod mmap;
pub mod npy;
pub mod ply;
pub mod ply_writer;
pub mod xyz;

use std::io::Read;
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::error::ReadError;

/// Points decoded from one chunk of a file. Attribute vectors are either empty (the file has no
/// such attribute) or as long as `positions`.
#[derive(Debug, Default, Clone)]
pub struct PointBatch {
    /// World coordinates.
    pub positions: Vec<[f64; 3]>,
    /// LAS intensity.
    pub intensity: Vec<u16>,
    /// LAS classification.
    pub classification: Vec<u8>,
    /// LAS return number.
    pub return_number: Vec<u8>,
    /// Colour (16 bit per channel; 8-bit sources are scaled by 257).
    pub rgb: Vec<[u16; 3]>,
    /// Normals when the file has them.
    pub normals: Vec<[f32; 3]>,
}

impl PointBatch {
    /// Empties the batch, keeping capacity.
    pub fn clear(&mut self) {
        self.positions.clear();
        self.intensity.clear();
        self.classification.clear();
        self.return_number.clear();
        self.rgb.clear();
        self.normals.clear();
    }

    /// Number of points.
    pub fn len(&self) -> usize {
        self.positions.len()
    }

    /// Whether the batch is empty.
    pub fn is_empty(&self) -> bool {
        self.positions.is_empty()
    }

    /// Keeps the points whose flag is true, in order, across all attributes.
    pub(crate) fn retain_mask(&mut self, keep: &[bool]) {
        fn apply<T: Copy>(v: &mut Vec<T>, keep: &[bool]) {
            if v.is_empty() {
                return;
            }
            let mut w = 0;
            for r in 0..v.len() {
                if keep[r] {
                    v[w] = v[r];
                    w += 1;
                }
            }
            v.truncate(w);
        }
        apply(&mut self.positions, keep);
        apply(&mut self.intensity, keep);
        apply(&mut self.classification, keep);
        apply(&mut self.return_number, keep);
        apply(&mut self.rgb, keep);
        apply(&mut self.normals, keep);
    }

    /// Drops points with NaN or infinite coordinates from `start` on; returns how many.
    pub(crate) fn drop_nonfinite_from(&mut self, start: usize) -> u64 {
        let bad = self.positions[start..].iter().filter(|p| !p.iter().all(|c| c.is_finite())).count();
        if bad == 0 {
            return 0;
        }
        let keep: Vec<bool> = (0..self.len()).map(|i| i < start || self.positions[i].iter().all(|c| c.is_finite())).collect();
        self.retain_mask(&keep);
        bad as u64
    }
}

/// Detected file format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Format {
    /// Uncompressed LAS.
    Las,
    /// LASzip-compressed LAS.
    Laz,
    /// Stanford PLY.
    Ply,
    /// XYZ / PTS / TXT text.
    Xyz,
}

/// Horizontal unit of the coordinate reference system.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum LengthUnit {
    /// Metre.
    Metre,
    /// International foot (0.3048 m).
    InternationalFoot,
    /// US survey foot (1200/3937 m).
    UsSurveyFoot,
    /// Not declared by the file.
    Unknown,
}

impl LengthUnit {
    /// Metres per unit, when known.
    pub fn metres(self) -> Option<f64> {
        match self {
            LengthUnit::Metre => Some(1.0),
            LengthUnit::InternationalFoot => Some(0.3048),
            LengthUnit::UsSurveyFoot => Some(1200.0 / 3937.0),
            LengthUnit::Unknown => None,
        }
    }
}

/// Everything known about a source before reading its points.
#[derive(Debug, Clone, Serialize)]
pub struct SourceInfo {
    /// The path.
    pub path: PathBuf,
    /// Detected format.
    pub format: Format,
    /// Format version (LAS "1.4", PLY encoding).
    pub version: String,
    /// LAS point data format.
    pub point_format: Option<u8>,
    /// Record count declared by the header (LAS/PLY), if any.
    pub header_point_count: Option<u64>,
    /// Records the reader will deliver (header count, or fewer if truncated and allowed).
    pub readable_records: Option<u64>,
    /// Header bounds (LAS).
    pub header_bounds_min: Option<[f64; 3]>,
    /// Header bounds (LAS).
    pub header_bounds_max: Option<[f64; 3]>,
    /// LAS scale.
    pub scale: Option<[f64; 3]>,
    /// LAS offset.
    pub offset: Option<[f64; 3]>,
    /// CRS as WKT, when the file has one.
    pub crs_wkt: Option<String>,
    /// GeoTIFF keys (id, value) when the file has them.
    pub geotiff_keys: Vec<(u16, String)>,
    /// Horizontal unit.
    pub unit: LengthUnit,
    /// Attributes present.
    pub attributes: Vec<String>,
}

/// Options that change which records are delivered.
#[derive(Debug, Clone)]
pub struct ReadOptions {
    /// LAS classes to drop (withheld points are always dropped).
    pub classes_dropped: Vec<u8>,
    /// Read the valid prefix of a truncated file with a warning instead of failing.
    pub allow_truncated: bool,
    /// Keep every record (no class or withheld filter): used by `info`.
    pub keep_all_records: bool,
}

impl Default for ReadOptions {
    fn default() -> Self {
        ReadOptions { classes_dropped: vec![7, 18], allow_truncated: false, keep_all_records: false }
    }
}

/// Counters kept by every reader.
#[derive(Debug, Default, Clone, Copy, Serialize, serde::Deserialize)]
pub struct ReadStats {
    /// Records consumed from the file.
    pub records_read: u64,
    /// Points delivered.
    pub points_delivered: u64,
    /// Dropped for NaN/inf coordinates.
    pub dropped_nonfinite: u64,
    /// Dropped for a filtered class.
    pub dropped_class: u64,
    /// Dropped as withheld.
    pub dropped_withheld: u64,
}

/// A chunked point reader.
pub trait PointSource {
    /// What the header says.
    fn info(&self) -> &SourceInfo;
    /// Clears `batch` and fills it from the next at most `max_records` records. Returns the number
    /// of records consumed; 0 means the end. Filtered records are consumed but not delivered.
    fn fill(&mut self, batch: &mut PointBatch, max_records: usize) -> Result<usize, ReadError>;
    /// Counters so far.
    fn stats(&self) -> ReadStats;
}

/// Detects the format from the first bytes (the extension is only a tie-break for text).
pub fn detect_format(path: &Path) -> Result<Format, ReadError> {
    let mut file = open_file(path)?;
    let mut head = [0u8; 512];
    let mut n = 0;
    while n < head.len() {
        match file.read(&mut head[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            Err(source) => return Err(ReadError::Io { path: path.to_path_buf(), source }),
        }
    }
    let head = &head[..n];
    if n == 0 {
        return Err(ReadError::bad(path, "file is empty"));
    }
    if head.starts_with(b"LASF") {
        // Bit 7 (or 6, old LAZ writers) of the point format byte at offset 104 marks LAZ.
        if n < 105 {
            return Err(ReadError::bad(path, format!("LAS header truncated at byte {n} (needs at least 227)")));
        }
        return Ok(if head[104] & 0xC0 != 0 { Format::Laz } else { Format::Las });
    }
    if head.starts_with(b"ply\n") || head.starts_with(b"ply\r\n") {
        return Ok(Format::Ply);
    }
    if xyz::looks_like_text(head) {
        return Ok(Format::Xyz);
    }
    let magic: String = head.iter().take(8).map(|b| if b.is_ascii_graphic() { *b as char } else { '.' }).collect();
    Err(ReadError::UnknownFormat { path: path.to_path_buf(), magic })
}

/// Opens a file for reading with the errors of this module.
pub(crate) fn open_file(path: &Path) -> Result<std::fs::File, ReadError> {
    let meta = match std::fs::metadata(path) {
        Ok(m) => m,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(ReadError::NotFound { path: path.to_path_buf() });
        }
        Err(source) => return Err(ReadError::Open { path: path.to_path_buf(), source }),
    };
    if meta.is_dir() {
        return Err(ReadError::IsDirectory { path: path.to_path_buf() });
    }
    if !meta.is_file() {
        // A FIFO or socket would block `open` or `read` forever; a device is not a scan.
        return Err(ReadError::Open {
            path: path.to_path_buf(),
            source: std::io::Error::other("not a regular file (FIFO, socket or device)"),
        });
    }
    std::fs::File::open(path).map_err(|source| ReadError::Open { path: path.to_path_buf(), source })
}

/// Opens a point source of any supported format.
pub fn open(path: &Path, opts: &ReadOptions) -> Result<Box<dyn PointSource>, ReadError> {
    Ok(match detect_format(path)? {
        Format::Las => Box::new(las::LasSource::open(path, opts)?),
        Format::Laz => Box::new(las::LazSource::open(path, opts)?),
        Format::Ply => Box::new(ply::PlySource::open(path, opts)?),
        Format::Xyz => Box::new(xyz::XyzSource::open(path, opts)?),
    })
}

/// Reads a whole source into one batch (for objects and tests; the pipeline streams instead).
pub fn read_all(path: &Path, opts: &ReadOptions) -> Result<(SourceInfo, PointBatch, ReadStats), ReadError> {
    let mut src = open(path, opts)?;
    let mut all = PointBatch::default();
    let mut chunk = PointBatch::default();
    while src.fill(&mut chunk, 1 << 20)? > 0 {
        append(&mut all, &chunk);
    }
    Ok((src.info().clone(), all, src.stats()))
}

fn append(all: &mut PointBatch, chunk: &PointBatch) {
    // An attribute is present only if every chunk had it; chunks of one file agree.
    let first = all.is_empty();
    all.positions.extend_from_slice(&chunk.positions);
    if first || !all.intensity.is_empty() {
        all.intensity.extend_from_slice(&chunk.intensity);
    }
    if first || !all.classification.is_empty() {
        all.classification.extend_from_slice(&chunk.classification);
    }
    if first || !all.return_number.is_empty() {
        all.return_number.extend_from_slice(&chunk.return_number);
    }
    if first || !all.rgb.is_empty() {
        all.rgb.extend_from_slice(&chunk.rgb);
    }
    if first || !all.normals.is_empty() {
        all.normals.extend_from_slice(&chunk.normals);
    }
}

/// Little-endian reader over a byte slice for the work directory's binary files (tile results,
/// the spill index): every read is bounds-checked and `None` past the end.
pub(crate) struct ByteReader<'a> {
    b: &'a [u8],
    /// Bytes consumed.
    pub(crate) pos: usize,
}

impl<'a> ByteReader<'a> {
    pub(crate) fn new(b: &'a [u8]) -> Self {
        ByteReader { b, pos: 0 }
    }
    pub(crate) fn take(&mut self, n: usize) -> Option<&'a [u8]> {
        let s = self.b.get(self.pos..self.pos.checked_add(n)?)?;
        self.pos += n;
        Some(s)
    }
    pub(crate) fn u32(&mut self) -> Option<u32> {
        Some(u32::from_le_bytes(self.take(4)?.try_into().ok()?))
    }
    pub(crate) fn u64(&mut self) -> Option<u64> {
        Some(u64::from_le_bytes(self.take(8)?.try_into().ok()?))
    }
    pub(crate) fn i64(&mut self) -> Option<i64> {
        Some(self.u64()? as i64)
    }
    pub(crate) fn f64(&mut self) -> Option<f64> {
        Some(f64::from_bits(self.u64()?))
    }
    /// Whether everything was consumed.
    pub(crate) fn at_end(&self) -> bool {
        self.pos == self.b.len()
    }
}

/// Writes `bytes` to `path` atomically: a temporary file in the same directory (named after the
/// target and this process), fsync, rename. A reader never sees a partial file; a failure
/// removes the temporary file and leaves any previous `path` untouched.
pub fn atomic_write(path: &Path, bytes: &[u8]) -> Result<(), crate::error::WriteError> {
    use std::io::Write;
    atomic_write_with(path, |mut f| {
        f.write_all(bytes)?;
        Ok(f)
    })
}

/// [`atomic_write`] for writers that stream: `write` gets the temporary file and hands it back
/// once everything is in it; it is then synced and renamed over `path`.
pub fn atomic_write_with(
    path: &Path,
    write: impl FnOnce(std::fs::File) -> std::io::Result<std::fs::File>,
) -> Result<(), crate::error::WriteError> {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "out".into());
    let tmp = path.with_file_name(format!(".{name}.{}.tmp", std::process::id()));
    let r = (|| -> std::io::Result<()> {
        let f = write(std::fs::File::create(&tmp)?)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    r.map_err(|source| {
        let _ = std::fs::remove_file(&tmp);
        crate::error::WriteError::Io { path: path.to_path_buf(), source }
    })
}
