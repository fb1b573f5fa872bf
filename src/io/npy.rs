//! Minimal `.npy` reader for little-endian f32/f64 arrays (the abc_minimal query files).

use std::path::Path;

use crate::error::ReadError;

/// Reads a `.npy` array as f32 values (C order) and its shape.
pub fn read_npy_f32(path: &Path) -> Result<(Vec<f32>, Vec<usize>), ReadError> {
    let bytes = std::fs::read(path).map_err(|source| match source.kind() {
        std::io::ErrorKind::NotFound => ReadError::NotFound { path: path.to_path_buf() },
        _ => ReadError::Io { path: path.to_path_buf(), source },
    })?;
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err(ReadError::bad(path, "missing .npy magic"));
    }
    let (hlen, start) = if bytes[6] == 1 {
        (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10)
    } else {
        (u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize, 12)
    };
    let header = std::str::from_utf8(bytes.get(start..start + hlen).ok_or_else(|| ReadError::bad(path, "truncated .npy header"))?)
        .map_err(|_| ReadError::bad(path, "non-text .npy header"))?;
    if header.contains("'fortran_order': True") {
        return Err(ReadError::bad(path, "fortran-order arrays are not supported"));
    }
    let descr = if header.contains("'<f4'") {
        4
    } else if header.contains("'<f8'") {
        8
    } else {
        return Err(ReadError::bad(path, format!("unsupported dtype in {header:?} (need <f4 or <f8)")));
    };
    let shape_txt = header
        .split("'shape':")
        .nth(1)
        .and_then(|s| s.split('(').nth(1))
        .and_then(|s| s.split(')').next())
        .ok_or_else(|| ReadError::bad(path, "no shape in .npy header"))?;
    let shape: Vec<usize> = shape_txt
        .split(',')
        .filter(|t| !t.trim().is_empty())
        .map(|t| t.trim().parse().map_err(|_| ReadError::bad(path, format!("bad shape {shape_txt:?}"))))
        .collect::<Result<_, _>>()?;
    let n: usize = shape.iter().product();
    let data = &bytes[start + hlen..];
    if data.len() < n * descr {
        return Err(ReadError::Truncated { path: path.to_path_buf(), declared: n as u64, available: (data.len() / descr) as u64 });
    }
    let v = if descr == 4 {
        data[..n * 4].chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
    } else {
        data[..n * 8].chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8])) as f32).collect()
    };
    Ok((v, shape))
}
