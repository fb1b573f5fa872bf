//! PLY point source: header parser (fuzzed), memory-mapped binary LE/BE vertices, ascii vertices.
//!
//! Only the `vertex` element is read: `x y z` of any numeric type (float or double in practice),
//! optional `nx ny nz` and `red green blue` (uchar or ushort). Other properties are skipped, and so
//! are other elements, provided the elements before `vertex` have no list properties in a binary
//! file (their size could not be known without parsing them; no writer we know does that).

use std::fs::File;
use std::io::{BufRead, BufReader, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use rayon::prelude::*;

use super::mmap::Window;
use super::{LengthUnit, PointBatch, PointSource, ReadOptions, ReadStats, SourceInfo, open_file};
use crate::error::ReadError;

/// PLY scalar types.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ScalarType {
    /// int8
    I8,
    /// uint8
    U8,
    /// int16
    I16,
    /// uint16
    U16,
    /// int32
    I32,
    /// uint32
    U32,
    /// float32
    F32,
    /// float64
    F64,
}

impl ScalarType {
    fn parse(s: &str) -> Option<ScalarType> {
        Some(match s {
            "char" | "int8" => ScalarType::I8,
            "uchar" | "uint8" => ScalarType::U8,
            "short" | "int16" => ScalarType::I16,
            "ushort" | "uint16" => ScalarType::U16,
            "int" | "int32" => ScalarType::I32,
            "uint" | "uint32" => ScalarType::U32,
            "float" | "float32" => ScalarType::F32,
            "double" | "float64" => ScalarType::F64,
            _ => return None,
        })
    }

    /// Size in bytes.
    pub fn size(self) -> usize {
        match self {
            ScalarType::I8 | ScalarType::U8 => 1,
            ScalarType::I16 | ScalarType::U16 => 2,
            ScalarType::I32 | ScalarType::U32 | ScalarType::F32 => 4,
            ScalarType::F64 => 8,
        }
    }

    #[inline]
    fn read(self, b: &[u8], big: bool) -> f64 {
        macro_rules! rd {
            ($t:ty, $n:expr) => {{
                let mut a = [0u8; $n];
                a.copy_from_slice(&b[..$n]);
                (if big { <$t>::from_be_bytes(a) } else { <$t>::from_le_bytes(a) }) as f64
            }};
        }
        match self {
            ScalarType::I8 => b[0] as i8 as f64,
            ScalarType::U8 => b[0] as f64,
            ScalarType::I16 => rd!(i16, 2),
            ScalarType::U16 => rd!(u16, 2),
            ScalarType::I32 => rd!(i32, 4),
            ScalarType::U32 => rd!(u32, 4),
            ScalarType::F32 => rd!(f32, 4),
            ScalarType::F64 => rd!(f64, 8),
        }
    }
}

/// A property of an element.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Property {
    /// A scalar.
    Scalar {
        /// Name.
        name: String,
        /// Type.
        ty: ScalarType,
    },
    /// A list with its count and item types.
    List {
        /// Name.
        name: String,
        /// Count type.
        count: ScalarType,
        /// Item type.
        item: ScalarType,
    },
}

impl Property {
    fn name(&self) -> &str {
        match self {
            Property::Scalar { name, .. } | Property::List { name, .. } => name,
        }
    }
}

/// An element declaration.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Element {
    /// Name.
    pub name: String,
    /// Declared count.
    pub count: u64,
    /// Properties in order.
    pub properties: Vec<Property>,
}

/// PLY encodings.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Encoding {
    /// ascii
    Ascii,
    /// binary_little_endian
    BinaryLe,
    /// binary_big_endian
    BinaryBe,
}

/// A parsed PLY header.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PlyHeader {
    /// Encoding.
    pub encoding: Encoding,
    /// Elements in order.
    pub elements: Vec<Element>,
    /// Byte length of the header including `end_header\n`.
    pub header_len: usize,
    /// Comment lines.
    pub comments: Vec<String>,
}

/// Largest header we accept; real headers are a few hundred bytes.
pub const MAX_HEADER_BYTES: usize = 1 << 20;

/// Parses a PLY header from the start of a file. Errors say what and at which line.
pub fn parse_header(bytes: &[u8]) -> Result<PlyHeader, String> {
    let mut pos = 0usize;
    let mut line_no = 0usize;
    let mut next_line = |pos: &mut usize| -> Option<(usize, String)> {
        if *pos >= bytes.len() || *pos >= MAX_HEADER_BYTES {
            return None;
        }
        let rest = &bytes[*pos..];
        let end = rest.iter().position(|&b| b == b'\n')?;
        let line = String::from_utf8_lossy(&rest[..end]).trim_end_matches('\r').to_string();
        *pos += end + 1;
        line_no += 1;
        Some((line_no, line))
    };
    match next_line(&mut pos) {
        Some((_, l)) if l.trim() == "ply" => {}
        _ => return Err("missing 'ply' magic line".into()),
    }
    let mut encoding = None;
    let mut elements: Vec<Element> = Vec::new();
    let mut comments = Vec::new();
    loop {
        let Some((no, line)) = next_line(&mut pos) else {
            return Err(format!("header has no end_header line within {} bytes", bytes.len().min(MAX_HEADER_BYTES)));
        };
        let toks: Vec<&str> = line.split_whitespace().collect();
        match toks.first().copied() {
            None => continue,
            Some("end_header") => break,
            Some("comment") | Some("obj_info") => comments.push(line.trim_start_matches("comment").trim().to_string()),
            Some("format") => {
                encoding = Some(match toks.get(1).copied() {
                    Some("ascii") => Encoding::Ascii,
                    Some("binary_little_endian") => Encoding::BinaryLe,
                    Some("binary_big_endian") => Encoding::BinaryBe,
                    other => return Err(format!("line {no}: unknown format {:?}", other.unwrap_or(""))),
                });
            }
            Some("element") => {
                if toks.len() != 3 {
                    return Err(format!("line {no}: malformed element line {line:?}"));
                }
                let count: u64 =
                    toks[2].parse().map_err(|_| format!("line {no}: element count {:?} is not a non-negative integer", toks[2]))?;
                elements.push(Element { name: toks[1].to_string(), count, properties: Vec::new() });
            }
            Some("property") => {
                let Some(el) = elements.last_mut() else {
                    return Err(format!("line {no}: property before any element"));
                };
                let prop = if toks.get(1) == Some(&"list") {
                    if toks.len() != 5 {
                        return Err(format!("line {no}: malformed list property {line:?}"));
                    }
                    let count = ScalarType::parse(toks[2]).ok_or_else(|| format!("line {no}: unknown property type {:?}", toks[2]))?;
                    let item = ScalarType::parse(toks[3]).ok_or_else(|| format!("line {no}: unknown property type {:?}", toks[3]))?;
                    Property::List { name: toks[4].to_string(), count, item }
                } else {
                    if toks.len() != 3 {
                        return Err(format!("line {no}: malformed property {line:?}"));
                    }
                    let ty = ScalarType::parse(toks[1]).ok_or_else(|| format!("line {no}: unknown property type {:?}", toks[1]))?;
                    Property::Scalar { name: toks[2].to_string(), ty }
                };
                el.properties.push(prop);
            }
            Some(other) => return Err(format!("line {no}: unknown header keyword {other:?}")),
        }
    }
    let encoding = encoding.ok_or("header has no format line")?;
    Ok(PlyHeader { encoding, elements, header_len: pos, comments })
}

/// Where the vertex fields sit in a record.
#[derive(Debug, Clone)]
struct VertexPlan {
    /// Property index of x, y, z.
    xyz: [usize; 3],
    normals: Option<[usize; 3]>,
    rgb: Option<[usize; 3]>,
    types: Vec<ScalarType>,
    /// Byte offsets (binary).
    offsets: Vec<usize>,
    stride: usize,
}

fn vertex_plan(el: &Element) -> Result<VertexPlan, String> {
    let mut types = Vec::new();
    let mut offsets = Vec::new();
    let mut off = 0;
    for p in &el.properties {
        match p {
            Property::List { name, .. } => return Err(format!("vertex property {name:?} is a list (not supported on the vertex element)")),
            Property::Scalar { ty, .. } => {
                types.push(*ty);
                offsets.push(off);
                off += ty.size();
            }
        }
    }
    let find = |names: &[&str]| names.iter().find_map(|n| el.properties.iter().position(|p| p.name() == *n));
    let x = find(&["x"]);
    let y = find(&["y"]);
    let z = find(&["z"]);
    let (Some(x), Some(y), Some(z)) = (x, y, z) else {
        return Err("vertex element lacks x, y or z".into());
    };
    let normals = match (find(&["nx"]), find(&["ny"]), find(&["nz"])) {
        (Some(a), Some(b), Some(c)) => Some([a, b, c]),
        _ => None,
    };
    let rgb = match (find(&["red", "r"]), find(&["green", "g"]), find(&["blue", "b"])) {
        (Some(a), Some(b), Some(c)) => Some([a, b, c]),
        _ => None,
    };
    Ok(VertexPlan { xyz: [x, y, z], normals, rgb, types, offsets, stride: off })
}

#[inline]
fn colour16(ty: ScalarType, v: f64) -> u16 {
    match ty {
        ScalarType::U8 | ScalarType::I8 => (v.clamp(0.0, 255.0) as u16) * 257,
        ScalarType::F32 | ScalarType::F64 => (v.clamp(0.0, 1.0) * 65535.0).round() as u16,
        _ => v.clamp(0.0, 65535.0) as u16,
    }
}

enum Body {
    /// Memory-mapped binary records.
    Binary { file: File, data_offset: u64, big: bool },
    /// Buffered text lines.
    Ascii { reader: BufReader<File>, line_no: u64 },
}

/// A PLY point source.
pub struct PlySource {
    path: PathBuf,
    info: SourceInfo,
    plan: VertexPlan,
    body: Body,
    next_record: u64,
    end_record: u64,
    allow_truncated: bool,
    stats: ReadStats,
}

impl PlySource {
    /// Parses the header and locates the vertex records.
    pub fn open(path: &Path, opts: &ReadOptions) -> Result<PlySource, ReadError> {
        let mut file = open_file(path)?;
        let io = |source| ReadError::Io { path: path.to_path_buf(), source };
        let file_len = file.metadata().map_err(io)?.len();
        let mut head = Vec::new();
        {
            use std::io::Read;
            (&mut file).take(MAX_HEADER_BYTES as u64).read_to_end(&mut head).map_err(io)?;
        }
        let header = parse_header(&head).map_err(|w| ReadError::bad(path, format!("invalid PLY header: {w}")))?;
        let vi =
            header.elements.iter().position(|e| e.name == "vertex").ok_or_else(|| ReadError::bad(path, "PLY has no vertex element"))?;
        let plan = vertex_plan(&header.elements[vi]).map_err(|w| ReadError::bad(path, w))?;
        let declared = header.elements[vi].count;
        let mut attributes = Vec::new();
        if plan.normals.is_some() {
            attributes.push("normals".to_string());
        }
        if plan.rgb.is_some() {
            attributes.push("rgb".to_string());
        }
        for (i, p) in header.elements[vi].properties.iter().enumerate() {
            let used = plan.xyz.contains(&i) || plan.normals.is_some_and(|n| n.contains(&i)) || plan.rgb.is_some_and(|n| n.contains(&i));
            if !used {
                attributes.push(format!("{} (skipped)", p.name()));
            }
        }
        let (body, end_record, version) = match header.encoding {
            Encoding::Ascii => {
                file.seek(SeekFrom::Start(header.header_len as u64)).map_err(io)?;
                let mut reader = BufReader::with_capacity(1 << 20, file);
                let mut line_no = 0u64;
                // Skip the lines of the elements before `vertex` (one line per item in ascii).
                let skip: u64 = header.elements[..vi].iter().map(|e| e.count).sum();
                let mut buf = String::new();
                for _ in 0..skip {
                    buf.clear();
                    if reader.read_line(&mut buf).map_err(io)? == 0 {
                        return Err(ReadError::bad(
                            path,
                            format!("file ends inside element data before the vertex element (line {line_no})"),
                        ));
                    }
                    line_no += 1;
                }
                (Body::Ascii { reader, line_no }, declared, "ascii 1.0")
            }
            Encoding::BinaryLe | Encoding::BinaryBe => {
                let mut data_offset = header.header_len as u64;
                for e in &header.elements[..vi] {
                    let mut size = 0u64;
                    for p in &e.properties {
                        match p {
                            Property::Scalar { ty, .. } => size += ty.size() as u64,
                            Property::List { name, .. } => {
                                return Err(ReadError::bad(
                                    path,
                                    format!(
                                        "element {:?} before the vertex element has list property {name:?} (cannot locate vertices)",
                                        e.name
                                    ),
                                ));
                            }
                        }
                    }
                    data_offset = data_offset.saturating_add(size.saturating_mul(e.count));
                }
                let available = file_len.saturating_sub(data_offset) / plan.stride.max(1) as u64;
                let end = if available < declared {
                    if !opts.allow_truncated {
                        return Err(ReadError::Truncated { path: path.to_path_buf(), declared, available });
                    }
                    tracing::warn!(path = %path.display(), declared, available, "truncated PLY: reading the valid prefix");
                    available
                } else {
                    declared
                };
                let big = header.encoding == Encoding::BinaryBe;
                (Body::Binary { file, data_offset, big }, end, if big { "binary_big_endian 1.0" } else { "binary_little_endian 1.0" })
            }
        };
        let info = SourceInfo {
            path: path.to_path_buf(),
            format: super::Format::Ply,
            version: version.to_string(),
            point_format: None,
            header_point_count: Some(declared),
            readable_records: Some(end_record),
            header_bounds_min: None,
            header_bounds_max: None,
            scale: None,
            offset: None,
            crs_wkt: None,
            geotiff_keys: Vec::new(),
            unit: LengthUnit::Unknown,
            attributes,
        };
        Ok(PlySource {
            path: path.to_path_buf(),
            info,
            plan,
            body,
            next_record: 0,
            end_record,
            allow_truncated: opts.allow_truncated,
            stats: ReadStats::default(),
        })
    }
}

fn decode_binary(bytes: &[u8], plan: &VertexPlan, big: bool, out: &mut PointBatch) {
    let n = bytes.len() / plan.stride;
    out.positions.resize(n, [0.0; 3]);
    let s = plan.stride;
    let [ix, iy, iz] = plan.xyz;
    let (ox, oy, oz) = (plan.offsets[ix], plan.offsets[iy], plan.offsets[iz]);
    let (tx, ty, tz) = (plan.types[ix], plan.types[iy], plan.types[iz]);
    const C: usize = 16 * 1024;
    out.positions.par_chunks_mut(C).enumerate().for_each(|(ci, pos)| {
        for (k, p) in pos.iter_mut().enumerate() {
            let r = &bytes[(ci * C + k) * s..];
            *p = [tx.read(&r[ox..], big), ty.read(&r[oy..], big), tz.read(&r[oz..], big)];
        }
    });
    if let Some(nrm) = plan.normals {
        out.normals.resize(n, [0.0; 3]);
        for (k, v) in out.normals.iter_mut().enumerate() {
            let r = &bytes[k * s..];
            *v = nrm.map(|i| plan.types[i].read(&r[plan.offsets[i]..], big) as f32);
        }
    }
    if let Some(rgb) = plan.rgb {
        out.rgb.resize(n, [0; 3]);
        for (k, v) in out.rgb.iter_mut().enumerate() {
            let r = &bytes[k * s..];
            *v = rgb.map(|i| colour16(plan.types[i], plan.types[i].read(&r[plan.offsets[i]..], big)));
        }
    }
}

impl PointSource for PlySource {
    fn info(&self) -> &SourceInfo {
        &self.info
    }

    fn fill(&mut self, batch: &mut PointBatch, max_records: usize) -> Result<usize, ReadError> {
        batch.clear();
        let n = (self.end_record - self.next_record).min(max_records.max(1) as u64) as usize;
        if n == 0 {
            return Ok(0);
        }
        match &mut self.body {
            Body::Binary { file, data_offset, big } => {
                let offset = *data_offset + self.next_record * self.plan.stride as u64;
                let window =
                    Window::map(file, offset, n * self.plan.stride).map_err(|source| ReadError::Io { path: self.path.clone(), source })?;
                let Some(window) = window else {
                    return Err(ReadError::bad(
                        &self.path,
                        format!("file shrank while reading (vertex {} no longer present)", self.next_record),
                    ));
                };
                decode_binary(window.bytes(), &self.plan, *big, batch);
            }
            Body::Ascii { reader, line_no } => {
                let mut line = String::new();
                let nprops = self.plan.types.len();
                let mut vals = vec![0f64; nprops];
                for _ in 0..n {
                    line.clear();
                    let got = reader.read_line(&mut line).map_err(|source| ReadError::Io { path: self.path.clone(), source })?;
                    *line_no += 1;
                    if got == 0 {
                        let available = self.next_record + batch.len() as u64;
                        if !self.allow_truncated {
                            return Err(ReadError::Truncated { path: self.path.clone(), declared: self.end_record, available });
                        }
                        tracing::warn!(path = %self.path.display(), declared = self.end_record, available, "truncated PLY: reading the valid prefix");
                        self.end_record = available;
                        self.info.readable_records = Some(available);
                        let consumed = batch.len();
                        self.next_record += consumed as u64;
                        self.stats.records_read += consumed as u64;
                        self.stats.dropped_nonfinite += batch.drop_nonfinite_from(0);
                        self.stats.points_delivered += batch.len() as u64;
                        return Ok(consumed);
                    }
                    let mut toks = line.split_ascii_whitespace();
                    for (i, v) in vals.iter_mut().enumerate() {
                        let t = toks.next().ok_or_else(|| {
                            ReadError::bad(&self.path, format!("vertex line {} has {i} values, expected {nprops}", *line_no))
                        })?;
                        let x: f64 = t
                            .parse()
                            .map_err(|_| ReadError::bad(&self.path, format!("vertex line {}: {t:?} is not a number", *line_no)))?;
                        // Values take the declared type, as a binary file of the same header would.
                        *v = if self.plan.types[i] == ScalarType::F32 { x as f32 as f64 } else { x };
                    }
                    batch.positions.push(self.plan.xyz.map(|i| vals[i]));
                    if let Some(nrm) = self.plan.normals {
                        batch.normals.push(nrm.map(|i| vals[i] as f32));
                    }
                    if let Some(rgb) = self.plan.rgb {
                        batch.rgb.push(rgb.map(|i| colour16(self.plan.types[i], vals[i])));
                    }
                }
            }
        }
        self.next_record += n as u64;
        self.stats.records_read += n as u64;
        self.stats.dropped_nonfinite += batch.drop_nonfinite_from(0);
        self.stats.points_delivered += batch.len() as u64;
        Ok(n)
    }

    fn stats(&self) -> ReadStats {
        self.stats
    }
}
