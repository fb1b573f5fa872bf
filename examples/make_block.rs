//! Writes a synthetic scan of a procedural city block as binary PLY (double x, y, z, metres,
//! UTM-like offset): rows of box buildings with pitched roofs on a ground slab, sampled
//! uniformly by area at 2,000 points per m², plus 3 mm range noise. Used for the memory and
//! throughput runs of BENCHMARKS.md (`tools/make_block.sh`): more points = a larger block at the
//! same density (the layout is scaled by a few percent so that the density is exact), so the
//! mesh and the tile count grow with the input, as for real scans, while the lattice (set by
//! the point spacing) stays the same.
//!
//! Usage: `make_block OUT.ply POINTS [SEED]`.

use std::io::Write;

use ppsurf_stream::model::knn::Rng;

/// One building: footprint box, wall height, ridge height (pitched roof along x).
struct House {
    lo: [f64; 2],
    hi: [f64; 2],
    wall: f64,
    ridge: f64,
}

fn main() -> std::io::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    if args.len() < 3 {
        eprintln!("usage: make_block OUT.ply POINTS [SEED]");
        std::process::exit(64);
    }
    let path = &args[1];
    let n: u64 = args[2].replace('_', "").parse().expect("POINTS: a count");
    let seed: u64 = args.get(3).map_or(7, |s| s.parse().expect("SEED"));
    let mut rng = Rng(seed);
    // About 2,000 points per m² of facade/roof/ground: a block of side L holds ~ n points.
    let density = 2000.0;
    let cell = 12.0; // a house and its street per 12 m
    // Surface per 12 m cell ≈ ground 144 + roof ~70 + facades ~4·8·6: ≈ 400 m². A grid of
    // about that many cells, then scaled so that the density is exact.
    let want_cells = ((n as f64 / density / 400.0).round() as usize).max(1);
    let cols = (want_cells as f64).sqrt().ceil() as usize;
    let rows = want_cells.div_ceil(cols);
    let mut houses = Vec::new();
    for i in 0..cols {
        for j in 0..rows {
            let (x0, y0) = (i as f64 * cell, j as f64 * cell);
            let (w, d) = (5.0 + 3.0 * rng.f64(), 5.0 + 3.0 * rng.f64());
            let wall = 4.0 + 6.0 * rng.f64();
            houses.push(House { lo: [x0 + 2.0, y0 + 2.0], hi: [x0 + 2.0 + w, y0 + 2.0 + d], wall, ridge: wall + 1.0 + 2.0 * rng.f64() });
        }
    }
    // Area of each part, so the points split by area.
    let areas = |houses: &[House], size: [f64; 2]| -> Vec<(f64, usize, u8)> {
        let mut parts = vec![(size[0] * size[1], 0, 0)]; // (area, house, kind 0 ground 1 walls 2 roof)
        for (k, h) in houses.iter().enumerate() {
            let (w, d) = (h.hi[0] - h.lo[0], h.hi[1] - h.lo[1]);
            parts.push((2.0 * (w + d) * h.wall, k, 1));
            let slope = ((h.ridge - h.wall).powi(2) + (d / 2.0).powi(2)).sqrt();
            parts.push((2.0 * w * slope, k, 2));
        }
        parts
    };
    let size0 = [cols as f64 * cell, rows as f64 * cell];
    let total0: f64 = areas(&houses, size0).iter().map(|p| p.0).sum();
    let scale = (n as f64 / density / total0).sqrt();
    for h in &mut houses {
        h.lo = h.lo.map(|v| v * scale);
        h.hi = h.hi.map(|v| v * scale);
        h.wall *= scale;
        h.ridge *= scale;
    }
    let size = size0.map(|v| v * scale);
    let parts = areas(&houses, size);
    let total: f64 = parts.iter().map(|p| p.0).sum();
    let off = [512_000.0, 5_402_000.0, 230.0];
    let mut out = std::io::BufWriter::with_capacity(1 << 22, std::fs::File::create(path)?);
    write!(
        out,
        "ply\nformat binary_little_endian 1.0\ncomment synthetic city block, {cols}x{rows} houses, seed {seed}\nelement vertex {n}\nproperty double x\nproperty double y\nproperty double z\nend_header\n"
    )?;
    let mut written = 0u64;
    for (pi, &(area, k, kind)) in parts.iter().enumerate() {
        let want = if pi + 1 == parts.len() { n - written } else { ((area / total) * n as f64).round() as u64 };
        let want = want.min(n - written);
        for _ in 0..want {
            let p = match kind {
                0 => {
                    // Ground, under the houses too (a basement slab the scan would not see is
                    // fine for a memory test; it keeps the ground one sheet).
                    [rng.f64() * size[0], rng.f64() * size[1], 0.0]
                }
                1 => {
                    let h = &houses[k];
                    let (w, d) = (h.hi[0] - h.lo[0], h.hi[1] - h.lo[1]);
                    let t = rng.f64() * 2.0 * (w + d);
                    let z = rng.f64() * h.wall;
                    if t < w {
                        [h.lo[0] + t, h.lo[1], z]
                    } else if t < w + d {
                        [h.hi[0], h.lo[1] + (t - w), z]
                    } else if t < 2.0 * w + d {
                        [h.hi[0] - (t - w - d), h.hi[1], z]
                    } else {
                        [h.lo[0], h.hi[1] - (t - 2.0 * w - d), z]
                    }
                }
                _ => {
                    let h = &houses[k];
                    let (x, s) = (h.lo[0] + rng.f64() * (h.hi[0] - h.lo[0]), rng.f64());
                    let half = 0.5 * (h.hi[1] - h.lo[1]);
                    let (y, z) = if rng.f64() < 0.5 {
                        (h.lo[1] + s * half, h.wall + s * (h.ridge - h.wall))
                    } else {
                        (h.hi[1] - s * half, h.wall + s * (h.ridge - h.wall))
                    };
                    [x, y, z]
                }
            };
            // 3 mm range-like noise.
            let q = [p[0] + 0.003 * rng.normal() + off[0], p[1] + 0.003 * rng.normal() + off[1], p[2] + 0.003 * rng.normal() + off[2]];
            for c in q {
                out.write_all(&c.to_le_bytes())?;
            }
        }
        written += want;
    }
    out.flush()?;
    eprintln!(
        "{path}: {written} points, block {:.1} m x {:.1} m, {} houses, {:.0} points/m²",
        size[0],
        size[1],
        houses.len(),
        n as f64 / total
    );
    Ok(())
}
