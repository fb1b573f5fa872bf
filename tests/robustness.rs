//! Corrupted variants of real files (or of generated fixtures when ../shared is absent):
//! truncations, header bit flips and wrong counts. Each read returns an error or a correct
//! subset (a prefix of the intact file's points) — never a panic.

mod common;

use std::path::{Path, PathBuf};

use ppsurf_stream::io::{self, ReadOptions};

fn sources(dir: &Path) -> Vec<PathBuf> {
    let mut v = Vec::new();
    if let Some(data) = common::shared_data("corrupted_variants_never_panic") {
        for f in [
            "scans/simple.las",
            "scans/test1_4.las",
            "scans/simple1_3.las",
            "scans/simple.laz",
            "scans/autzen_trim.laz",
            "scans/b9_training.ply",
            "scans/face000.ply",
            "scans/kitten.xyz",
        ] {
            v.push(data.join(f));
        }
        // An ascii PLY, made small from the real one.
        let text = std::fs::read_to_string(data.join("scans/building.ply")).unwrap();
        let body: Vec<&str> = text.lines().skip_while(|l| *l != "end_header").skip(1).take(3000).collect();
        let head: String = text
            .lines()
            .take_while(|l| *l != "end_header")
            .map(|l| if l.starts_with("element vertex") { "element vertex 3000".to_string() } else { l.to_string() } + "\n")
            .collect();
        let p = dir.join("building_small.ply");
        std::fs::write(&p, head + "end_header\n" + &body.join("\n") + "\n").unwrap();
        v.push(p);
    } else {
        let pts = common::points(5000, 9);
        for (name, ver, fmt) in [("g.las", (1, 2), 3u8), ("g14.las", (1, 4), 7), ("g.laz", (1, 2), 1)] {
            let p = dir.join(name);
            common::write_las(&p, ver, fmt, &pts);
            v.push(p);
        }
        let xyz: Vec<[f64; 3]> = pts.iter().map(|p| p.xyz).collect();
        for (name, enc) in [("g.ply", common::Enc::Le), ("gb.ply", common::Enc::Be), ("ga.ply", common::Enc::Ascii)] {
            let p = dir.join(name);
            common::write_ply(&p, enc, false, &xyz);
            v.push(p);
        }
        let p = dir.join("g.xyz");
        std::fs::write(&p, xyz.iter().map(|q| format!("{} {} {}\n", q[0], q[1], q[2])).collect::<String>()).unwrap();
        v.push(p);
    }
    v
}

fn variants(bytes: &[u8], seed: u64) -> Vec<(String, Vec<u8>, bool)> {
    let mut out = Vec::new();
    let n = bytes.len();
    // 12 truncations, from inside the header to one byte short.
    for k in 0..12 {
        let at = match k {
            0 => 0,
            1 => 3,
            2 => 100.min(n - 1),
            3 => 230.min(n - 1),
            _ => (n as u64 * (k as u64 - 3) / 9) as usize,
        }
        .min(n - 1);
        out.push((format!("truncated at {at}"), bytes[..at].to_vec(), true));
    }
    out.push(("truncated by one byte".into(), bytes[..n - 1].to_vec(), true));
    // 12 bit flips in the first 400 bytes (header and VLRs).
    let mut s = seed;
    for _ in 0..12 {
        s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        let pos = ((s >> 33) as usize) % n.min(400);
        let bit = (s >> 20) % 8;
        let mut b = bytes.to_vec();
        b[pos] ^= 1 << bit;
        out.push((format!("bit {bit} flipped at byte {pos}"), b, false));
    }
    // Wrong counts.
    if bytes.starts_with(b"LASF") {
        for (off, v) in [(107usize, 0u32), (107, 1), (107, u32::MAX), (107, 7)] {
            let mut b = bytes.to_vec();
            b[off..off + 4].copy_from_slice(&v.to_le_bytes());
            out.push((format!("legacy count set to {v}"), b, false));
        }
    } else if bytes.starts_with(b"ply") {
        let text = String::from_utf8_lossy(&bytes[..bytes.len().min(2000)]).to_string();
        if let Some(i) = text.find("element vertex ") {
            let end = i + text[i..].find('\n').unwrap();
            for repl in ["element vertex 0", "element vertex 1", "element vertex 99999999999", "element vertex 12"] {
                let mut b = bytes[..i].to_vec();
                b.extend_from_slice(repl.as_bytes());
                b.extend_from_slice(&bytes[end..]);
                out.push((repl.to_string(), b, false));
            }
        }
    } else {
        let mut b = bytes.to_vec();
        b.splice(0..0, b"1 2\n".iter().copied());
        out.push(("a short line first".into(), b, false));
        let mut b = bytes.to_vec();
        let mid = n / 2;
        b[mid] = b'x';
        out.push(("a letter in the middle".into(), b, false));
    }
    out
}

#[test]
fn corrupted_variants_never_panic() {
    let dir = tempfile::tempdir().unwrap();
    let mut total = 0;
    for src in sources(dir.path()) {
        let ext = src.extension().unwrap().to_string_lossy().to_string();
        let bytes = std::fs::read(&src).unwrap();
        let keep_all = ReadOptions { keep_all_records: true, ..Default::default() };
        let (_, intact, _) = io::read_all(&src, &keep_all).unwrap_or_else(|e| panic!("intact {}: {e}", src.display()));
        let vs = variants(&bytes, bytes.len() as u64);
        assert!(vs.len() >= 20, "{}: only {} variants", src.display(), vs.len());
        for (i, (what, data, truncation)) in vs.into_iter().enumerate() {
            let p = dir.path().join(format!("v{i}.{ext}"));
            std::fs::write(&p, &data).unwrap();
            for allow in [false, true] {
                let opts = ReadOptions { allow_truncated: allow, keep_all_records: true, ..Default::default() };
                let r = std::panic::catch_unwind(|| io::read_all(&p, &opts).map(|(_, b, _)| b));
                let r = r.unwrap_or_else(|_| panic!("{} [{what}] allow_truncated={allow}: panicked", src.display()));
                if let (Ok(b), true) = (r, truncation) {
                    // A truncated file yields a prefix of the intact points (text formats may
                    // lose precision on the last, cut line, so compare all but the last).
                    assert!(b.len() <= intact.len(), "{} [{what}]: {} > {}", src.display(), b.len(), intact.len());
                    let k = b.len().saturating_sub(1);
                    assert_eq!(&b.positions[..k], &intact.positions[..k], "{} [{what}]: not a prefix", src.display());
                }
                total += 1;
            }
        }
    }
    assert!(total >= 40);
}
