//! Reading triangle meshes (PLY through ply-rs-bw, OBJ, OFF) for `validate` and evaluation.
//! Polygons are fan-triangulated.

use std::path::Path;

use ply_rs_bw::parser::Parser;
use ply_rs_bw::ply::{DefaultElement, Property};

use super::TriMesh;
use crate::error::MeshError;

fn err(path: &Path, what: impl Into<String>) -> MeshError {
    MeshError::Read { path: path.to_path_buf(), what: what.into() }
}

/// An open or read failure: a missing file is its own error (exit 66, DESIGN.md §6).
fn io_err(path: &Path, e: &std::io::Error) -> MeshError {
    if e.kind() == std::io::ErrorKind::NotFound { MeshError::NotFound { path: path.to_path_buf() } } else { err(path, e.to_string()) }
}

fn scalar(p: &Property) -> Option<f64> {
    Some(match p {
        Property::Char(v) => *v as f64,
        Property::UChar(v) => *v as f64,
        Property::Short(v) => *v as f64,
        Property::UShort(v) => *v as f64,
        Property::Int(v) => *v as f64,
        Property::UInt(v) => *v as f64,
        Property::Float(v) => *v as f64,
        Property::Double(v) => *v,
        _ => return None,
    })
}

fn list(p: &Property) -> Option<Vec<i64>> {
    Some(match p {
        Property::ListChar(v) => v.iter().map(|&x| x as i64).collect(),
        Property::ListUChar(v) => v.iter().map(|&x| x as i64).collect(),
        Property::ListShort(v) => v.iter().map(|&x| x as i64).collect(),
        Property::ListUShort(v) => v.iter().map(|&x| x as i64).collect(),
        Property::ListInt(v) => v.iter().map(|&x| x as i64).collect(),
        Property::ListUInt(v) => v.iter().map(|&x| x as i64).collect(),
        _ => return None,
    })
}

fn push_polygon(path: &Path, mesh: &mut TriMesh, idx: &[i64], n: usize) -> Result<(), MeshError> {
    if idx.len() < 3 {
        return Err(err(path, format!("face {} has {} vertices", mesh.triangles.len(), idx.len())));
    }
    for &i in idx {
        if i < 0 || i as usize >= n {
            return Err(err(path, format!("face index {i} out of range (0..{n})")));
        }
    }
    for k in 1..idx.len() - 1 {
        mesh.triangles.push([idx[0] as u32, idx[k] as u32, idx[k + 1] as u32]);
    }
    Ok(())
}

/// Reads a mesh by extension (ply, obj, off).
pub fn read_mesh(path: &Path) -> Result<TriMesh, MeshError> {
    let ext = path.extension().map(|e| e.to_string_lossy().to_ascii_lowercase()).unwrap_or_default();
    match ext.as_str() {
        "ply" => read_ply(path),
        "obj" => read_obj(path),
        "off" => read_off(path),
        _ => Err(err(path, format!("unknown mesh extension {ext:?} (expected ply, obj or off)"))),
    }
}

fn read_ply(path: &Path) -> Result<TriMesh, MeshError> {
    let mut f = std::fs::File::open(path).map_err(|e| io_err(path, &e))?;
    let ply = Parser::<DefaultElement>::new().read_ply(&mut f).map_err(|e| err(path, e.to_string()))?;
    let mut mesh = TriMesh::default();
    let verts = ply.payload.get("vertex").ok_or_else(|| err(path, "no vertex element"))?;
    for (i, v) in verts.iter().enumerate() {
        let c = |k: &str| v.get(k).and_then(scalar).ok_or_else(|| err(path, format!("vertex {i} lacks a numeric {k}")));
        mesh.positions.push([c("x")?, c("y")?, c("z")?]);
    }
    if let Some(faces) = ply.payload.get("face") {
        let n = mesh.positions.len();
        for (i, fc) in faces.iter().enumerate() {
            let idx = fc
                .get("vertex_indices")
                .or_else(|| fc.get("vertex_index"))
                .and_then(list)
                .ok_or_else(|| err(path, format!("face {i} lacks vertex_indices")))?;
            push_polygon(path, &mut mesh, &idx, n)?;
        }
    }
    Ok(mesh)
}

fn read_obj(path: &Path) -> Result<TriMesh, MeshError> {
    let text = std::fs::read_to_string(path).map_err(|e| io_err(path, &e))?;
    let mut mesh = TriMesh::default();
    let mut faces: Vec<Vec<i64>> = Vec::new();
    for (no, line) in text.lines().enumerate() {
        let mut t = line.split_whitespace();
        match t.next() {
            Some("v") => {
                let c: Vec<f64> = t
                    .take(3)
                    .map(|s| s.parse().map_err(|_| err(path, format!("line {}: bad coordinate {s:?}", no + 1))))
                    .collect::<Result<_, _>>()?;
                if c.len() != 3 {
                    return Err(err(path, format!("line {}: vertex needs 3 coordinates", no + 1)));
                }
                mesh.positions.push([c[0], c[1], c[2]]);
            }
            Some("f") => {
                let mut idx = Vec::new();
                for s in t {
                    let first = s.split('/').next().unwrap_or("");
                    let i: i64 = first.parse().map_err(|_| err(path, format!("line {}: bad face index {s:?}", no + 1)))?;
                    // OBJ is 1-based; negative indices count from the end.
                    idx.push(if i < 0 { mesh.positions.len() as i64 + i } else { i - 1 });
                }
                faces.push(idx);
            }
            _ => {}
        }
    }
    let n = mesh.positions.len();
    for f in faces {
        push_polygon(path, &mut mesh, &f, n)?;
    }
    Ok(mesh)
}

fn read_off(path: &Path) -> Result<TriMesh, MeshError> {
    let text = std::fs::read_to_string(path).map_err(|e| io_err(path, &e))?;
    let mut toks = text.lines().map(|l| l.split('#').next().unwrap_or("")).flat_map(|l| l.split_whitespace());
    let head = toks.next().ok_or_else(|| err(path, "empty file"))?;
    let mut first = None;
    if head != "OFF" {
        if let Some(rest) = head.strip_prefix("OFF") {
            first = Some(rest.to_string());
        } else {
            return Err(err(path, format!("missing OFF magic, got {head:?}")));
        }
    }
    let mut num = |what: &str| -> Result<f64, MeshError> {
        let s = match first.take().filter(|s| !s.is_empty()) {
            Some(s) => s,
            None => toks.next().ok_or_else(|| err(path, format!("file ends before {what}")))?.to_string(),
        };
        s.parse::<f64>().map_err(|_| err(path, format!("{what}: {s:?} is not a number")))
    };
    let nv = num("vertex count")? as usize;
    let nf = num("face count")? as usize;
    let _ne = num("edge count")?;
    let mut mesh = TriMesh::default();
    for _ in 0..nv {
        mesh.positions.push([num("x")?, num("y")?, num("z")?]);
    }
    for _ in 0..nf {
        let k = num("face size")? as usize;
        let idx: Vec<i64> = (0..k).map(|_| num("face index").map(|v| v as i64)).collect::<Result<_, _>>()?;
        push_polygon(path, &mut mesh, &idx, nv)?;
    }
    Ok(mesh)
}
