//! Fixture generators shared by the integration tests: small LAS/LAZ/PLY/XYZ files the tests
//! write themselves (no third-party data in the repository).
#![allow(dead_code)]

use std::io::Write;
use std::path::{Path, PathBuf};

/// One generated point.
#[derive(Debug, Clone, Copy)]
pub struct Pt {
    pub xyz: [f64; 3],
    pub intensity: u16,
    pub class: u8,
    pub withheld: bool,
    pub rgb: [u16; 3],
}

/// Deterministic UTM-like points (coordinates around 5e5 / 5e6, millimetre grid).
pub fn points(n: usize, seed: u64) -> Vec<Pt> {
    let mut s = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
    let mut next = move || {
        s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (s >> 33) as u32
    };
    (0..n)
        .map(|i| {
            let mm = |v: u32, base: f64| base + (v % 100_000) as f64 * 0.001;
            Pt {
                xyz: [mm(next(), 500_000.0), mm(next(), 5_000_000.0), mm(next(), 100.0)],
                intensity: (next() % 65536) as u16,
                class: [2u8, 6, 7, 18, 1][i % 5],
                withheld: i % 13 == 0,
                rgb: [(next() % 65536) as u16, (next() % 65536) as u16, (next() % 65536) as u16],
            }
        })
        .collect()
}

/// Writes a LAS/LAZ file (by extension) with the given version and point format.
pub fn write_las(path: &Path, version: (u8, u8), format: u8, pts: &[Pt]) {
    let mut b = las::Builder::from(version);
    b.point_format = las::point::Format::new(format).unwrap();
    if path.extension().is_some_and(|e| e == "laz") {
        b.point_format.is_compressed = true;
    }
    b.transforms = las::Vector {
        x: las::Transform { scale: 0.001, offset: 500_000.0 },
        y: las::Transform { scale: 0.001, offset: 5_000_000.0 },
        z: las::Transform { scale: 0.001, offset: 0.0 },
    };
    let header = b.into_header().unwrap();
    let mut w = las::Writer::from_path(path, header).unwrap();
    let fmt = las::point::Format::new(format).unwrap();
    for p in pts {
        let mut q = las::Point {
            x: p.xyz[0],
            y: p.xyz[1],
            z: p.xyz[2],
            intensity: p.intensity,
            return_number: 1,
            number_of_returns: 1,
            ..Default::default()
        };
        q.classification = las::point::Classification::new(p.class).unwrap();
        q.is_withheld = p.withheld;
        if fmt.has_gps_time {
            q.gps_time = Some(1.0);
        }
        if fmt.has_color {
            q.color = Some(las::Color::new(p.rgb[0], p.rgb[1], p.rgb[2]));
        }
        if fmt.has_nir {
            q.nir = Some(7);
        }
        if fmt.has_waveform {
            q.waveform = Some(Default::default());
        }
        w.write_point(q).unwrap();
    }
    w.close().unwrap();
}

/// PLY encodings for fixtures.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Enc {
    Ascii,
    Le,
    Be,
}

/// Writes a PLY point file: a leading `camera` element, vertices with xyz (double or float),
/// normals, uchar colours and an int property to skip, then an empty face list element.
pub fn write_ply(path: &Path, enc: Enc, double: bool, xyz: &[[f64; 3]]) {
    let mut f = std::fs::File::create(path).unwrap();
    let ty = if double { "double" } else { "float" };
    let fmt = match enc {
        Enc::Ascii => "ascii",
        Enc::Le => "binary_little_endian",
        Enc::Be => "binary_big_endian",
    };
    write!(
        f,
        "ply\nformat {fmt} 1.0\ncomment fixture\nelement camera 1\nproperty float view_px\nproperty int viewportx\n\
         element vertex {}\nproperty {ty} x\nproperty {ty} y\nproperty {ty} z\nproperty float nx\nproperty float ny\nproperty float nz\n\
         property uchar red\nproperty uchar green\nproperty uchar blue\nproperty int label\nelement face 0\nproperty list uchar int vertex_indices\nend_header\n",
        xyz.len()
    )
    .unwrap();
    let mut buf = Vec::new();
    macro_rules! put {
        ($v:expr) => {
            match enc {
                Enc::Le => buf.extend_from_slice(&$v.to_le_bytes()),
                Enc::Be => buf.extend_from_slice(&$v.to_be_bytes()),
                Enc::Ascii => unreachable!(),
            }
        };
    }
    if enc == Enc::Ascii {
        writeln!(f, "0.5 640").unwrap();
        for (i, p) in xyz.iter().enumerate() {
            writeln!(f, "{:.17e} {:.17e} {:.17e} 0 0 1 {} {} {} {}", p[0], p[1], p[2], i % 256, 7, 9, i).unwrap();
        }
        return;
    }
    put!(0.5f32);
    put!(640i32);
    for (i, p) in xyz.iter().enumerate() {
        for c in p {
            if double {
                put!(*c);
            } else {
                put!(*c as f32);
            }
        }
        put!(0f32);
        put!(0f32);
        put!(1f32);
        buf.push((i % 256) as u8);
        buf.push(7);
        buf.push(9);
        put!(i as i32);
    }
    f.write_all(&buf).unwrap();
}

/// `../shared/data` if present, else None after printing a notice.
pub fn shared_data(test: &str) -> Option<PathBuf> {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data");
    if p.is_dir() {
        Some(p)
    } else {
        eprintln!("NOTICE: {test}: ../shared/data is absent; skipping");
        None
    }
}

/// A scene 3 × 2 × 1.1 units at UTM-like coordinates: a sphere, a torus and a ground slab.
pub fn scene(path: &Path) -> f64 {
    let mut rng = ppsurf_stream::model::knn::Rng(11);
    let mut s = String::new();
    let off = [431_000.0, 5_400_000.0, 120.0];
    let mut push = |p: [f64; 3]| s.push_str(&format!("{:.6} {:.6} {:.6}\n", p[0] + off[0], p[1] + off[1], p[2] + off[2]));
    for _ in 0..6000 {
        let v = [rng.normal(), rng.normal(), rng.normal()];
        let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        push([0.5 * v[0] / n, 0.5 * v[1] / n, 0.5 * v[2] / n + 0.6]);
    }
    for _ in 0..6000 {
        let (u, w) = (rng.f64() * std::f64::consts::TAU, rng.f64() * std::f64::consts::TAU);
        let r = 0.6 + 0.2 * w.cos();
        push([r * u.cos() + 1.5, r * u.sin(), 0.2 * w.sin() + 0.3]);
    }
    for _ in 0..8000 {
        push([rng.f64() * 3.1 - 0.8, rng.f64() * 2.0 - 1.0, 0.0]);
    }
    std::fs::write(path, s).unwrap();
    3.1 // largest extent
}

/// Vertices (position bits, colour) and faces of [`canonical_mesh`].
pub type CanonicalMesh = (Vec<([u64; 3], [u16; 3])>, Vec<[u32; 3]>);

/// A mesh file in a canonical form: vertices (position bits and colour) sorted, faces renumbered,
/// each rotated to start at its smallest vertex (orientation kept) and sorted. Two files with
/// the same canonical form hold the same mesh whatever the order it was written in (the stitch
/// writes tile by tile, so the order follows the tiling).
#[allow(dead_code)]
pub fn canonical_mesh(path: &Path) -> CanonicalMesh {
    let mesh = ppsurf_stream::mesh::meshio::read_mesh(path).unwrap();
    let mut rgb = Vec::new();
    let mut src = ppsurf_stream::io::open(path, &Default::default()).unwrap();
    let mut batch = Default::default();
    while src.fill(&mut batch, 1 << 16).unwrap() > 0 {
        rgb.extend_from_slice(&batch.rgb);
    }
    let key = |i: usize| (mesh.positions[i].map(f64::to_bits), rgb.get(i).copied().unwrap_or_default());
    let mut order: Vec<usize> = (0..mesh.positions.len()).collect();
    order.sort_by_key(|&i| key(i));
    let mut rank = vec![0u32; order.len()];
    for (r, &i) in order.iter().enumerate() {
        rank[i] = r as u32;
    }
    let mut faces: Vec<[u32; 3]> = mesh
        .triangles
        .iter()
        .map(|t| {
            let f = t.map(|v| rank[v as usize]);
            let k = (0..3).min_by_key(|&k| f[k]).unwrap();
            [f[k], f[(k + 1) % 3], f[(k + 2) % 3]]
        })
        .collect();
    faces.sort_unstable();
    (order.into_iter().map(key).collect(), faces)
}
