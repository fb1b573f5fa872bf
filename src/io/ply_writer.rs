//! Streaming binary PLY mesh writer with atomic replacement of the target.
//!
//! Vertices stream into a temporary file next to the target, under a header whose counts have a
//! fixed width (zero-padded), and faces stream into a second temporary file. `finish` appends the
//! faces, rewrites the header with the real counts, fsyncs and renames over the target, so a
//! failed or interrupted write never leaves a partial file at the target path or clobbers a good
//! earlier output. The bytes depend only on what was pushed (no paths, no timestamps).

use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use crate::error::WriteError;

/// Options of the written file.
#[derive(Debug, Clone, Default)]
pub struct PlyWriteOptions {
    /// Write `double` vertex coordinates (world coordinates survive exactly). Otherwise `float`
    /// relative to `offset`.
    pub double_coordinates: bool,
    /// Subtracted from every vertex before writing `float`s (recorded as a comment).
    pub offset: [f64; 3],
    /// Write `red green blue` (uchar) per vertex.
    pub colors: bool,
    /// Extra comment lines.
    pub comments: Vec<String>,
}

/// A streaming PLY writer. Dropping it without `finish` removes its temporary files.
pub struct PlyMeshWriter {
    target: PathBuf,
    tmp_main: PathBuf,
    tmp_faces: PathBuf,
    main: Option<BufWriter<File>>,
    faces: Option<BufWriter<File>>,
    header_len: usize,
    num_vertices: u64,
    num_faces: u64,
    opts: PlyWriteOptions,
    /// Set once the target is in place; until then dropping removes the temporaries (also on
    /// an error inside `finish`, e.g. a full disk).
    done: bool,
}

fn tmp_name(target: &Path, tag: &str) -> PathBuf {
    let name = target.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "out".into());
    target.with_file_name(format!(".{name}.{tag}.{}.tmp", std::process::id()))
}

const COUNT_WIDTH: usize = 10;

impl PlyMeshWriter {
    /// Creates the temporary files next to `target`.
    pub fn create(target: &Path, opts: PlyWriteOptions) -> Result<PlyMeshWriter, WriteError> {
        let tmp_main = tmp_name(target, "ply");
        let tmp_faces = tmp_name(target, "faces");
        let create = |p: &Path| {
            OpenOptions::new()
                .read(true)
                .write(true)
                .create(true)
                .truncate(true)
                .open(p)
                .map_err(|source| WriteError::Create { path: target.to_path_buf(), source })
        };
        let main = create(&tmp_main)?;
        let faces = match create(&tmp_faces) {
            Ok(f) => f,
            Err(e) => {
                let _ = std::fs::remove_file(&tmp_main);
                return Err(e);
            }
        };
        let mut w = PlyMeshWriter {
            target: target.to_path_buf(),
            tmp_main,
            tmp_faces,
            main: Some(BufWriter::with_capacity(1 << 20, main)),
            faces: Some(BufWriter::with_capacity(1 << 20, faces)),
            header_len: 0,
            num_vertices: 0,
            num_faces: 0,
            opts,
            done: false,
        };
        let header = w.header();
        w.header_len = header.len();
        w.io(|m, _| m.write_all(header.as_bytes()))?;
        Ok(w)
    }

    fn header(&self) -> String {
        let mut h = String::from("ply\nformat binary_little_endian 1.0\ncomment ppsurf-stream\n");
        for c in &self.opts.comments {
            h.push_str(&format!("comment {}\n", c.replace('\n', " ")));
        }
        let ty = if self.opts.double_coordinates { "double" } else { "float" };
        if !self.opts.double_coordinates {
            let o = self.opts.offset;
            h.push_str(&format!("comment offset {:.17e} {:.17e} {:.17e}\n", o[0], o[1], o[2]));
        }
        h.push_str(&format!("element vertex {:0w$}\n", self.num_vertices, w = COUNT_WIDTH));
        h.push_str(&format!("property {ty} x\nproperty {ty} y\nproperty {ty} z\n"));
        if self.opts.colors {
            h.push_str("property uchar red\nproperty uchar green\nproperty uchar blue\n");
        }
        h.push_str(&format!("element face {:0w$}\n", self.num_faces, w = COUNT_WIDTH));
        h.push_str("property list uchar uint vertex_indices\nend_header\n");
        h
    }

    fn io(&mut self, f: impl FnOnce(&mut BufWriter<File>, &mut BufWriter<File>) -> std::io::Result<()>) -> Result<(), WriteError> {
        let (Some(m), Some(fc)) = (self.main.as_mut(), self.faces.as_mut()) else {
            return Err(WriteError::Io { path: self.target.clone(), source: std::io::Error::other("writer already finished") });
        };
        f(m, fc).map_err(|source| WriteError::Io { path: self.target.clone(), source })
    }

    /// Appends a vertex; returns its index.
    pub fn push_vertex(&mut self, p: [f64; 3], rgb: Option<[u8; 3]>) -> Result<u32, WriteError> {
        if self.num_vertices >= u64::from(u32::MAX) {
            return Err(WriteError::TooLarge { path: self.target.clone(), count: self.num_vertices + 1 });
        }
        let double = self.opts.double_coordinates;
        let off = self.opts.offset;
        let colors = self.opts.colors;
        self.io(|m, _| {
            if double {
                for c in p {
                    m.write_all(&c.to_le_bytes())?;
                }
            } else {
                for (c, o) in p.iter().zip(off) {
                    m.write_all(&((c - o) as f32).to_le_bytes())?;
                }
            }
            if colors {
                m.write_all(&rgb.unwrap_or([200, 200, 200]))?;
            }
            Ok(())
        })?;
        self.num_vertices += 1;
        Ok((self.num_vertices - 1) as u32)
    }

    /// Appends a triangle.
    pub fn push_face(&mut self, f: [u32; 3]) -> Result<(), WriteError> {
        self.io(|_, fc| {
            let mut b = [0u8; 13];
            b[0] = 3;
            for (k, i) in f.iter().enumerate() {
                b[1 + 4 * k..5 + 4 * k].copy_from_slice(&i.to_le_bytes());
            }
            fc.write_all(&b)
        })?;
        self.num_faces += 1;
        Ok(())
    }

    /// Joins vertices and faces under the final header, fsyncs and atomically renames.
    pub fn finish(mut self) -> Result<(), WriteError> {
        let header = self.header();
        debug_assert_eq!(header.len(), self.header_len);
        let target = self.target.clone();
        let io = |source| WriteError::Io { path: target.clone(), source };
        let mut faces = self.faces.take().expect("faces writer present until finish").into_inner().map_err(|e| io(e.into_error()))?;
        let mut main = self.main.take().expect("main writer present until finish").into_inner().map_err(|e| io(e.into_error()))?;
        faces.seek(SeekFrom::Start(0)).map_err(io)?;
        std::io::copy(&mut faces, &mut main).map_err(io)?;
        main.seek(SeekFrom::Start(0)).map_err(io)?;
        main.write_all(header.as_bytes()).map_err(io)?;
        main.sync_all().map_err(io)?;
        drop(main);
        drop(faces);
        let _ = std::fs::remove_file(&self.tmp_faces);
        std::fs::rename(&self.tmp_main, &self.target).map_err(io)?;
        self.done = true;
        if let Some(dir) = self.target.parent() {
            let dir = if dir.as_os_str().is_empty() { Path::new(".") } else { dir };
            if let Ok(d) = File::open(dir) {
                let _ = d.sync_all();
            }
        }
        Ok(())
    }

    /// Vertices written so far.
    pub fn num_vertices(&self) -> u64 {
        self.num_vertices
    }
}

impl Drop for PlyMeshWriter {
    fn drop(&mut self) {
        if !self.done {
            self.main = None;
            self.faces = None;
            let _ = std::fs::remove_file(&self.tmp_main);
            let _ = std::fs::remove_file(&self.tmp_faces);
        }
    }
}
