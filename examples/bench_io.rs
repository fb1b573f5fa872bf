//! I/O benchmark: `gen DIR N` writes N-point LAS 1.4 (pf 6), LAZ and binary PLY files;
//! `read FILE REPS` reads one in 1M-record chunks REPS times and prints the median rate, with a
//! raw byte-scan of the same mapped file in the same run as the baseline.

use std::path::Path;
use std::time::Instant;

use ppsurf_stream::io::{self, PointBatch, ReadOptions};

fn generate(dir: &Path, n: usize) {
    std::fs::create_dir_all(dir).unwrap();
    let mut b = las::Builder::from((1, 4));
    b.point_format = las::point::Format::new(6).unwrap();
    b.transforms = las::Vector {
        x: las::Transform { scale: 0.001, offset: 500_000.0 },
        y: las::Transform { scale: 0.001, offset: 5_000_000.0 },
        z: las::Transform { scale: 0.001, offset: 0.0 },
    };
    let header = b.clone().into_header().unwrap();
    let mut w_las = las::Writer::from_path(dir.join("bench.las"), header.clone()).unwrap();
    let mut bz = b;
    bz.point_format.is_compressed = true;
    let mut w_laz = las::Writer::from_path(dir.join("bench.laz"), bz.into_header().unwrap()).unwrap();
    let mut ply = std::io::BufWriter::new(std::fs::File::create(dir.join("bench.ply")).unwrap());
    use std::io::Write;
    write!(
        ply,
        "ply\nformat binary_little_endian 1.0\nelement vertex {n}\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    )
    .unwrap();
    let mut s = 12345u64;
    for i in 0..n {
        s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        let x = (i % 4472) as f64 * 0.05 + ((s >> 40) % 1000) as f64 * 1e-5;
        let y = (i / 4472) as f64 * 0.05;
        let z = ((s >> 20) % 100_000) as f64 * 1e-4;
        let p = las::Point {
            x: 500_000.0 + x,
            y: 5_000_000.0 + y,
            z,
            return_number: 1,
            number_of_returns: 1,
            gps_time: Some(0.0),
            ..Default::default()
        };
        w_las.write_point(p.clone()).unwrap();
        w_laz.write_point(p).unwrap();
        for c in [x as f32, y as f32, z as f32] {
            ply.write_all(&c.to_le_bytes()).unwrap();
        }
    }
    w_las.close().unwrap();
    w_laz.close().unwrap();
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn read(path: &Path, reps: usize) {
    let opts = ReadOptions::default();
    let mut rates = Vec::new();
    let mut base = Vec::new();
    let mut n = 0u64;
    for _ in 0..reps {
        let t = Instant::now();
        let mut src = io::open(path, &opts).unwrap();
        let mut b = PointBatch::default();
        let mut count = 0u64;
        let mut check = 0.0;
        while src.fill(&mut b, 1 << 20).unwrap() > 0 {
            count += b.len() as u64;
            check += b.positions.last().map_or(0.0, |p| p[0]);
        }
        let dt = t.elapsed().as_secs_f64();
        std::hint::black_box(check);
        n = count;
        rates.push(count as f64 / dt / 1e6);
        // Baseline: sum every 4th byte of the file through a buffered read (memory bandwidth).
        let t = Instant::now();
        let bytes = std::fs::read(path).unwrap();
        let s: u64 = bytes.iter().step_by(4).map(|&b| b as u64).sum();
        std::hint::black_box(s);
        base.push(bytes.len() as f64 / t.elapsed().as_secs_f64() / 1e6);
    }
    println!(
        "{}: {n} points, median {:.1} M points/s over {reps} runs (runs: {:?}); baseline read+scan {:.0} MB/s",
        path.display(),
        median(rates.clone()),
        rates.iter().map(|r| (r * 10.0).round() / 10.0).collect::<Vec<_>>(),
        median(base)
    );
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    match args.get(1).map(String::as_str) {
        Some("gen") => generate(Path::new(&args[2]), args[3].parse().unwrap()),
        Some("read") => read(Path::new(&args[2]), args.get(3).map_or(5, |r| r.parse().unwrap())),
        _ => eprintln!("usage: bench_io gen DIR N | read FILE [REPS]"),
    }
}
