//! LAS (memory-mapped, parallel decode) and LAZ (streamed through the `las` crate) sources.
//!
//! Header and VLRs come from the `las` crate. Uncompressed point records are decoded straight
//! from a mapped window per chunk; LAZ chunks are decompressed by `las` into the same record
//! layout and decoded by the same function, so both formats filter and convert identically.

use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use rayon::prelude::*;

use super::mmap::Window;
use super::{LengthUnit, PointBatch, PointSource, ReadOptions, ReadStats, SourceInfo, open_file};
use crate::error::ReadError;

/// Byte layout of one point record.
#[derive(Debug, Clone, Copy)]
pub struct RecordLayout {
    /// Bytes per record (header value; may include extra bytes).
    pub stride: usize,
    /// Point formats 6-10 use the extended flag layout.
    pub extended: bool,
    /// Offset of the RGB triple, when present.
    pub rgb_offset: Option<usize>,
}

impl RecordLayout {
    /// Layout for a point format with a given record length.
    pub fn new(format: u8, stride: usize) -> Result<RecordLayout, String> {
        let (min_len, rgb_offset) = match format {
            0 => (20, None),
            1 => (28, None),
            2 => (26, Some(20)),
            3 => (34, Some(28)),
            4 => (57, None),
            5 => (63, Some(28)),
            6 => (30, None),
            7 => (36, Some(30)),
            8 => (38, Some(30)),
            9 => (59, None),
            10 => (67, Some(30)),
            _ => return Err(format!("unsupported point data format {format} (LAS defines 0-10)")),
        };
        if stride < min_len {
            return Err(format!("point record length {stride} is shorter than the {min_len} bytes of point format {format}"));
        }
        Ok(RecordLayout { stride, extended: format >= 6, rgb_offset })
    }
}

/// Scale and offset per axis, applied once into `f64` world coordinates.
#[derive(Debug, Clone, Copy)]
pub struct Transforms {
    /// Scale.
    pub scale: [f64; 3],
    /// Offset.
    pub offset: [f64; 3],
}

#[inline]
fn i32_at(b: &[u8], o: usize) -> i32 {
    i32::from_le_bytes([b[o], b[o + 1], b[o + 2], b[o + 3]])
}
#[inline]
fn u16_at(b: &[u8], o: usize) -> u16 {
    u16::from_le_bytes([b[o], b[o + 1]])
}

/// Decodes `bytes` (whole records) and appends them to `out`, applying the filter. Returns
/// `(withheld, class_dropped)` counts.
pub fn decode_records(bytes: &[u8], layout: RecordLayout, t: Transforms, opts: &ReadOptions, out: &mut PointBatch) -> (u64, u64) {
    let n = bytes.len() / layout.stride;
    let start = out.positions.len();
    out.positions.resize(start + n, [0.0; 3]);
    out.intensity.resize(start + n, 0);
    out.classification.resize(start + n, 0);
    out.return_number.resize(start + n, 0);
    const C: usize = 16 * 1024;
    let s = layout.stride;
    let ext = layout.extended;
    // One parallel pass fills positions and the scalar attributes; flags are collected per chunk.
    let withheld: Vec<bool> = out.positions[start..]
        .par_chunks_mut(C)
        .zip(out.intensity[start..].par_chunks_mut(C))
        .zip(out.classification[start..].par_chunks_mut(C))
        .zip(out.return_number[start..].par_chunks_mut(C))
        .enumerate()
        .flat_map_iter(|(ci, (((pos, inten), class), ret))| {
            let base = ci * C;
            let mut wh = Vec::with_capacity(pos.len());
            for k in 0..pos.len() {
                let r = &bytes[(base + k) * s..(base + k + 1) * s];
                pos[k] = [
                    i32_at(r, 0) as f64 * t.scale[0] + t.offset[0],
                    i32_at(r, 4) as f64 * t.scale[1] + t.offset[1],
                    i32_at(r, 8) as f64 * t.scale[2] + t.offset[2],
                ];
                inten[k] = u16_at(r, 12);
                if ext {
                    ret[k] = r[14] & 0x0F;
                    wh.push(r[15] & 0x04 != 0);
                    class[k] = r[16];
                } else {
                    ret[k] = r[14] & 0x07;
                    wh.push(r[15] & 0x80 != 0);
                    class[k] = r[15] & 0x1F;
                }
            }
            wh
        })
        .collect();
    if let Some(ro) = layout.rgb_offset {
        out.rgb.resize(start + n, [0; 3]);
        out.rgb[start..].par_chunks_mut(C).enumerate().for_each(|(ci, rgb)| {
            for (k, c) in rgb.iter_mut().enumerate() {
                let r = &bytes[(ci * C + k) * s..];
                *c = [u16_at(r, ro), u16_at(r, ro + 2), u16_at(r, ro + 4)];
            }
        });
    }
    if opts.keep_all_records {
        return (0, 0);
    }
    let mut n_withheld = 0u64;
    let mut n_class = 0u64;
    let mut keep = vec![true; start + n];
    for k in 0..n {
        if withheld[k] {
            keep[start + k] = false;
            n_withheld += 1;
        } else if opts.classes_dropped.contains(&out.classification[start + k]) {
            keep[start + k] = false;
            n_class += 1;
        }
    }
    if n_withheld + n_class > 0 {
        out.retain_mask(&keep);
    }
    (n_withheld, n_class)
}

/// Reads header, VLRs and CRS facts common to LAS and LAZ.
fn read_header<R: Read + Seek>(path: &Path, file: &mut R) -> Result<(las::Header, las::raw::Header, SourceInfo), ReadError> {
    let bad = |e: las::Error| ReadError::bad(path, format!("invalid LAS header: {e}"));
    let io = |source| ReadError::Io { path: path.to_path_buf(), source };
    let file_len = file.seek(SeekFrom::End(0)).map_err(io)?;
    file.seek(SeekFrom::Start(0)).map_err(io)?;
    let raw = las::raw::Header::read_from(BufReader::new(&mut *file)).map_err(bad)?;
    check_record_sizes(path, file, &raw, file_len)?;
    file.seek(SeekFrom::Start(0)).map_err(io)?;
    let header = las::Header::new(BufReader::new(&mut *file)).map_err(bad)?;
    for (axis, s) in ["x", "y", "z"].iter().zip([raw.x_scale_factor, raw.y_scale_factor, raw.z_scale_factor]) {
        if !(s.is_finite() && s > 0.0) {
            return Err(ReadError::bad(path, format!("{axis} scale factor is {s} (must be positive and finite)")));
        }
    }
    for (axis, o) in ["x", "y", "z"].iter().zip([raw.x_offset, raw.y_offset, raw.z_offset]) {
        if !o.is_finite() {
            return Err(ReadError::bad(path, format!("{axis} offset is {o} (must be finite)")));
        }
    }
    let fmt = header.point_format();
    let fmt_id = fmt.to_u8().map_err(|e| ReadError::bad(path, format!("point format: {e}")))?;
    let (crs_wkt, geotiff_keys, unit) = crs_facts(&header);
    let mut attributes = vec!["intensity".to_string(), "classification".into(), "return_number".into()];
    if fmt.has_gps_time {
        attributes.push("gps_time".into());
    }
    if fmt.has_color {
        attributes.push("rgb".into());
    }
    if fmt.has_nir {
        attributes.push("nir".into());
    }
    if fmt.has_waveform {
        attributes.push("waveform".into());
    }
    if fmt.extra_bytes > 0 {
        attributes.push(format!("extra_bytes({})", fmt.extra_bytes));
    }
    let v = header.version();
    let info = SourceInfo {
        path: path.to_path_buf(),
        format: if fmt.is_compressed { super::Format::Laz } else { super::Format::Las },
        version: format!("{}.{}", v.major, v.minor),
        point_format: Some(fmt_id),
        header_point_count: Some(header.number_of_points()),
        readable_records: None,
        header_bounds_min: Some([raw.min_x, raw.min_y, raw.min_z]),
        header_bounds_max: Some([raw.max_x, raw.max_y, raw.max_z]),
        scale: Some([raw.x_scale_factor, raw.y_scale_factor, raw.z_scale_factor]),
        offset: Some([raw.x_offset, raw.y_offset, raw.z_offset]),
        crs_wkt,
        geotiff_keys,
        unit,
        attributes,
    };
    Ok((header, raw, info))
}

/// Checks every VLR and EVLR fits in the file before the `las` crate reads them: a corrupt
/// length field would otherwise make it allocate up to 2⁶⁴ bytes, which aborts the process
/// (found by the fuzzer).
fn check_record_sizes<R: Read + Seek>(path: &Path, file: &mut R, raw: &las::raw::Header, file_len: u64) -> Result<(), ReadError> {
    let io = |source| ReadError::Io { path: path.to_path_buf(), source };
    let mut pos = u64::from(raw.header_size);
    for i in 0..raw.number_of_variable_length_records {
        let mut h = [0u8; 54];
        if pos + 54 > file_len {
            return Err(ReadError::bad(path, format!("VLR {i} header at byte {pos} is past the end of the file ({file_len} bytes)")));
        }
        file.seek(SeekFrom::Start(pos)).map_err(io)?;
        file.read_exact(&mut h).map_err(io)?;
        let len = u64::from(u16::from_le_bytes([h[20], h[21]]));
        pos += 54 + len;
        if pos > file_len {
            return Err(ReadError::bad(path, format!("VLR {i} ({len} bytes) runs past the end of the file ({file_len} bytes)")));
        }
    }
    if let Some(e) = raw.evlr {
        let mut pos = e.start_of_first_evlr;
        for i in 0..e.number_of_evlrs {
            let mut h = [0u8; 60];
            if pos.checked_add(60).is_none_or(|end| end > file_len) {
                return Err(ReadError::bad(path, format!("EVLR {i} header at byte {pos} is past the end of the file ({file_len} bytes)")));
            }
            file.seek(SeekFrom::Start(pos)).map_err(io)?;
            file.read_exact(&mut h).map_err(io)?;
            let len = u64::from_le_bytes(h[20..28].try_into().unwrap_or([0xff; 8]));
            match pos.checked_add(60).and_then(|p| p.checked_add(len)) {
                Some(end) if end <= file_len => pos = end,
                _ => return Err(ReadError::bad(path, format!("EVLR {i} ({len} bytes) runs past the end of the file ({file_len} bytes)"))),
            }
        }
    }
    Ok(())
}

/// Parses a LAS header, its VLRs and the record layout from bytes (the fuzz entry point).
pub fn parse_header_bytes(bytes: &[u8]) -> Result<SourceInfo, ReadError> {
    let path = Path::new("<bytes>");
    let mut cur = std::io::Cursor::new(bytes);
    let (_, raw, info) = read_header(path, &mut cur)?;
    RecordLayout::new(info.point_format.unwrap_or(0), raw.point_data_record_length as usize).map_err(|w| ReadError::bad(path, w))?;
    Ok(info)
}

/// CRS as WKT and/or GeoTIFF keys, and the horizontal unit they declare.
fn crs_facts(header: &las::Header) -> (Option<String>, Vec<(u16, String)>, LengthUnit) {
    let wkt = header.get_wkt_crs_bytes().map(|b| String::from_utf8_lossy(b).trim_end_matches('\0').to_string());
    let mut keys = Vec::new();
    let mut unit = wkt.as_deref().map(unit_from_wkt).unwrap_or(LengthUnit::Unknown);
    if let Ok(Some(gt)) = header.get_geotiff_crs() {
        for e in &gt.entries {
            let value = match &e.data {
                las::crs::GeoTiffData::U16(v) => v.to_string(),
                las::crs::GeoTiffData::String(s) => s.trim_end_matches(['|', '\0']).to_string(),
                las::crs::GeoTiffData::Doubles(d) => format!("{d:?}"),
            };
            if e.id == 3076 && unit == LengthUnit::Unknown {
                // ProjLinearUnitsGeoKey: EPSG unit codes.
                unit = match &e.data {
                    las::crs::GeoTiffData::U16(9001) => LengthUnit::Metre,
                    las::crs::GeoTiffData::U16(9002) => LengthUnit::InternationalFoot,
                    las::crs::GeoTiffData::U16(9003) => LengthUnit::UsSurveyFoot,
                    _ => LengthUnit::Unknown,
                };
            }
            keys.push((e.id, value));
        }
    }
    (wkt, keys, unit)
}

/// The first linear unit a WKT (1 or 2) string declares.
pub fn unit_from_wkt(wkt: &str) -> LengthUnit {
    let upper = wkt.to_ascii_uppercase();
    let mut rest = upper.as_str();
    while let Some(i) = rest.find("UNIT[") {
        let after = &rest[i + 5..];
        rest = after;
        let Some(q1) = after.find('"') else { continue };
        let Some(q2) = after[q1 + 1..].find('"') else { continue };
        let name = &after[q1 + 1..q1 + 1 + q2];
        if ["DEGREE", "RADIAN", "GRAD", "ARC", "SECOND", "UNITY", "PPM"].iter().any(|a| name.contains(a)) {
            continue;
        }
        let tail = &after[q1 + 2 + q2..];
        let num: String =
            tail.trim_start_matches([',', ' ']).chars().take_while(|c| c.is_ascii_digit() || *c == '.' || *c == 'E' || *c == '-').collect();
        let factor: f64 = num.parse().unwrap_or(f64::NAN);
        if (factor - 1.0).abs() < 1e-12 {
            return LengthUnit::Metre;
        }
        if (factor - 0.3048).abs() < 1e-9 {
            return LengthUnit::InternationalFoot;
        }
        if (factor - 1200.0 / 3937.0).abs() < 1e-9 {
            return LengthUnit::UsSurveyFoot;
        }
        if name.contains("US") && name.contains("FOOT") {
            return LengthUnit::UsSurveyFoot;
        }
        if name.contains("FOOT") || name.contains("FEET") {
            return LengthUnit::InternationalFoot;
        }
        if name.contains("METRE") || name.contains("METER") {
            return LengthUnit::Metre;
        }
    }
    LengthUnit::Unknown
}

/// Uncompressed LAS read from mapped windows.
pub struct LasSource {
    path: PathBuf,
    file: File,
    info: SourceInfo,
    layout: RecordLayout,
    t: Transforms,
    data_offset: u64,
    next_record: u64,
    end_record: u64,
    opts: ReadOptions,
    stats: ReadStats,
}

impl LasSource {
    /// Opens and validates the header; checks the file holds the declared records.
    pub fn open(path: &Path, opts: &ReadOptions) -> Result<LasSource, ReadError> {
        let mut file = open_file(path)?;
        let (header, raw, mut info) = read_header(path, &mut file)?;
        let fmt_id = info.point_format.unwrap_or(0);
        let layout = RecordLayout::new(fmt_id, raw.point_data_record_length as usize).map_err(|w| ReadError::bad(path, w))?;
        let file_len = file.metadata().map_err(|source| ReadError::Io { path: path.to_path_buf(), source })?.len();
        let data_offset = u64::from(raw.offset_to_point_data);
        if data_offset > file_len {
            return Err(ReadError::bad(path, format!("offset to point data {data_offset} is past the end of the file ({file_len} bytes)")));
        }
        let declared = header.number_of_points();
        // Point data ends at the first EVLR when there is one (LAS 1.4), else at the end.
        let data_end = raw.evlr.map(|e| e.start_of_first_evlr).filter(|&e| e >= data_offset && e <= file_len).unwrap_or(file_len);
        let available = (data_end - data_offset) / layout.stride as u64;
        let end_record = if available < declared {
            if !opts.allow_truncated {
                return Err(ReadError::Truncated { path: path.to_path_buf(), declared, available });
            }
            tracing::warn!(path = %path.display(), declared, available, "truncated LAS: reading the valid prefix");
            available
        } else {
            if available > declared {
                tracing::warn!(path = %path.display(), declared, available, "LAS holds more records than its header declares; reading the declared count");
            }
            declared
        };
        info.readable_records = Some(end_record);
        let t = Transforms { scale: info.scale.unwrap_or([1.0; 3]), offset: info.offset.unwrap_or([0.0; 3]) };
        Ok(LasSource {
            path: path.to_path_buf(),
            file,
            info,
            layout,
            t,
            data_offset,
            next_record: 0,
            end_record,
            opts: opts.clone(),
            stats: ReadStats::default(),
        })
    }
}

impl PointSource for LasSource {
    fn info(&self) -> &SourceInfo {
        &self.info
    }

    fn fill(&mut self, batch: &mut PointBatch, max_records: usize) -> Result<usize, ReadError> {
        batch.clear();
        let n = (self.end_record - self.next_record).min(max_records.max(1) as u64) as usize;
        if n == 0 {
            return Ok(0);
        }
        let offset = self.data_offset + self.next_record * self.layout.stride as u64;
        let len = n * self.layout.stride;
        let window = Window::map(&self.file, offset, len).map_err(|source| ReadError::Io { path: self.path.clone(), source })?;
        let Some(window) = window else {
            return Err(ReadError::bad(&self.path, format!("file shrank while reading (record {} no longer present)", self.next_record)));
        };
        let (wh, cl) = decode_records(window.bytes(), self.layout, self.t, &self.opts, batch);
        drop(window);
        self.next_record += n as u64;
        self.stats.records_read += n as u64;
        self.stats.dropped_withheld += wh;
        self.stats.dropped_class += cl;
        self.stats.points_delivered += batch.len() as u64;
        Ok(n)
    }

    fn stats(&self) -> ReadStats {
        self.stats
    }
}

/// LAZ decompressed in a stream by the `las` crate.
pub struct LazSource {
    path: PathBuf,
    reader: las::Reader,
    info: SourceInfo,
    layout: RecordLayout,
    t: Transforms,
    declared: u64,
    data: las::PointData,
    done: bool,
    opts: ReadOptions,
    stats: ReadStats,
}

impl LazSource {
    /// Opens the header and the LASzip VLR.
    pub fn open(path: &Path, opts: &ReadOptions) -> Result<LazSource, ReadError> {
        let mut file = open_file(path)?;
        let (header, _raw, mut info) = read_header(path, &mut file)?;
        file.seek(SeekFrom::Start(0)).map_err(|source| ReadError::Io { path: path.to_path_buf(), source })?;
        let reader = las::Reader::new(BufReader::with_capacity(1 << 20, file))
            .map_err(|e| ReadError::bad(path, format!("cannot open LAZ stream: {e}")))?;
        let data = las::PointDataBuilder::new().for_header(reader.header()).build();
        let fmt_id = info.point_format.unwrap_or(0);
        let layout = RecordLayout::new(fmt_id, data.record_len()).map_err(|w| ReadError::bad(path, w))?;
        let declared = header.number_of_points();
        info.readable_records = Some(declared);
        let t = Transforms { scale: info.scale.unwrap_or([1.0; 3]), offset: info.offset.unwrap_or([0.0; 3]) };
        Ok(LazSource {
            path: path.to_path_buf(),
            reader,
            info,
            layout,
            t,
            declared,
            data,
            done: false,
            opts: opts.clone(),
            stats: ReadStats::default(),
        })
    }

    fn truncated(&mut self, why: String) -> Result<usize, ReadError> {
        self.done = true;
        let available = self.stats.records_read;
        if self.opts.allow_truncated {
            tracing::warn!(path = %self.path.display(), declared = self.declared, available, %why, "truncated LAZ: keeping the valid prefix");
            self.info.readable_records = Some(available);
            return Ok(0);
        }
        if available == 0 && !why.is_empty() {
            return Err(ReadError::bad(&self.path, format!("LAZ data cannot be decoded: {why}")));
        }
        Err(ReadError::Truncated { path: self.path.clone(), declared: self.declared, available })
    }
}

impl PointSource for LazSource {
    fn info(&self) -> &SourceInfo {
        &self.info
    }

    fn fill(&mut self, batch: &mut PointBatch, max_records: usize) -> Result<usize, ReadError> {
        batch.clear();
        if self.done {
            return Ok(0);
        }
        let want = (self.declared - self.stats.records_read).min(max_records.max(1) as u64);
        if want == 0 {
            self.done = true;
            return Ok(0);
        }
        // The LAZ decoder may panic on some corrupt streams; contain it so bad data never
        // takes the process down.
        let reader = &mut self.reader;
        let data = &mut self.data;
        let got = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| reader.fill_points(want, data)));
        let got = match got {
            Ok(Ok(g)) => g,
            Ok(Err(e)) => return self.truncated(e.to_string()),
            Err(_) => return self.truncated("decoder panicked on corrupt data".into()),
        };
        if got == 0 {
            return self.truncated(String::new());
        }
        let bytes = &self.data.raw_bytes()[..got as usize * self.layout.stride];
        let (wh, cl) = decode_records(bytes, self.layout, self.t, &self.opts, batch);
        self.stats.records_read += got;
        self.stats.dropped_withheld += wh;
        self.stats.dropped_class += cl;
        self.stats.points_delivered += batch.len() as u64;
        Ok(got as usize)
    }

    fn stats(&self) -> ReadStats {
        self.stats
    }
}
