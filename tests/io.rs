//! Reader round trips on fixtures the tests generate, for every LAS point format, LAZ, PLY
//! encodings and XYZ text.

mod common;

use common::*;
use ppsurf_stream::io::{self, Format, ReadOptions};

#[test]
fn las_every_point_format_round_trips_and_filters() {
    let dir = tempfile::tempdir().unwrap();
    let pts = points(3000, 1);
    for format in 0..=10u8 {
        let version = if format >= 6 {
            (1, 4)
        } else if format >= 4 {
            (1, 3)
        } else {
            (1, 2)
        };
        let path = dir.path().join(format!("f{format}.las"));
        write_las(&path, version, format, &pts);
        assert_eq!(io::detect_format(&path).unwrap(), Format::Las);
        let all = ReadOptions { keep_all_records: true, ..Default::default() };
        let (info, b, stats) = io::read_all(&path, &all).unwrap();
        assert_eq!(info.point_format, Some(format));
        assert_eq!(b.len(), pts.len(), "format {format}");
        assert_eq!(stats.records_read, pts.len() as u64);
        for (p, q) in pts.iter().zip(&b.positions) {
            for a in 0..3 {
                assert!((p.xyz[a] - q[a]).abs() < 1e-6, "format {format}: {:?} vs {:?}", p.xyz, q);
            }
        }
        assert_eq!(b.intensity[10], pts[10].intensity);
        assert_eq!(b.classification[3], pts[3].class);
        let has_rgb = matches!(format, 2 | 3 | 5 | 7 | 8 | 10);
        assert_eq!(!b.rgb.is_empty(), has_rgb, "format {format}");
        if has_rgb {
            assert_eq!(b.rgb[5], pts[5].rgb);
        }
        // Default filter: withheld and classes 7, 18 dropped.
        let (_, f, st) = io::read_all(&path, &ReadOptions::default()).unwrap();
        let expect = pts.iter().filter(|p| !p.withheld && p.class != 7 && p.class != 18).count();
        assert_eq!(f.len(), expect, "format {format}");
        assert_eq!(st.dropped_withheld + st.dropped_class + f.len() as u64, pts.len() as u64);
        // --classes none keeps all but withheld.
        let keep = ReadOptions { classes_dropped: vec![], ..Default::default() };
        let (_, k, _) = io::read_all(&path, &keep).unwrap();
        assert_eq!(k.len(), pts.iter().filter(|p| !p.withheld).count());
    }
}

#[test]
fn laz_matches_las() {
    let dir = tempfile::tempdir().unwrap();
    let pts = points(70_000, 2);
    for format in [1u8, 3, 6, 7] {
        let version = if format >= 6 { (1, 4) } else { (1, 2) };
        let las_path = dir.path().join(format!("a{format}.las"));
        let laz_path = dir.path().join(format!("a{format}.laz"));
        write_las(&las_path, version, format, &pts);
        write_las(&laz_path, version, format, &pts);
        assert_eq!(io::detect_format(&laz_path).unwrap(), Format::Laz);
        let (_, a, _) = io::read_all(&las_path, &ReadOptions::default()).unwrap();
        let (_, b, _) = io::read_all(&laz_path, &ReadOptions::default()).unwrap();
        assert_eq!(a.positions, b.positions);
        assert_eq!(a.intensity, b.intensity);
        assert_eq!(a.rgb, b.rgb);
    }
}

#[test]
fn chunked_reads_equal_one_read() {
    let dir = tempfile::tempdir().unwrap();
    let pts = points(10_007, 3);
    let path = dir.path().join("c.las");
    write_las(&path, (1, 4), 6, &pts);
    let (_, whole, _) = io::read_all(&path, &ReadOptions::default()).unwrap();
    let mut src = io::open(&path, &ReadOptions::default()).unwrap();
    let mut b = io::PointBatch::default();
    let mut got = Vec::new();
    while src.fill(&mut b, 997).unwrap() > 0 {
        got.extend_from_slice(&b.positions);
    }
    assert_eq!(got, whole.positions);
}

#[test]
fn ply_encodings_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let xyz: Vec<[f64; 3]> = points(5000, 4).iter().map(|p| p.xyz).collect();
    for enc in [Enc::Ascii, Enc::Le, Enc::Be] {
        for double in [false, true] {
            let path = dir.path().join(format!("p{enc:?}{double}.ply"));
            write_ply(&path, enc, double, &xyz);
            assert_eq!(io::detect_format(&path).unwrap(), Format::Ply);
            let (info, b, _) = io::read_all(&path, &ReadOptions::default()).unwrap();
            assert_eq!(info.header_point_count, Some(xyz.len() as u64));
            assert_eq!(b.len(), xyz.len());
            for (p, q) in xyz.iter().zip(&b.positions) {
                for a in 0..3 {
                    let want = if double { p[a] } else { p[a] as f32 as f64 };
                    assert!((want - q[a]).abs() <= want.abs() * 1e-15, "{enc:?} double={double}: {p:?} vs {q:?}");
                }
            }
            assert_eq!(b.normals[1], [0.0, 0.0, 1.0]);
            assert_eq!(b.rgb[3], [3 * 257, 7 * 257, 9 * 257]);
        }
    }
}

#[test]
fn xyz_text_with_header_commas_and_comments() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("a.xyz");
    std::fs::write(&path, "X Y Z\n# comment\n1.5 2.5 3.5\n4,5,6,0.1,0.2,0.3\n\n-1e3\t2e-3 7\n").unwrap();
    let (_, b, _) = io::read_all(&path, &ReadOptions::default()).unwrap();
    assert_eq!(b.positions, vec![[1.5, 2.5, 3.5], [4.0, 5.0, 6.0], [-1000.0, 0.002, 7.0]]);
    // PTS: a count line first.
    let pts = dir.path().join("a.pts");
    std::fs::write(&pts, "2\n1 2 3 10 255 0 0\n4 5 6 10 0 255 0\n").unwrap();
    let (_, b, _) = io::read_all(&pts, &ReadOptions::default()).unwrap();
    assert_eq!(b.len(), 2);
}

#[test]
fn nonfinite_coordinates_are_dropped_and_counted() {
    let dir = tempfile::tempdir().unwrap();
    let mut xyz: Vec<[f64; 3]> = (0..100).map(|i| [i as f64, 1.0, 2.0]).collect();
    xyz[5][0] = f64::NAN;
    xyz[50][2] = f64::INFINITY;
    for enc in [Enc::Le, Enc::Ascii] {
        let path = dir.path().join(format!("n{enc:?}.ply"));
        write_ply(&path, enc, true, &xyz);
        let (_, b, st) = io::read_all(&path, &ReadOptions::default()).unwrap();
        assert_eq!(b.len(), 98, "{enc:?}");
        assert_eq!(st.dropped_nonfinite, 2);
        assert!(b.positions.iter().all(|p| p.iter().all(|c| c.is_finite())));
    }
    let t = dir.path().join("n.xyz");
    std::fs::write(&t, "1 2 3\nnan 2 3\n1 inf 3\n4 5 6\n").unwrap();
    let (_, b, st) = io::read_all(&t, &ReadOptions::default()).unwrap();
    assert_eq!((b.len(), st.dropped_nonfinite), (2, 2));
}

#[test]
fn mesh_writer_is_atomic_and_readable() {
    use ppsurf_stream::io::ply_writer::{PlyMeshWriter, PlyWriteOptions};
    let dir = tempfile::tempdir().unwrap();
    let target = dir.path().join("m.ply");
    std::fs::write(&target, b"previous good output").unwrap();
    {
        // Dropped without finish: the target is untouched and no temporary is left.
        let mut w = PlyMeshWriter::create(&target, PlyWriteOptions { double_coordinates: true, ..Default::default() }).unwrap();
        w.push_vertex([1.0, 2.0, 3.0], None).unwrap();
    }
    assert_eq!(std::fs::read(&target).unwrap(), b"previous good output");
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    let mut w = PlyMeshWriter::create(&target, PlyWriteOptions { double_coordinates: true, ..Default::default() }).unwrap();
    for p in [[500_000.125, 5_000_000.25, 1.0], [500_001.0, 5_000_000.0, 1.0], [500_000.0, 5_000_001.0, 1.0], [500_000.0, 5_000_000.0, 2.0]]
    {
        w.push_vertex(p, None).unwrap();
    }
    for f in [[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]] {
        w.push_face(f).unwrap();
    }
    w.finish().unwrap();
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    let m = ppsurf_stream::mesh::meshio::read_mesh(&target).unwrap();
    assert_eq!(m.positions[0], [500_000.125, 5_000_000.25, 1.0]);
    assert_eq!(m.triangles.len(), 4);
    // The same point file read as points too (vertex element).
    let (_, b, _) = io::read_all(&target, &ReadOptions::default()).unwrap();
    assert_eq!(b.len(), 4);
}
