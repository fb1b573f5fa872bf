//! Weights files: a small JSON header (format version, profile, sizes, parameter count) and the
//! burn record (Burnpack) compressed with zstd, written atomically. A file whose tensors do not
//! match the network fails with a message naming the first mismatched tensor and both shapes.

use std::io::Write;
use std::path::Path;

use burn::module::Module;
use burn::tensor::{Bytes, Device};
use serde::{Deserialize, Serialize};

use super::net::{NetConfig, PpsurfNet, trainable};
use crate::error::ModelError;

const MAGIC: &[u8; 8] = b"PPSWGT\0\x01";
/// Current format version.
pub const FORMAT_VERSION: u32 = 1;

/// What a weights file says about itself.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WeightsHeader {
    /// File format version.
    pub format_version: u32,
    /// Profile name (`paper`, `cpu`, or custom).
    pub profile: String,
    /// Network sizes.
    pub net: NetConfig,
    /// Trainable parameters.
    pub parameters: usize,
    /// Free text (training recipe, steps).
    pub note: String,
}

fn rd(path: &Path, what: impl Into<String>) -> ModelError {
    ModelError::Read { path: path.to_path_buf(), what: what.into() }
}

/// A failed read: a missing file is its own error (exit 66, DESIGN.md §6).
fn read_bytes(path: &Path) -> Result<Vec<u8>, ModelError> {
    std::fs::read(path).map_err(|e| {
        if e.kind() == std::io::ErrorKind::NotFound { ModelError::NotFound { path: path.to_path_buf() } } else { rd(path, e.to_string()) }
    })
}

/// Shapes of every float tensor by module path (for mismatch messages).
fn shapes<M: Module>(m: &M) -> Vec<(String, Vec<usize>)> {
    struct V {
        path: Vec<String>,
        out: Vec<(String, Vec<usize>)>,
    }
    impl burn::module::ModuleVisitor for V {
        fn enter_module(&mut self, name: &str, _c: &str) {
            self.path.push(name.to_string());
        }
        fn exit_module(&mut self, _n: &str, _c: &str) {
            self.path.pop();
        }
        fn visit_float<const D: usize>(&mut self, p: &burn::module::Param<burn::tensor::Tensor<D>>) {
            self.out.push((self.path.join("."), p.lazy_shape().dims::<D>().to_vec()));
        }
    }
    let mut v = V { path: Vec::new(), out: Vec::new() };
    m.visit(&mut v);
    v.out
}

/// Saves `model` with `header` (atomic: temporary file, fsync, rename).
pub fn save(path: &Path, model: &PpsurfNet, mut header: WeightsHeader) -> Result<(), ModelError> {
    header.format_version = FORMAT_VERSION;
    header.parameters = trainable(model);
    let shapes_json = serde_json::to_string(&shapes(model)).map_err(|e| ModelError::Other(e.to_string()))?;
    let head = serde_json::to_vec(&(header, shapes_json)).map_err(|e| ModelError::Other(e.to_string()))?;
    let record = model.clone().into_record().into_bytes().map_err(|e| ModelError::Other(format!("cannot serialise weights: {e}")))?;
    let packed = zstd::encode_all(&record[..], 19).map_err(|e| ModelError::Other(format!("zstd: {e}")))?;
    let tmp = path.with_extension("tmp-weights");
    let write = || -> std::io::Result<()> {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(MAGIC)?;
        f.write_all(&(head.len() as u32).to_le_bytes())?;
        f.write_all(&head)?;
        f.write_all(&packed)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    };
    write().map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        ModelError::Other(format!("cannot write weights {}: {e}", path.display()))
    })
}

/// The parameter-wise mean of weights files of one network (checkpoints of one run: averaging
/// them smooths the step-to-step noise of a small-batch fine-tune), buffers (batch-norm
/// statistics) included. The header is the first file's, its note extended. Errors name the
/// file whose sizes differ from the first's.
pub fn average(paths: &[&Path], device: &Device) -> Result<(PpsurfNet, WeightsHeader), ModelError> {
    use burn::module::{ModuleMapper, ModuleVisitor, Param};
    use burn::tensor::{Tensor, TensorData};
    struct Sum {
        sums: Vec<Vec<f64>>,
        i: usize,
    }
    impl ModuleVisitor for Sum {
        fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
            let v: Vec<f32> = p.val().into_data().convert::<f32>().try_to_vec::<f32>().unwrap_or_default();
            if self.sums.len() <= self.i {
                self.sums.push(vec![0.0; v.len()]);
            }
            for (s, x) in self.sums[self.i].iter_mut().zip(&v) {
                *s += f64::from(*x);
            }
            self.i += 1;
        }
    }
    struct Put {
        sums: Vec<Vec<f64>>,
        n: f64,
        i: usize,
    }
    impl ModuleMapper for Put {
        fn map_float<const D: usize>(&mut self, p: Param<Tensor<D>>) -> Param<Tensor<D>> {
            let mean: Vec<f32> = self.sums[self.i].iter().map(|s| (s / self.n) as f32).collect();
            self.i += 1;
            p.map(|t| Tensor::from_data(TensorData::new(mean, t.shape()), &t.device()))
        }
    }
    let Some((first, rest)) = paths.split_first() else {
        return Err(ModelError::Other("no weights files to average".into()));
    };
    let (model, mut header) = load(first, None, device)?;
    let mut sum = Sum { sums: Vec::new(), i: 0 };
    model.visit(&mut sum);
    for p in rest {
        let (m, h) = load(p, Some(&header.net), device)?;
        if h.net != header.net {
            return Err(ModelError::Mismatch { path: p.to_path_buf(), what: format!("network sizes differ from {}'s", first.display()) });
        }
        sum.i = 0;
        m.visit(&mut sum);
    }
    let mut put = Put { sums: sum.sums, n: paths.len() as f64, i: 0 };
    let model = model.map(&mut put);
    let names: Vec<String> = paths.iter().map(|p| p.file_name().map_or_else(String::new, |n| n.to_string_lossy().into_owned())).collect();
    header.note = format!("mean of {} weights files ({}); the first's note: {}", paths.len(), names.join(", "), header.note);
    Ok((model, header))
}

/// Tensor names and shapes, in module order.
pub type ShapeTable = Vec<(String, Vec<usize>)>;

/// Reads only the header: what the file says, its shape table, and where the record starts.
pub fn read_header(path: &Path) -> Result<(WeightsHeader, ShapeTable, usize), ModelError> {
    parse_header(&read_bytes(path)?, path)
}

/// [`read_header`] of a file's bytes already read (`path` for the messages).
fn parse_header(bytes: &[u8], path: &Path) -> Result<(WeightsHeader, ShapeTable, usize), ModelError> {
    if bytes.len() < 12 || &bytes[..8] != MAGIC {
        return Err(rd(path, "not a ppsurf-stream weights file (bad magic)"));
    }
    let n = u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize;
    let head = bytes.get(12..12 + n).ok_or_else(|| rd(path, "truncated header"))?;
    let (h, shapes_json): (WeightsHeader, String) = serde_json::from_slice(head).map_err(|e| rd(path, format!("bad header: {e}")))?;
    if h.format_version != FORMAT_VERSION {
        return Err(rd(path, format!("format version {} (this build reads {FORMAT_VERSION})", h.format_version)));
    }
    let shapes: Vec<(String, Vec<usize>)> = serde_json::from_str(&shapes_json).map_err(|e| rd(path, format!("bad shape table: {e}")))?;
    Ok((h, shapes, 12 + n))
}

/// Loads into a network built from `cfg` (the file's own sizes when `None`).
pub fn load(path: &Path, cfg: Option<&NetConfig>, device: &Device) -> Result<(PpsurfNet, WeightsHeader), ModelError> {
    // One read serves the header and the record.
    let bytes = read_bytes(path)?;
    let (header, file_shapes, offset) = parse_header(&bytes, path)?;
    let cfg = cfg.cloned().unwrap_or_else(|| header.net.clone());
    let model = PpsurfNet::new(&cfg, device);
    let want = shapes(&model);
    for (i, (name, shape)) in want.iter().enumerate() {
        match file_shapes.get(i) {
            Some((fname, fshape)) if fname == name && fshape == shape => {}
            Some((fname, fshape)) => {
                return Err(ModelError::Mismatch {
                    path: path.to_path_buf(),
                    what: format!("tensor {fname} has shape {fshape:?} in the file, the model expects {name} with shape {shape:?}"),
                });
            }
            None => {
                return Err(ModelError::Mismatch {
                    path: path.to_path_buf(),
                    what: format!("tensor {name} (shape {shape:?}) is missing from the file"),
                });
            }
        }
    }
    if file_shapes.len() > want.len() {
        let (n, s) = &file_shapes[want.len()];
        return Err(ModelError::Mismatch { path: path.to_path_buf(), what: format!("the file has an extra tensor {n} with shape {s:?}") });
    }
    let raw = zstd::decode_all(&bytes[offset..]).map_err(|e| rd(path, format!("zstd: {e}")))?;
    let record = burn::store::ModuleRecord::from_bytes(Bytes::from_bytes_vec(raw)).map_err(|e| rd(path, e.to_string()))?;
    let model = model.try_load_record(record).map_err(|e| ModelError::Mismatch { path: path.to_path_buf(), what: e.to_string() })?;
    Ok((model, header))
}
