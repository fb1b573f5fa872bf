//! Writes a small sample scan (noisy samples of a sphere on a slab, metres) as XYZ text: the
//! README's sample input, made by the repository itself (no third-party data).

use std::io::Write;

use ppsurf_stream::model::knn::Rng;

fn main() -> std::io::Result<()> {
    let path = std::env::args().nth(1).unwrap_or_else(|| "sample.xyz".into());
    let mut rng = Rng(2026);
    let mut out = std::io::BufWriter::new(std::fs::File::create(&path)?);
    writeln!(out, "x y z")?;
    let mut n = 0;
    while n < 40_000 {
        // Sphere of radius 1 m centred 1.2 m above a 4 m x 4 m slab, 5 mm noise.
        let v = [rng.normal(), rng.normal(), rng.normal()];
        let len = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        let r = 1.0 + 0.005 * rng.normal();
        let p = [v[0] / len * r, v[1] / len * r, v[2] / len * r + 1.2];
        if p[2] > 0.0 {
            writeln!(out, "{:.4} {:.4} {:.4}", p[0] + 500_000.0, p[1] + 5_000_000.0, p[2])?;
            n += 1;
        }
    }
    for _ in 0..40_000 {
        let p = [rng.f64() * 4.0 - 2.0, rng.f64() * 4.0 - 2.0, 0.005 * rng.normal()];
        if p[0] * p[0] + p[1] * p[1] > 0.2 {
            writeln!(out, "{:.4} {:.4} {:.4}", p[0] + 500_000.0, p[1] + 5_000_000.0, p[2])?;
        }
    }
    out.flush()?;
    eprintln!("wrote {path}");
    Ok(())
}
