//! Inference for one prepared point set (an object or a tile): test-time-augmented latents,
//! then batched occupancy of query points (values `logit_out − logit_in`, ≥ 0 outside).
//!
//! Exact savings (DESIGN.md §4): the decoder's first layer is linear in `cat(z_j, x − p_j)`, so
//! `W_z·z_j + b` is stored per point once; the averaged attention weights sum to one, so
//! `fc_value` is applied once per query to the weighted sum (inside `Decoder::forward_from_first`).

use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::tensor::{Device, Int, Tensor, TensorData};

use super::batch::{Knn, QueryPrep, decoder_neighbours, patches, prepare_encoder, query_inputs};
use super::fused::{Dense, FusedNet};
use super::fused_encoder::FusedEncoder;
use super::knn::Rng;
use super::net::{NetConfig, PpsurfNet};

/// A rotation ensemble of one point set (`recon`, `model.rotations`): the field is the mean of
/// the fields of `R` engines, each encoding the cloud in its own rotation (the first the
/// identity, the others uniform random rotations from the seed), each query rotated into each
/// member's frame. Training rotates every sample at random, so every frame is one the network
/// was trained in; the members' errors differ, and their mean is smoother where one frame is
/// rough: fewer holes in thin walls (BENCHMARKS.md, session 42). Costs `R` times the decoder
/// work.
pub struct Ensemble {
    members: Vec<(Mat3, Engine)>,
    buf: Vec<[f32; 3]>,
    tmp: Vec<f32>,
}

pub use crate::synth::shapes::Mat3;

impl Ensemble {
    /// `rotations` engines (at least one) over `points`; each member encodes every point in at
    /// least `ceil(rounds / rotations)` random subsamples, so the encoder work stays that of
    /// one engine with `rounds` rounds. Member `r` takes the seed `seed + r`.
    pub fn new(model: &PpsurfNet, cfg: &NetConfig, points: &[[f32; 3]], rotations: usize, rounds: usize, seed: u64) -> Ensemble {
        let rotations = rotations.max(1);
        let per = rounds.max(1).div_ceil(rotations);
        let mut rng = Rng(super::knn::mix_seed(seed, 0x0e75_e3b1));
        let members = (0..rotations)
            .map(|r| {
                let rot = if r == 0 { crate::synth::shapes::ident() } else { crate::synth::shapes::random_rotation(&mut rng) };
                let pts = points.iter().map(|&p| rotate(&rot, p)).collect();
                (rot, Engine::new(model, cfg, pts, per, seed.wrapping_add(r as u64)))
            })
            .collect();
        Ensemble { members, buf: Vec::new(), tmp: Vec::new() }
    }

    /// The members' rotations (model frame → member frame), the identity first.
    pub fn rotations(&self) -> Vec<Mat3> {
        self.members.iter().map(|m| m.0).collect()
    }

    /// Mean of the members' [`Engine::occupancy`] at `queries` (model frame), written to `out`
    /// after clearing it. The first member's frame is the model's, so its queries go in as they
    /// are and one member is exactly [`Engine::occupancy`].
    pub fn occupancy(&mut self, queries: &[[f32; 3]], out: &mut Vec<f32>, batch: usize) {
        let w = 1.0 / self.members.len() as f32;
        let (first, rest) = self.members.split_first_mut().expect("an ensemble has a member");
        first.1.occupancy(queries, out, batch);
        if rest.is_empty() {
            return;
        }
        for o in out.iter_mut() {
            *o *= w;
        }
        for (rot, engine) in rest {
            self.buf.clear();
            self.buf.extend(queries.iter().map(|&q| rotate(rot, q)));
            engine.occupancy(&self.buf, &mut self.tmp, batch);
            for (o, v) in out.iter_mut().zip(&self.tmp) {
                *o += w * v;
            }
        }
    }

    /// Queries evaluated so far, over all members.
    pub fn evaluations(&self) -> u64 {
        self.members.iter().map(|m| m.1.evaluations).sum()
    }
}

/// `rot · p` in f64, rounded once to f32.
fn rotate(rot: &Mat3, p: [f32; 3]) -> [f32; 3] {
    crate::synth::shapes::mul(rot, p.map(f64::from)).map(|c| c as f32)
}

/// How the points are split into encoder passes.
#[derive(Clone, Copy)]
enum Passes<'a> {
    /// Random subsamples of `cfg.subsample` points.
    Random,
    /// Per round, `classes` passes by a salted hash of each point's key.
    Keyed { keys: &'a [u64], classes: usize },
}

/// Inference state of one point set in the model frame.
pub struct Engine {
    model: PpsurfNet,
    cfg: NetConfig,
    points: Vec<[f32; 3]>,
    tree: Knn,
    /// `W_z·z_j + b` per point, `[N × L]` row-major.
    projected: Vec<f32>,
    fused: FusedNet,
    device: Device,
    /// Queries evaluated so far.
    pub evaluations: u64,
}

impl Engine {
    /// Encodes `points` with test-time augmentation: every point is in ≥ `rounds` random
    /// subsamples of `cfg.subsample` points; latents are averaged per point. This is the
    /// regime of training (one object, a fixed-size subsample): `recon` uses it.
    pub fn new(model: &PpsurfNet, cfg: &NetConfig, points: Vec<[f32; 3]>, rounds: usize, seed: u64) -> Engine {
        Engine::encode(model, cfg, points, Passes::Random, rounds, seed)
    }

    /// Encodes a region of a scan of any size: each round splits the points into `classes`
    /// passes by a hash of their stable `keys` (world positions) salted per round, and every
    /// point is encoded once per round. A pass is a fixed fraction of the points, so the
    /// density the encoder sees does not fall as a region fills up (the fixed-size subsamples of
    /// [`Engine::new`] thin a region of 100k points to 4 %).
    pub fn new_keyed(
        model: &PpsurfNet,
        cfg: &NetConfig,
        points: Vec<[f32; 3]>,
        keys: &[u64],
        classes: usize,
        rounds: usize,
        seed: u64,
    ) -> Engine {
        Engine::encode(model, cfg, points, Passes::Keyed { keys, classes: classes.max(1) }, rounds, seed)
    }

    /// The `W_z·z + b` rows of the points `keep` (indices into `points`) encoded with all of
    /// `points` in keyed passes (as [`Engine::new_keyed`]), in `keep`'s order, without the
    /// engine's k-d tree and query kernels: what an encoder block stores of its core.
    /// `row_bytes` bounds the encoder's convolution buffers (0: unbounded); the rows do not
    /// depend on it.
    #[allow(clippy::too_many_arguments)]
    pub fn keyed_rows(
        model: &PpsurfNet,
        cfg: &NetConfig,
        points: &[[f32; 3]],
        keep: &[usize],
        keys: &[u64],
        classes: usize,
        rounds: usize,
        seed: u64,
        row_bytes: usize,
    ) -> Vec<f32> {
        encode_rows(&model.valid(), cfg, points, Some(keep), Passes::Keyed { keys, classes: classes.max(1) }, rounds, seed, row_bytes)
    }

    /// [`Engine::keyed_rows`] handed to `out` in order, a slab of whole rows at a time. When
    /// the kept rows' sums would exceed `row_bytes` (and `spill_dir` is given, `keep` is
    /// ascending and `row_bytes` > 0), each round's latents go to a file in `spill_dir`
    /// instead of one `keep × L` sum in memory, and the rounds are summed slab by slab at the
    /// end; the rows are the same bits either way. An error of `out` stops the encode and is
    /// returned.
    #[allow(clippy::too_many_arguments)]
    pub fn keyed_rows_each(
        model: &PpsurfNet,
        cfg: &NetConfig,
        points: &[[f32; 3]],
        keep: &[usize],
        keys: &[u64],
        classes: usize,
        rounds: usize,
        seed: u64,
        row_bytes: usize,
        spill_dir: Option<&Path>,
        out: &mut dyn FnMut(&[f32]) -> std::io::Result<()>,
    ) -> std::io::Result<()> {
        let passes = Passes::Keyed { keys, classes: classes.max(1) };
        encode_rows_into(&model.valid(), cfg, points, Some(keep), passes, rounds, seed, row_bytes, spill_dir, &mut |v| out(&v))
    }

    fn encode(model: &PpsurfNet, cfg: &NetConfig, points: Vec<[f32; 3]>, passes: Passes<'_>, rounds: usize, seed: u64) -> Engine {
        let device = Device::flex();
        let model = model.valid().to_device(&device);
        let projected = encode_rows(&model, cfg, &points, None, passes, rounds, seed, 0);
        let tree = Knn::new(&points);
        let fused = FusedNet::new(&model, cfg);
        Engine { model, cfg: cfg.clone(), points, tree, projected, fused, device, evaluations: 0 }
    }

    /// An engine from stored `W_z·z + b` rows (see [`Engine::projected_rows`]): no encoding.
    /// `None` when the rows do not fit the points and the network.
    pub fn from_projected(model: &PpsurfNet, cfg: &NetConfig, points: Vec<[f32; 3]>, rows: Vec<f32>) -> Option<Engine> {
        let (n, l) = (points.len(), cfg.latent);
        if rows.len() != n * l {
            return None;
        }
        let device = Device::flex();
        let model = model.valid().to_device(&device);
        let tree = Knn::new(&points);
        let fused = FusedNet::new(&model, cfg);
        Some(Engine { model, cfg: cfg.clone(), points, tree, projected: rows, fused, device, evaluations: 0 })
    }

    /// The stored `W_z·z + b` rows, `[N × L]` row-major: what a tile keeps so that reloading
    /// it (stitch repairs) skips the encoder.
    pub fn projected_rows(&self) -> Vec<f32> {
        self.projected.clone()
    }

    /// Field values at `queries` (model frame): `logit_out − logit_in`, written to `out` after
    /// clearing it. Memory is bounded by `batch` queries at a time. Runs the fused CPU kernels
    /// ([`FusedNet`]); [`Engine::occupancy_reference`] is the same network through burn.
    pub fn occupancy(&mut self, queries: &[[f32; 3]], out: &mut Vec<f32>, batch: usize) {
        out.clear();
        out.resize(queries.len(), 0.0);
        let (kd, kp) = (self.cfg.k_decoder, self.cfg.k_patch);
        let (mut all, mut q) = (Vec::new(), QueryPrep::default());
        for (chunk, o) in queries.chunks(batch.max(1)).zip(out.chunks_mut(batch.max(1))) {
            query_inputs(&self.tree, &self.points, chunk, (kd, kp), &mut all, &mut q);
            self.fused.evaluate(&self.projected, &q.dec_idx, &q.dec_off, &q.patches, o);
            self.evaluations += chunk.len() as u64;
        }
    }

    /// The fused query-path kernels (kernel choice, FLOP count).
    pub fn fused_mut(&mut self) -> &mut FusedNet {
        &mut self.fused
    }

    /// [`Engine::occupancy`] through burn's modules, op by op (the reference the fused kernels
    /// are tested against).
    pub fn occupancy_reference(&mut self, queries: &[[f32; 3]], out: &mut Vec<f32>, batch: usize) {
        out.clear();
        let projected = Tensor::<2>::from_data(TensorData::new(self.projected.clone(), [self.points.len(), self.cfg.latent]), &self.device);
        let (kd, kp, l) = (self.cfg.k_decoder, self.cfg.k_patch, self.cfg.latent);
        let w_off = self.model.decoder.fc1.weight.val().slice([l..l + 3, 0..l]); // [3, L]
        let mut idx = Vec::new();
        let mut off = Vec::new();
        let mut pat = Vec::new();
        for chunk in queries.chunks(batch.max(1)) {
            let q = chunk.len();
            decoder_neighbours(&self.tree, &self.points, chunk, kd, &mut idx, &mut off);
            patches(&self.tree, &self.points, chunk, kp, &mut pat);
            let idx_t =
                Tensor::<1, Int>::from_data(TensorData::new(idx.iter().map(|&i| i as i64).collect::<Vec<_>>(), [q * kd]), &self.device);
            let off_t = Tensor::<2>::from_data(
                TensorData::new(off.iter().flat_map(|p| p.iter().copied()).collect::<Vec<_>>(), [q * kd, 3]),
                &self.device,
            );
            let first = (projected.clone().select(0, idx_t) + off_t.matmul(w_off.clone())).reshape([q, kd, l]);
            let global = self.model.decoder.forward_from_first(first);
            let pat_t = Tensor::<3>::from_data(
                TensorData::new(pat.iter().flat_map(|p| p.iter().copied()).collect::<Vec<_>>(), [q, kp, 3]),
                &self.device,
            );
            let local = self.model.local.forward(pat_t);
            let logits = self.model.merge(global, local);
            let v: Vec<f32> = logits.into_data().try_to_vec::<f32>().unwrap_or_default();
            out.extend(v.chunks(2).map(|c| c[0] - c[1]));
            self.evaluations += q as u64;
        }
    }

    /// Number of points.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Whether empty.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }
}

/// Latents of `points` averaged over `rounds` of encoder passes, then projected in place to
/// `W_z·z + b` (`[rows × L]` row-major), for the points `keep` (all when `None`). Only the kept
/// rows are accumulated, and the projection runs 64 rows at a time into their own buffer: a
/// block of a few 100k points with its halo holds one `core × L` buffer, not the three
/// `all × L` ones that a tensor matmul and its copies took (BENCHMARKS.md, heaptrack).
#[allow(clippy::too_many_arguments)]
fn encode_rows(
    model: &PpsurfNet,
    cfg: &NetConfig,
    points: &[[f32; 3]],
    keep: Option<&[usize]>,
    passes: Passes<'_>,
    rounds: usize,
    seed: u64,
    row_bytes: usize,
) -> Vec<f32> {
    // The in-memory sums arrive whole and become the result without a copy.
    let mut rows = Vec::new();
    let mut out = |v: Vec<f32>| {
        if rows.is_empty() {
            rows = v;
        } else {
            rows.extend_from_slice(&v);
        }
        Ok(())
    };
    // Without a spill directory nothing touches a file and `out` cannot fail.
    encode_rows_into(model, cfg, points, keep, passes, rounds, seed, row_bytes, None, &mut out).expect("in-memory encode");
    rows
}

/// Rows of kept points per slab of the spilled sums: whole 64-row chunks (the projection's
/// chunks, so the rows are the same bits as in memory), 4 MiB at 64 latents.
const SUM_SLAB: usize = 64 * 256;

/// [`encode_rows`] handed to `out` in order (the in-memory sums in one piece, spilled ones a
/// slab at a time); spills the kept rows' per-round latents to `spill_dir` when their sums
/// would exceed `row_bytes` (see [`Engine::keyed_rows_each`]).
#[allow(clippy::too_many_arguments)]
fn encode_rows_into(
    model: &PpsurfNet,
    cfg: &NetConfig,
    points: &[[f32; 3]],
    keep: Option<&[usize]>,
    passes: Passes<'_>,
    rounds: usize,
    seed: u64,
    row_bytes: usize,
    spill_dir: Option<&Path>,
    out: &mut dyn FnMut(Vec<f32>) -> std::io::Result<()>,
) -> std::io::Result<()> {
    use rayon::prelude::*;
    let n = points.len();
    let l = cfg.latent;
    // Row of each point in the output (u32::MAX: encoded as context only).
    let slot: Vec<u32> = match keep {
        None => (0..n as u32).collect(),
        Some(k) => {
            let mut s = vec![u32::MAX; n];
            for (r, &i) in k.iter().enumerate() {
                s[i] = r as u32;
            }
            s
        }
    };
    let rows_out = keep.map_or(n, <[usize]>::len);
    // The sums of a block's core (288k points: 74 MB at 64 latents, heaptrack) were the tile
    // stage's largest buffer on the 50M block; keyed passes deliver each round's rows in
    // ascending point order per class, so a round's rows can go to a file and be read back
    // in `keep`'s order with one sequential reader per class.
    let spill = match (spill_dir, keep, passes) {
        (Some(dir), Some(k), Passes::Keyed { classes, .. })
            if row_bytes > 0 && rows_out * l * 4 > row_bytes && k.windows(2).all(|w| w[0] < w[1]) =>
        {
            Some(RoundFiles::new(dir, classes))
        }
        _ => None,
    };
    let mut sums = match spill {
        Some(files) => Sums::Spill(files),
        None => Sums::Memory(super::fused::zeros(rows_out * l)),
    };
    // Passes per point (every point: the random passes draw from the least-encoded ones).
    let mut count = vec![0u32; n];
    let mut rng = Rng(seed);
    // The fused CPU encoder (tests/fused.rs compares it with burn's).
    let encoder = FusedEncoder::new(model, cfg);
    let mut ws = super::fused_encoder::Workspace::with_budget(row_bytes);
    let mut run = |pool: &[u32], rng: &mut Rng, count: &mut [u32], sums: &mut Sums| {
        // Encoder levels keep the subsample's order at level 0, so row k is pool[k].
        let sub: Vec<[f32; 3]> = pool.iter().map(|&i| points[i as usize]).collect();
        let prep = prepare_encoder(sub, cfg, rng);
        // A point drawn twice as padding counts once per pass: its first row.
        let mut seen = rustc_hash::FxHashSet::default();
        let first: Vec<bool> = pool.iter().map(|&i| seen.insert(i)).collect();
        drop(seen);
        for (&i, &f) in pool.iter().zip(&first) {
            if f {
                count[i as usize] += 1;
            }
        }
        // The latents arrive slab by slab and go straight into the sums.
        encoder.forward_each(&prep, &mut ws, |k0, v| {
            for (dk, vk) in v.chunks_exact(l).enumerate() {
                let k = k0 + dk;
                let r = slot[pool[k] as usize];
                if !first[k] || r == u32::MAX {
                    continue;
                }
                sums.add(r as usize, vk);
            }
        });
    };
    for r in 0..rounds.max(1) as u32 {
        match passes {
            Passes::Random => loop {
                let mut pool: Vec<u32> = (0..n as u32).filter(|&i| count[i as usize] == r).collect();
                if pool.is_empty() {
                    break;
                }
                rng.shuffle(&mut pool);
                pool.truncate(cfg.subsample);
                while pool.len() < cfg.subsample {
                    pool.push(rng.below(n) as u32);
                }
                run(&pool, &mut rng, &mut count, &mut sums);
            },
            Passes::Keyed { keys, classes } => {
                let salt = super::knn::mix_seed(seed, u64::from(r));
                let mut by_class: Vec<Vec<u32>> = vec![Vec::new(); classes];
                for (i, &k) in keys.iter().enumerate().take(n) {
                    by_class[key_class(salt, k, classes)].push(i as u32);
                }
                sums.begin_round()?;
                for (c, mut pool) in by_class.into_iter().enumerate() {
                    sums.begin_pass(c);
                    if pool.is_empty() {
                        continue;
                    }
                    // Small passes are padded with repeats, as training pads small clouds.
                    let (m, min) = (pool.len(), cfg.subsample / 2);
                    let mut pad = Rng(super::knn::mix_seed(salt, m as u64));
                    while pool.len() < min {
                        pool.push(pool[pad.below(m)]);
                    }
                    run(&pool, &mut rng, &mut count, &mut sums);
                }
                sums.end_round()?;
            }
        }
    }
    drop(ws);
    let fc1 = &model.decoder.fc1;
    let w: Vec<f32> = fc1.weight.val().slice([0..l, 0..l]).into_data().convert::<f32>().try_to_vec::<f32>().unwrap_or_default(); // [L, L] of [L + 3, L]
    let b =
        fc1.bias.as_ref().map_or_else(|| vec![0.0; l], |b| b.val().into_data().convert::<f32>().try_to_vec::<f32>().unwrap_or_default());
    let wz = Dense::new(l, l, w, b);
    let kept_count: Vec<u32> = match keep {
        None => count,
        Some(k) => k.iter().map(|&i| count[i]).collect(),
    };
    // Mean over the passes, then `W_z·z + b`, 64 rows at a time.
    let project = |sum: &mut [f32], counts: &[u32]| {
        sum.par_chunks_mut(64 * l).zip(counts.par_chunks(64)).for_each_init(Vec::new, |z, (rows, counts)| {
            z.clear();
            z.extend_from_slice(rows);
            for (zi, &c) in z.chunks_exact_mut(l).zip(counts) {
                let c = c.max(1) as f32;
                for v in zi {
                    *v /= c;
                }
            }
            wz.forward_rows(z, counts.len(), rows);
        });
    };
    match sums {
        Sums::Memory(mut sum) => {
            project(&mut sum, &kept_count);
            out(sum)
        }
        Sums::Spill(files) => {
            let (Some(keep), Passes::Keyed { keys, classes }) = (keep, passes) else { unreachable!("spilled sums are keyed") };
            let mut readers = files.readers(l)?;
            // `files` (the temporary files) lives until the last slab is out.
            let mut slab = Vec::new();
            for s0 in (0..rows_out).step_by(SUM_SLAB) {
                let s1 = (s0 + SUM_SLAB).min(rows_out);
                slab.clear();
                slab.resize((s1 - s0) * l, 0.0);
                // Round by round, as the in-memory sums add them.
                for (r, round) in readers.iter_mut().enumerate() {
                    let salt = super::knn::mix_seed(seed, r as u64);
                    for (row, &i) in slab.chunks_exact_mut(l).zip(&keep[s0..s1]) {
                        round[key_class(salt, keys[i], classes)].add_next(row)?;
                    }
                }
                project(&mut slab, &kept_count[s0..s1]);
                out(std::mem::take(&mut slab))?;
            }
            Ok(())
        }
    }
}

/// The keyed pass of a point in a round (`salt` of the round).
fn key_class(salt: u64, key: u64, classes: usize) -> usize {
    (super::knn::mix_seed(salt, key) % classes as u64) as usize
}

/// Where the kept rows' latents are summed over an encode's passes.
enum Sums {
    /// `[kept × L]` sums.
    Memory(Vec<f32>),
    /// One file of rows per round ([`RoundFiles`]).
    Spill(RoundFiles),
}

impl Sums {
    fn add(&mut self, row: usize, v: &[f32]) {
        match self {
            Sums::Memory(sum) => {
                let l = v.len();
                for (s, x) in sum[row * l..(row + 1) * l].iter_mut().zip(v) {
                    *s += x;
                }
            }
            Sums::Spill(f) => f.write(v),
        }
    }

    fn begin_round(&mut self) -> std::io::Result<()> {
        match self {
            Sums::Memory(_) => Ok(()),
            Sums::Spill(f) => f.begin_round(),
        }
    }

    fn begin_pass(&mut self, class: usize) {
        if let Sums::Spill(f) = self {
            f.begin_pass(class);
        }
    }

    fn end_round(&mut self) -> std::io::Result<()> {
        match self {
            Sums::Memory(_) => Ok(()),
            Sums::Spill(f) => f.end_round(),
        }
    }
}

/// Each round's kept latents in a file of its own, in the order the passes deliver them:
/// class by class, ascending point index within a class (so ascending `keep` slot when `keep`
/// is ascending). The files are temporary (removed when dropped).
struct RoundFiles {
    dir: PathBuf,
    classes: usize,
    done: Vec<(tempfile::NamedTempFile, Vec<u64>)>,
    /// The round being written: its file and the first row of each class.
    current: Option<(std::io::BufWriter<tempfile::NamedTempFile>, Vec<u64>)>,
    rows: u64,
    /// The row being written, as bytes.
    row: Vec<u8>,
    /// The first write error (the encoder's sink cannot return one).
    error: Option<std::io::Error>,
}

impl RoundFiles {
    fn new(dir: &Path, classes: usize) -> RoundFiles {
        RoundFiles { dir: dir.to_path_buf(), classes, done: Vec::new(), current: None, rows: 0, row: Vec::new(), error: None }
    }

    fn begin_round(&mut self) -> std::io::Result<()> {
        std::fs::create_dir_all(&self.dir)?;
        // `.encode-round-XXXXXX.<pid>.tmp`: the work directory's temporary-file pattern, so
        // that the next run sweeps what a killed one left (`pipeline::sweep_all`).
        let suffix = format!(".{}.tmp", std::process::id());
        let f = tempfile::Builder::new().prefix(".encode-round-").suffix(&suffix).tempfile_in(&self.dir)?;
        self.current = Some((std::io::BufWriter::with_capacity(1 << 20, f), vec![0; self.classes]));
        self.rows = 0;
        Ok(())
    }

    fn begin_pass(&mut self, class: usize) {
        if let Some((_, starts)) = &mut self.current {
            starts[class] = self.rows;
        }
    }

    fn write(&mut self, v: &[f32]) {
        use std::io::Write;
        if self.error.is_some() {
            return;
        }
        let Some((w, _)) = &mut self.current else { return };
        // One row per write: the writer's per-call cost is paid per row, not per value.
        self.row.clear();
        self.row.extend(v.iter().flat_map(|x| x.to_le_bytes()));
        match w.write_all(&self.row) {
            Ok(()) => self.rows += 1,
            Err(e) => self.error = Some(e),
        }
    }

    fn end_round(&mut self) -> std::io::Result<()> {
        if let Some(e) = self.error.take() {
            return Err(e);
        }
        if let Some((w, starts)) = self.current.take() {
            let f = w.into_inner().map_err(std::io::IntoInnerError::into_error)?;
            self.done.push((f, starts));
        }
        Ok(())
    }

    /// Per round, one sequential reader per class, at that class's first row.
    fn readers(&self, l: usize) -> std::io::Result<Vec<Vec<RowReader>>> {
        use std::io::{Seek, SeekFrom};
        let mut all = Vec::with_capacity(self.done.len());
        for (f, starts) in &self.done {
            let mut round = Vec::with_capacity(starts.len());
            for &s in starts {
                let mut h = f.reopen()?;
                h.seek(SeekFrom::Start(s * (4 * l) as u64))?;
                round.push(RowReader { r: std::io::BufReader::with_capacity(64 << 10, h), buf: vec![0; 4 * l] });
            }
            all.push(round);
        }
        Ok(all)
    }
}

/// A class's rows of one round's file, in order.
struct RowReader {
    r: std::io::BufReader<std::fs::File>,
    buf: Vec<u8>,
}

impl RowReader {
    /// Adds the next row into `row`.
    fn add_next(&mut self, row: &mut [f32]) -> std::io::Result<()> {
        use std::io::Read;
        self.r.read_exact(&mut self.buf)?;
        for (s, b) in row.iter_mut().zip(self.buf.chunks_exact(4)) {
            *s += f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
        }
        Ok(())
    }
}
