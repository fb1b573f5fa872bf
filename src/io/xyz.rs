//! XYZ / PTS / TXT text source: the first three whitespace- or comma-separated columns as `f64`.
//!
//! An optional first line that is not three numbers (a column header, or a PTS point count) is
//! skipped; `#` and `//` lines are comments. Any other line with fewer than three numbers is bad
//! data, reported with its line number.

use std::fs::File;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};

use super::{LengthUnit, PointBatch, PointSource, ReadOptions, ReadStats, SourceInfo, open_file};
use crate::error::ReadError;

/// Whether the first bytes look like numeric text (digits, signs, separators, letters of a header).
pub fn looks_like_text(head: &[u8]) -> bool {
    let text = head.iter().all(|&b| b.is_ascii_graphic() || b.is_ascii_whitespace());
    text && head.iter().any(|b| b.is_ascii_digit())
}

/// A text point source.
pub struct XyzSource {
    path: PathBuf,
    info: SourceInfo,
    reader: BufReader<File>,
    line_no: u64,
    first: bool,
    done: bool,
    stats: ReadStats,
}

fn split(line: &str) -> impl Iterator<Item = &str> {
    line.split(|c: char| c.is_ascii_whitespace() || c == ',' || c == ';').filter(|t| !t.is_empty())
}

fn parse3(line: &str) -> Option<[f64; 3]> {
    let mut it = split(line);
    let a = it.next()?.parse().ok()?;
    let b = it.next()?.parse().ok()?;
    let c = it.next()?.parse().ok()?;
    Some([a, b, c])
}

impl XyzSource {
    /// Opens the file.
    pub fn open(path: &Path, _opts: &ReadOptions) -> Result<XyzSource, ReadError> {
        let file = open_file(path)?;
        let info = SourceInfo {
            path: path.to_path_buf(),
            format: super::Format::Xyz,
            version: "text".into(),
            point_format: None,
            header_point_count: None,
            readable_records: None,
            header_bounds_min: None,
            header_bounds_max: None,
            scale: None,
            offset: None,
            crs_wkt: None,
            geotiff_keys: Vec::new(),
            unit: LengthUnit::Unknown,
            attributes: Vec::new(),
        };
        Ok(XyzSource {
            path: path.to_path_buf(),
            info,
            reader: BufReader::with_capacity(1 << 20, file),
            line_no: 0,
            first: true,
            done: false,
            stats: ReadStats::default(),
        })
    }
}

impl PointSource for XyzSource {
    fn info(&self) -> &SourceInfo {
        &self.info
    }

    fn fill(&mut self, batch: &mut PointBatch, max_records: usize) -> Result<usize, ReadError> {
        batch.clear();
        let mut line = String::new();
        let mut consumed = 0;
        while !self.done && consumed < max_records.max(1) {
            line.clear();
            let got = self.reader.read_line(&mut line).map_err(|source| match source.kind() {
                std::io::ErrorKind::InvalidData => ReadError::bad(&self.path, format!("line {} is not valid UTF-8 text", self.line_no + 1)),
                _ => ReadError::Io { path: self.path.clone(), source },
            })?;
            if got == 0 {
                self.done = true;
                break;
            }
            self.line_no += 1;
            let t = line.trim();
            if t.is_empty() || t.starts_with('#') || t.starts_with("//") {
                continue;
            }
            match parse3(t) {
                Some(p) => {
                    batch.positions.push(p);
                    consumed += 1;
                }
                None if self.first => {}
                None => {
                    return Err(ReadError::bad(
                        &self.path,
                        format!("line {}: expected at least 3 numeric columns, got {t:?}", self.line_no),
                    ));
                }
            }
            self.first = false;
        }
        self.stats.records_read += consumed as u64;
        self.stats.dropped_nonfinite += batch.drop_nonfinite_from(0);
        self.stats.points_delivered += batch.len() as u64;
        Ok(consumed)
    }

    fn stats(&self) -> ReadStats {
        self.stats
    }
}
