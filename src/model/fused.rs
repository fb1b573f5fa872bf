//! Fused CPU kernels for the query path (decoder from stored `W_z·z + b` rows, local branch,
//! head): the network's weights copied out of burn once, batch norms folded into the layers
//! before them, and every query block run through cache-resident buffers with hand-blocked
//! multiply-add kernels (AVX-512 / AVX2+FMA chosen at run time, portable fallback).
//!
//! Exact rewrites on top of the engine's (all linear algebra, equal up to rounding):
//! - inference batch norm is affine, so it is folded into the preceding linear layer;
//! - the local feature transform is followed by `conv1`, so `x·T·W₁ = x·(T·W₁)`: one `w×w`
//!   product per query instead of one per patch point;
//! - attention weights (local softmax, decoder head-averaged softmax) sum to one and the value
//!   projections after them are linear, so `att_value` and `fc_value ∘ fc8` are applied once
//!   per query to the weighted sum (the decoder's two are composed into one matrix).

use burn::module::Module;
use burn::nn::{BatchNorm, Linear};
use burn::tensor::Tensor;
use rayon::prelude::*;

use super::net::{NetConfig, PpsurfNet};

/// Columns per kernel block: one AVX-512 register, two AVX2 registers.
const NC: usize = 16;

/// Columns per block of layers with 8 outputs (see [`block_width`]).
const NC_HALF: usize = NC / 2;

/// `n` zeros, written rather than requested zeroed from the allocator: jemalloc zeroes a
/// reused large extent with `madvise(MADV_DONTNEED)`, so every `vec![0f32; n]` of 16 KiB or more
/// in a hot loop cost a purge and a page fault per 4 KiB on first write (the encoder's per-chunk
/// buffers: 980k faults on the README sample, BENCHMARKS.md). Same values, reused pages.
pub(crate) fn zeros(n: usize) -> Vec<f32> {
    let mut v = Vec::with_capacity(n);
    v.resize(n, 0.0);
    v
}

/// [`zeros`] written by the thread pool for large `n`: the encoder's level-0 buffers (megabytes)
/// were zeroed, and their pages faulted in, by the calling thread while the other cores
/// waited for the layer that fills them.
pub(crate) fn zeros_par(n: usize) -> Vec<f32> {
    if n < 1 << 16 {
        return zeros(n);
    }
    let mut v = Vec::with_capacity(n);
    v.par_extend(rayon::iter::repeat_n(0.0f32, n));
    v
}

/// A 1-D burn tensor as `f32`s (also what the fused encoder copies its scalars with).
pub(crate) fn vec1(t: Tensor<1>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_to_vec::<f32>().unwrap_or_default()
}

fn vec2(t: Tensor<2>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_to_vec::<f32>().unwrap_or_default()
}

/// A linear layer `y = x·W + b` with `W` stored for the kernel.
#[derive(Debug, Clone)]
pub struct Dense {
    k: usize,
    n: usize,
    /// Row-major `[k, n]` (kept for the per-query product and the narrow path).
    w: Vec<f32>,
    /// `[n / nc][k][nc]` with `nc` = [`block_width`] of `n`, so a column block's rows are
    /// contiguous (empty for the narrow path).
    packed: Vec<f32>,
    b: Vec<f32>,
}

impl Dense {
    /// A layer from row-major `w` (`[k, n]`) and bias `b` (`[n]`).
    pub fn new(k: usize, n: usize, w: Vec<f32>, b: Vec<f32>) -> Dense {
        assert_eq!(w.len(), k * n, "weight shape");
        assert_eq!(b.len(), n, "bias shape");
        let packed = pack(&w, k, n);
        Dense { k, n, w, packed, b }
    }

    /// `y = x·W + b` for `rows` rows of `x` (`[rows, k]` row-major) with the kernels the query
    /// path uses, parallel over 64-row chunks: what `bench_model` compares with burn's matmul.
    pub fn forward(&self, x: &[f32], rows: usize, y: &mut [f32]) {
        self.forward_with(Isa::detect(), x, rows, false, y);
    }

    /// [`Dense::forward`] with the kernels of `isa` (the fused encoder passes its own, so that
    /// tests can force the portable ones), then `max(·, 0)` when `relu`.
    pub(crate) fn forward_with(&self, isa: Isa, x: &[f32], rows: usize, relu: bool, y: &mut [f32]) {
        let (k, n) = (self.k, self.n);
        assert!(x.len() >= rows * k && y.len() >= rows * n, "dense buffers");
        y[..rows * n].par_chunks_mut(64 * n).zip(x[..rows * k].par_chunks(64 * k)).for_each(|(yc, xc)| {
            isa.dense(self, xc, xc.len() / k, relu, yc);
        });
    }

    /// `y = x·W + b` for `rows` rows on the calling thread (the kernels [`Dense::forward`]
    /// runs per 64-row chunk, so a row's result does not depend on which call computed it).
    pub fn forward_rows(&self, x: &[f32], rows: usize, y: &mut [f32]) {
        Isa::detect().dense(self, x, rows, false, y);
    }

    /// From a burn `Linear` with an optional batch norm after it (inference statistics).
    pub(crate) fn from_linear(lin: &Linear, bn: Option<&BatchNorm>) -> Dense {
        let [k, n] = lin.weight.val().dims();
        let mut w = vec2(lin.weight.val());
        let mut b = lin.bias.as_ref().map_or_else(|| vec![0.0; n], |b| vec1(b.val()));
        if let Some(bn) = bn {
            let (g, beta) = (vec1(bn.gamma.val()), vec1(bn.beta.val()));
            let (mean, var) = (vec1(bn.running_mean.value()), vec1(bn.running_var.value()));
            for c in 0..n {
                let s = g[c] / (var[c] + bn.epsilon as f32).sqrt();
                for r in 0..k {
                    w[r * n + c] *= s;
                }
                b[c] = (b[c] - mean[c]) * s + beta[c];
            }
        }
        Dense::new(k, n, w, b)
    }

    /// Rows `r0..r1` of the weights as a layer of their own, without bias: the part of a layer
    /// that acts on one block of a concatenated input.
    pub(crate) fn row_block(&self, r0: usize, r1: usize) -> Dense {
        Dense::new(r1 - r0, self.n, self.w[r0 * self.n..r1 * self.n].to_vec(), vec![0.0; self.n])
    }

    /// Input and output widths.
    pub(crate) fn dims(&self) -> (usize, usize) {
        (self.k, self.n)
    }

    /// `self` followed by `next` (no activation between): one layer.
    fn then(&self, next: &Dense) -> Dense {
        assert_eq!(self.n, next.k, "composed shapes");
        let (k, m, n) = (self.k, self.n, next.n);
        let mut w = vec![0f32; k * n];
        for r in 0..k {
            for j in 0..m {
                let a = self.w[r * m + j];
                for c in 0..n {
                    w[r * n + c] += a * next.w[j * n + c];
                }
            }
        }
        let mut b = next.b.clone();
        for j in 0..m {
            for c in 0..n {
                b[c] += self.b[j] * next.w[j * n + c];
            }
        }
        Dense::new(k, n, w, b)
    }

    /// Multiply-adds per row.
    fn macs(&self) -> usize {
        self.k * self.n
    }

    fn view(&self) -> View<'_> {
        View { k: self.k, n: self.n, w: &self.w, packed: &self.packed, b: &self.b }
    }
}

/// What a kernel reads of a layer (a stored [`Dense`] or a per-query product).
#[derive(Clone, Copy)]
struct View<'a> {
    k: usize,
    n: usize,
    w: &'a [f32],
    packed: &'a [f32],
    b: &'a [f32],
}

fn pack(w: &[f32], k: usize, n: usize) -> Vec<f32> {
    let mut p = Vec::new();
    pack_into(w, k, n, &mut p);
    p
}

/// Columns per kernel block for `n` outputs: [`NC`], or half of it (one AVX2 register) for the
/// encoder's bottleneck layers of 8 outputs, which ran as scalar dot products before (a quarter
/// of the dense kernel's time on a block's pass, `perf`); 0 = the narrow path.
fn block_width(n: usize) -> usize {
    if n.is_multiple_of(NC) {
        NC
    } else if n.is_multiple_of(NC_HALF) {
        NC_HALF
    } else {
        0
    }
}

/// Column blocks of [`block_width`], each `[k][width]`; empty when `n` has no block width.
fn pack_into(w: &[f32], k: usize, n: usize, p: &mut Vec<f32>) {
    p.clear();
    let nc = block_width(n);
    if nc == 0 {
        return;
    }
    for c0 in (0..n).step_by(nc) {
        for r in 0..k {
            p.extend_from_slice(&w[r * n + c0..r * n + c0 + nc]);
        }
    }
}

/// The query path's weights, folded and packed.
#[derive(Debug, Clone)]
pub struct FusedNet {
    latent: usize,
    heads: usize,
    k_decoder: usize,
    k_patch: usize,
    width: usize,
    /// Kernels forced to the portable path (tests compare it with the SIMD one).
    portable: bool,
    // Decoder.
    dec_off: Dense, // rows 3 of fc1 (the query − neighbour offset), no bias
    dec_fc2: Dense,
    dec_fc3: Dense,
    dec_query: Dense,
    dec_value: Dense, // fc_value then fc8
    // Local branch.
    c0a: Dense,
    c0b: Dense,
    stn_c: Vec<Dense>,
    stn_f1: Dense,
    stn_f2: Dense,
    stn_f3: Dense, // bias includes the identity
    conv1: Dense,
    conv2: Dense,
    conv3: Dense,
    att_query: Dense,
    att_value: Dense,
    // Head.
    head: Vec<Dense>,
    out: Dense,
}

impl FusedNet {
    /// Copies and folds the weights of `net` (inference mode: running batch-norm statistics,
    /// no dropout).
    pub fn new(net: &PpsurfNet, cfg: &NetConfig) -> FusedNet {
        let net = net.clone().valid();
        let (l, w) = (cfg.latent, cfg.local_width);
        let d = &net.decoder;
        let fc1 = vec2(d.fc1.weight.val()); // [L + 3, L]
        let dec_off = Dense::new(3, l, fc1[l * l..].to_vec(), vec![0.0; l]);
        let dec_value = Dense::from_linear(&d.fc_value, None).then(&Dense::from_linear(&d.fc8, None));
        let lo = &net.local;
        let mut stn_f3 = Dense::from_linear(&lo.stn_f3, None);
        // The bias is not part of the packed weights: no repacking.
        for i in 0..w {
            stn_f3.b[i * w + i] += 1.0;
        }
        let h = &net.head;
        FusedNet {
            latent: l,
            heads: d.heads(),
            k_decoder: cfg.k_decoder,
            k_patch: cfg.k_patch,
            width: w,
            portable: false,
            dec_off,
            dec_fc2: Dense::from_linear(&d.fc2, None),
            dec_fc3: Dense::from_linear(&d.fc3, None),
            dec_query: Dense::from_linear(&d.fc_query, None),
            dec_value,
            c0a: Dense::from_linear(&lo.conv0a, Some(&lo.bn0a)),
            c0b: Dense::from_linear(&lo.conv0b, Some(&lo.bn0b)),
            stn_c: lo.stn_c.iter().zip(&lo.stn_cbn).map(|(c, n)| Dense::from_linear(c, Some(n))).collect(),
            stn_f1: Dense::from_linear(&lo.stn_f1, Some(&lo.stn_f1bn)),
            stn_f2: Dense::from_linear(&lo.stn_f2, Some(&lo.stn_f2bn)),
            stn_f3,
            conv1: Dense::from_linear(&lo.conv1, Some(&lo.bn1)),
            conv2: Dense::from_linear(&lo.conv2, Some(&lo.bn2)),
            conv3: Dense::from_linear(&lo.conv3, Some(&lo.bn3)),
            att_query: Dense::from_linear(&lo.att_query, None),
            att_value: Dense::from_linear(&lo.att_value, None),
            head: h.fc.iter().zip(&h.bn).map(|(f, n)| Dense::from_linear(f, Some(n))).collect(),
            out: Dense::from_linear(&h.out, None),
        }
    }

    /// Uses the portable kernels even where the CPU has AVX2/AVX-512 (the environment variable
    /// `PPSURF_PORTABLE_KERNELS` does the same for a whole run).
    pub fn force_portable(&mut self, portable: bool) {
        self.portable = portable;
    }

    /// Which kernels [`FusedNet::evaluate`] runs on this CPU: `avx512`, `avx2` or `portable`.
    pub fn kernels(&self) -> &'static str {
        self.isa().name()
    }

    fn isa(&self) -> Isa {
        if self.portable { Isa::Portable } else { Isa::detect() }
    }

    /// Floating-point operations this path executes per query (multiply-add = 2), in MFLOP.
    pub fn mflop_per_query(&self) -> f64 {
        let (kd, p, l, w) = (self.k_decoder, self.k_patch, self.latent, self.width);
        let dec =
            kd * (self.dec_off.macs() + self.dec_fc2.macs() + self.dec_fc3.macs() + self.dec_query.macs() + l) + self.dec_value.macs();
        let per_point = self.c0a.macs()
            + self.c0b.macs()
            + self.stn_c.iter().map(Dense::macs).sum::<usize>()
            + w * w // x·(T·W₁)
            + self.conv2.macs()
            + self.conv3.macs()
            + self.att_query.macs()
            + l; // pooling
        let per_query = self.stn_f1.macs() + self.stn_f2.macs() + self.stn_f3.macs() + w * w * w + self.att_value.macs();
        let head = self.head.iter().map(Dense::macs).sum::<usize>() + self.out.macs();
        2.0 * (dec + p * per_point + per_query + head) as f64 / 1e6
    }

    /// Field values `logit_out − logit_in` of `q` queries: `first_rows` are the stored
    /// `W_z·z_j + b` rows of the encoded points, `dec_idx` / `dec_off` the decoder neighbours
    /// (`[q · k_decoder]`), `patches` the normalised patches (`[q · k_patch]`). Parallel over
    /// blocks of queries.
    pub fn evaluate(&self, first_rows: &[f32], dec_idx: &[u32], dec_off: &[[f32; 3]], patches: &[[f32; 3]], out: &mut [f32]) {
        let q = out.len();
        assert_eq!(dec_idx.len(), q * self.k_decoder, "decoder neighbours");
        assert_eq!(dec_off.len(), q * self.k_decoder, "decoder offsets");
        assert_eq!(patches.len(), q * self.k_patch, "patches");
        assert!(dec_idx.iter().all(|&i| (i as usize + 1) * self.latent <= first_rows.len()), "neighbour row out of range");
        let isa = self.isa();
        const BLOCK: usize = 16;
        out.par_chunks_mut(BLOCK).enumerate().for_each_init(Scratch::default, |s, (bi, o)| {
            let q0 = bi * BLOCK;
            let nq = o.len();
            let (kd, kp) = (self.k_decoder, self.k_patch);
            let job = Job {
                net: self,
                rows: first_rows,
                idx: &dec_idx[q0 * kd..(q0 + nq) * kd],
                off: &dec_off[q0 * kd..(q0 + nq) * kd],
                patches: &patches[q0 * kp..(q0 + nq) * kp],
            };
            isa.run(&job, s, o);
        });
    }
}

/// One block of queries.
struct Job<'a> {
    net: &'a FusedNet,
    rows: &'a [f32],
    idx: &'a [u32],
    off: &'a [[f32; 3]],
    patches: &'a [[f32; 3]],
}

/// Per-thread buffers, reused across blocks.
#[derive(Default)]
struct Scratch {
    a: Vec<f32>,
    b: Vec<f32>,
    c: Vec<f32>,
    x: Vec<f32>,
    pq: Vec<f32>,
    pq2: Vec<f32>,
    m: Vec<f32>,
    mp: Vec<f32>,
    local: Vec<f32>,
    global: Vec<f32>,
    wts: Vec<f32>,
    col: Vec<f32>,
}

/// `v[..n]`, grown (never shrunk) to at least `n` values, the first ones kept.
pub(crate) fn sized(v: &mut Vec<f32>, n: usize) -> &mut [f32] {
    if v.len() < n {
        v.resize(n, 0.0);
    }
    &mut v[..n]
}

/// The first `n` values of `v` for a caller that overwrites them (their contents are not
/// kept): a buffer too small is freed before its replacement is allocated, exactly `n` long.
/// Growing in place copied the old values into a buffer of up to twice the size, both resident
/// for the copy (the encoder's convolution workspace is tens of MB).
pub(crate) fn sized_fresh(v: &mut Vec<f32>, n: usize) -> &mut [f32] {
    if v.len() < n {
        *v = Vec::new();
        *v = zeros_par(n);
    }
    &mut v[..n]
}

#[derive(Clone, Copy)]
pub(crate) enum Isa {
    #[cfg(target_arch = "x86_64")]
    Avx512,
    #[cfg(target_arch = "x86_64")]
    Avx2,
    Portable,
}

impl Isa {
    pub(crate) fn detect() -> Isa {
        #[cfg(target_arch = "x86_64")]
        {
            if std::env::var_os("PPSURF_PORTABLE_KERNELS").is_none() {
                if is_x86_feature_detected!("avx512f") {
                    return Isa::Avx512;
                }
                if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
                    return Isa::Avx2;
                }
            }
        }
        Isa::Portable
    }

    // See `run`.
    #[allow(unsafe_code)]
    pub(crate) fn dense(self, d: &Dense, x: &[f32], rows: usize, relu: bool, y: &mut [f32]) {
        match self {
            // SAFETY: the features were detected on this CPU.
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => unsafe { dense_avx512(d, x, rows, relu, y) },
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => unsafe { dense_avx2(d, x, rows, relu, y) },
            Isa::Portable => dense::<4, false>(d, x, rows, relu, y),
        }
    }

    pub(crate) fn name(self) -> &'static str {
        match self {
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => "avx512",
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => "avx2",
            Isa::Portable => "portable",
        }
    }

    // Calling a `#[target_feature]` function is unsafe; `detect` checked the features.
    #[allow(unsafe_code)]
    fn run(self, job: &Job, s: &mut Scratch, out: &mut [f32]) {
        match self {
            // SAFETY: the features were detected on this CPU.
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => unsafe { run_avx512(job, s, out) },
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => unsafe { run_avx2(job, s, out) },
            Isa::Portable => block::<4, false>(job, s, out),
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
fn run_avx512(job: &Job, s: &mut Scratch, out: &mut [f32]) {
    block::<8, true>(job, s, out);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn run_avx2(job: &Job, s: &mut Scratch, out: &mut [f32]) {
    block::<4, true>(job, s, out);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
fn dense_avx512(d: &Dense, x: &[f32], rows: usize, relu: bool, y: &mut [f32]) {
    dense::<8, true>(d, x, rows, relu, y);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn dense_avx2(d: &Dense, x: &[f32], rows: usize, relu: bool, y: &mut [f32]) {
    dense::<4, true>(d, x, rows, relu, y);
}

/// `eˣ` to ~2e-7 relative error without a libm call, so that loops over it vectorise:
/// `2ⁿ·2ᶠ` with `n` rounded by the 1.5·2²³ trick and a degree-6 Taylor polynomial of `2ᶠ` on
/// `|f| ≤ ½`, evaluated by Horner's rule in fused multiply-adds where the CPU has them (`FMA`:
/// the encoder's SiLU loop took 0.70–0.73 ns an element with them against 0.92–0.95 with
/// separate multiplies and adds, `examples/bench_silu` on 2 AVX2 cores, session 35). The
/// exponent comes from the rounded sum's own bits and the clamp is a max/min: `clamp`
/// (NaN-preserving) and the saturating `as i32` compiled to scalar compares and `cvttss2si`
/// per element (`perf annotate`), which kept the encoder's SiLU loops scalar. Without `FMA`,
/// for every non-NaN input the result has the bits of the clamped formula.
#[inline(always)]
#[allow(clippy::manual_clamp)] // `clamp` is what kept the loops scalar (see above).
pub fn exp_fast<const FMA: bool>(x: f32) -> f32 {
    const MAGIC: f32 = 12_582_912.0;
    let t = x.max(-87.0).min(88.0) * std::f32::consts::LOG2_E;
    let r = t + MAGIC;
    let n = r - MAGIC;
    let f = t - n;
    let p = madd::<FMA>(f, 0.000_154_035_3, 0.001_333_355_8);
    let p = madd::<FMA>(f, p, 0.009_618_129);
    let p = madd::<FMA>(f, p, 0.055_504_11);
    let p = madd::<FMA>(f, p, 0.240_226_5);
    let p = madd::<FMA>(f, p, std::f32::consts::LN_2);
    let p = madd::<FMA>(f, p, 1.0);
    // `r` = 1.5·2²³ + n exactly (|n| ≤ 127), so its low mantissa bits hold n.
    let n_int = (r.to_bits() as i32).wrapping_sub(0x4B40_0000);
    p * f32::from_bits(((n_int + 127) << 23) as u32)
}

#[inline(always)]
pub(crate) fn madd<const FMA: bool>(a: f32, b: f32, c: f32) -> f32 {
    if FMA { a.mul_add(b, c) } else { a * b + c }
}

/// `y[rows × n] = act(x[rows × k]·W + b)`. `R` rows share each loaded weight block.
#[inline(always)]
fn dense<const R: usize, const FMA: bool>(d: &Dense, x: &[f32], rows: usize, relu: bool, y: &mut [f32]) {
    dense_view::<R, FMA>(d.view(), x, rows, relu, y);
}

#[inline(always)]
fn dense_view<const R: usize, const FMA: bool>(d: View, x: &[f32], rows: usize, relu: bool, y: &mut [f32]) {
    let (k, n) = (d.k, d.n);
    assert!(x.len() >= rows * k && y.len() >= rows * n, "dense buffers");
    match block_width(n) {
        NC => dense_blocks::<R, NC, FMA>(d, x, rows, relu, y),
        NC_HALF => dense_blocks::<R, NC_HALF, FMA>(d, x, rows, relu, y),
        _ => dense_narrow::<FMA>(d, x, rows, relu, y),
    }
}

/// Narrow outputs (attention scores, logits): dot products, [`NARROW_ROWS`] rows at a time so
/// that their chains of multiply-adds overlap (one chain at a time waited on each add's
/// latency: 6 % of the query kernel, `perf annotate`, session 23). Each output still adds its
/// `k` products in order onto its bias: the same bits.
#[inline(always)]
fn dense_narrow<const FMA: bool>(d: View, x: &[f32], rows: usize, relu: bool, y: &mut [f32]) {
    let full = rows / NARROW_ROWS * NARROW_ROWS;
    for r0 in (0..full).step_by(NARROW_ROWS) {
        narrow_rows::<NARROW_ROWS, FMA>(d, x, r0, relu, y);
    }
    for r0 in full..rows {
        narrow_rows::<1, FMA>(d, x, r0, relu, y);
    }
}

/// Rows `r0..r0 + R` of [`dense_narrow`].
#[inline(always)]
fn narrow_rows<const R: usize, const FMA: bool>(d: View, x: &[f32], r0: usize, relu: bool, y: &mut [f32]) {
    let (k, n) = (d.k, d.n);
    let xs: [&[f32]; R] = std::array::from_fn(|i| &x[(r0 + i) * k..(r0 + i + 1) * k]);
    for c in 0..n {
        let mut acc = [d.b[c]; R];
        for kk in 0..k {
            let wv = d.w[kk * n + c];
            for i in 0..R {
                acc[i] = madd::<FMA>(xs[i][kk], wv, acc[i]);
            }
        }
        for i in 0..R {
            y[(r0 + i) * n + c] = if relu { acc[i].max(0.0) } else { acc[i] };
        }
    }
}

/// Rows per block of [`dense_narrow`].
const NARROW_ROWS: usize = 8;

/// Column blocks of `W` outputs, `R` rows sharing each loaded weight row. Each output adds its
/// `k` products in order onto the bias, as [`dense_narrow`] does, so both give the same bits.
#[inline(always)]
fn dense_blocks<const R: usize, const W: usize, const FMA: bool>(d: View, x: &[f32], rows: usize, relu: bool, y: &mut [f32]) {
    let (k, n) = (d.k, d.n);
    let mut r0 = 0;
    while r0 < rows {
        if r0 + R <= rows {
            rows_block::<R, W, FMA>(d, &x[r0 * k..(r0 + R) * k], relu, &mut y[r0 * n..(r0 + R) * n]);
            r0 += R;
        } else {
            rows_block::<1, W, FMA>(d, &x[r0 * k..(r0 + 1) * k], relu, &mut y[r0 * n..(r0 + 1) * n]);
            r0 += 1;
        }
    }
}

/// `R` rows of outputs. The rows are read through `R` slices: interleaving them into one
/// buffer (one pointer) let the compiler vectorise across the rows instead of the columns once
/// inlined into the query path (`perf annotate`: 8-lane multiply-adds on stack operands), and
/// the README sample took 164 s instead of 21 s.
#[inline(always)]
fn rows_block<const R: usize, const W: usize, const FMA: bool>(d: View, x: &[f32], relu: bool, y: &mut [f32]) {
    let (k, n) = (d.k, d.n);
    // The AVX-512 blocks (R = 8) and the AVX2 ones (R ≤ 4, and the AVX-512 path's 8-column
    // blocks and single-row tails). `FMA` is set only by the AVX2 and AVX-512 entry points,
    // which `Isa::detect` chose after checking AVX2 and FMA (and AVX-512F for R = 8).
    #[cfg(target_arch = "x86_64")]
    if FMA && R == 8 && W == NC {
        assert!(x.len() >= R * k && y.len() >= R * n && d.packed.len() >= n / W * k * W && d.b.len() >= n);
        // SAFETY: R = 8 with FMA comes only from the AVX-512 entry points, which
        // `Isa::detect` chose after checking AVX-512F on this CPU; the asserts bound every access.
        #[allow(unsafe_code)]
        unsafe {
            rows_block_avx512::<R>(d, x, relu, y)
        };
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if FMA && (R <= 4 || W == NC_HALF) {
        assert!(x.len() >= R * k && y.len() >= R * n && d.packed.len() >= n / W * k * W && d.b.len() >= n);
        // SAFETY: AVX2 and FMA are present (above); the asserts bound every access.
        #[allow(unsafe_code)]
        unsafe {
            rows_block_avx2::<R, W>(d, x, relu, y)
        };
        return;
    }
    let x: [&[f32]; R] = std::array::from_fn(|r| &x[r * k..(r + 1) * k]);
    for (cb, wblock) in d.packed.chunks_exact(k * W).enumerate() {
        let c0 = cb * W;
        let bias: &[f32; W] = d.b[c0..c0 + W].try_into().expect("bias block");
        let mut acc = [*bias; R];
        for (kk, wrow) in wblock.chunks_exact(W).enumerate() {
            let wrow: &[f32; W] = wrow.try_into().expect("weight row");
            for r in 0..R {
                let xv = x[r][kk];
                for c in 0..W {
                    acc[r][c] = madd::<FMA>(xv, wrow[c], acc[r][c]);
                }
            }
        }
        for r in 0..R {
            let dst = &mut y[r * n + c0..r * n + c0 + W];
            for c in 0..W {
                dst[c] = if relu { acc[r][c].max(0.0) } else { acc[r][c] };
            }
        }
    }
}

/// [`rows_block`] with explicit AVX2 + FMA registers, for `W` = 8 or 16 columns: the compiler
/// vectorised the generic loop for AVX-512 but not for AVX2, where it spilled the accumulators to
/// the stack and ran scalar multiply-adds (`perf annotate` on an AMD EPYC without AVX-512:
/// 12.9 GFLOP/s for the 4096×256·256×256 product on 2 cores against burn's 52; BENCHMARKS.md,
/// session 17). Each output is the same chain of fused multiply-adds onto its bias in the same
/// order, so the bits do not change.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
#[allow(unsafe_code)]
unsafe fn rows_block_avx2<const R: usize, const W: usize>(d: View, x: &[f32], relu: bool, y: &mut [f32]) {
    use std::arch::x86_64::*;
    const { assert!(W == 8 || W == 16) };
    let (k, n) = (d.k, d.n);
    let zero = _mm256_setzero_ps();
    let yp = y.as_mut_ptr();
    for (cb, wblock) in d.packed.chunks_exact(k * W).enumerate() {
        let c0 = cb * W;
        // SAFETY (all pointer reads and writes below): `wblock` holds `k` rows of `W`, the bias
        // `n ≥ c0 + W` values, `x` `R` rows of `k`, and `y` `R` rows of `n`.
        unsafe {
            let bp = d.b.as_ptr().add(c0);
            let mut acc = [[zero; 2]; R];
            for a in acc.iter_mut() {
                a[0] = _mm256_loadu_ps(bp);
                if W == 16 {
                    a[1] = _mm256_loadu_ps(bp.add(8));
                }
            }
            let wp = wblock.as_ptr();
            let xp: [*const f32; R] = std::array::from_fn(|r| x.as_ptr().add(r * k));
            for kk in 0..k {
                let w0 = _mm256_loadu_ps(wp.add(kk * W));
                let w1 = if W == 16 { _mm256_loadu_ps(wp.add(kk * W + 8)) } else { zero };
                for r in 0..R {
                    let xv = _mm256_set1_ps(*xp[r].add(kk));
                    acc[r][0] = _mm256_fmadd_ps(xv, w0, acc[r][0]);
                    if W == 16 {
                        acc[r][1] = _mm256_fmadd_ps(xv, w1, acc[r][1]);
                    }
                }
            }
            for (r, a) in acc.iter().enumerate() {
                for (v, &av) in a.iter().enumerate().take(W / 8) {
                    let o = if relu { _mm256_max_ps(av, zero) } else { av };
                    _mm256_storeu_ps(yp.add(r * n + c0 + 8 * v), o);
                }
            }
        }
    }
}

/// [`rows_block`] for AVX-512 and 16-column blocks, two blocks at a time: each weight row is
/// loaded into a register once for all `R` rows, and the rows are read through raw pointers.
/// The generic loop compiled to a weight load and a bounds check per row and multiply-add
/// (`perf annotate`: 20 loads for 8 multiply-adds, a quarter of the machine's multiply-add
/// peak, `examples/bench_peak`). Each output is the same chain of fused multiply-adds onto its
/// bias in the same order, so the bits do not change.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
#[allow(unsafe_code)]
unsafe fn rows_block_avx512<const R: usize>(d: View, x: &[f32], relu: bool, y: &mut [f32]) {
    use std::arch::x86_64::*;
    let (k, n) = (d.k, d.n);
    let blocks = n / NC;
    let zero = _mm512_setzero_ps();
    let yp = y.as_mut_ptr();
    let mut cb = 0;
    // SAFETY (all pointer reads and writes below): the packed weights hold `blocks` blocks of
    // `k` rows of 16, the bias `n` values, `x` `R` rows of `k`, and `y` `R` rows of `n`.
    unsafe {
        let xp: [*const f32; R] = std::array::from_fn(|r| x.as_ptr().add(r * k));
        while cb + 2 <= blocks {
            let c0 = cb * NC;
            let (w0, w1) = (d.packed.as_ptr().add(cb * k * NC), d.packed.as_ptr().add((cb + 1) * k * NC));
            let (b0, b1) = (_mm512_loadu_ps(d.b.as_ptr().add(c0)), _mm512_loadu_ps(d.b.as_ptr().add(c0 + NC)));
            let mut a0 = [b0; R];
            let mut a1 = [b1; R];
            for kk in 0..k {
                let (v0, v1) = (_mm512_loadu_ps(w0.add(kk * NC)), _mm512_loadu_ps(w1.add(kk * NC)));
                for r in 0..R {
                    let xv = _mm512_set1_ps(*xp[r].add(kk));
                    a0[r] = _mm512_fmadd_ps(xv, v0, a0[r]);
                    a1[r] = _mm512_fmadd_ps(xv, v1, a1[r]);
                }
            }
            for r in 0..R {
                let (o0, o1) = if relu { (_mm512_max_ps(a0[r], zero), _mm512_max_ps(a1[r], zero)) } else { (a0[r], a1[r]) };
                _mm512_storeu_ps(yp.add(r * n + c0), o0);
                _mm512_storeu_ps(yp.add(r * n + c0 + NC), o1);
            }
            cb += 2;
        }
        if cb < blocks {
            let c0 = cb * NC;
            let w0 = d.packed.as_ptr().add(cb * k * NC);
            let mut a0 = [_mm512_loadu_ps(d.b.as_ptr().add(c0)); R];
            for kk in 0..k {
                let v0 = _mm512_loadu_ps(w0.add(kk * NC));
                for r in 0..R {
                    a0[r] = _mm512_fmadd_ps(_mm512_set1_ps(*xp[r].add(kk)), v0, a0[r]);
                }
            }
            for r in 0..R {
                let o0 = if relu { _mm512_max_ps(a0[r], zero) } else { a0[r] };
                _mm512_storeu_ps(yp.add(r * n + c0), o0);
            }
        }
    }
}

/// Softmax of `v` in place, with [`exp_fast`] (libm's `expf` per element kept the loop scalar).
#[inline(always)]
fn softmax<const FMA: bool>(v: &mut [f32]) {
    let m = v.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut s = 0.0;
    for x in v.iter_mut() {
        *x = exp_fast::<FMA>(*x - m);
        s += *x;
    }
    let inv = 1.0 / s;
    for x in v.iter_mut() {
        *x *= inv;
    }
}

#[inline(always)]
fn block<const R: usize, const FMA: bool>(job: &Job, s: &mut Scratch, out: &mut [f32]) {
    let net = job.net;
    let nq = out.len();
    let (kd, kp, l, w, hd) = (net.k_decoder, net.k_patch, net.latent, net.width, net.heads);

    // Global branch: first layer = stored row + offset·W_off, then fc2, fc3 (ReLU each).
    let rows = nq * kd;
    let first = sized(&mut s.a, rows * l);
    for (j, (&i, o)) in job.idx.iter().zip(job.off).enumerate() {
        let src = &job.rows[i as usize * l..(i as usize + 1) * l];
        let dst = &mut first[j * l..(j + 1) * l];
        let (w0, w1, w2) = (&net.dec_off.w[..l], &net.dec_off.w[l..2 * l], &net.dec_off.w[2 * l..3 * l]);
        for c in 0..l {
            let v = madd::<FMA>(o[2], w2[c], madd::<FMA>(o[1], w1[c], madd::<FMA>(o[0], w0[c], src[c])));
            dst[c] = v.max(0.0);
        }
    }
    let h2 = sized(&mut s.b, rows * l);
    dense::<R, FMA>(&net.dec_fc2, &s.a, rows, true, h2);
    let h3 = sized(&mut s.c, rows * l);
    dense::<R, FMA>(&net.dec_fc3, &s.b, rows, true, h3);
    let scores = sized(&mut s.x, rows * hd);
    dense::<R, FMA>(&net.dec_query, &s.c, rows, false, scores);
    let pooled = sized(&mut s.pq, nq * l);
    pooled.fill(0.0);
    let wts = sized(&mut s.wts, kd);
    let col = sized(&mut s.col, 2 * hd);
    let (mx, sum) = col.split_at_mut(hd);
    for q in 0..nq {
        // Each head's softmax over the query's neighbours, all heads at once along the rows of
        // `scores` (one head per lane; a head's column gathered and softmaxed alone was scalar).
        let sq = &mut s.x[q * kd * hd..(q + 1) * kd * hd];
        mx.fill(f32::NEG_INFINITY);
        for row in sq.chunks_exact(hd) {
            for (m, &v) in mx.iter_mut().zip(row) {
                *m = m.max(v);
            }
        }
        sum.fill(0.0);
        for row in sq.chunks_exact_mut(hd) {
            for ((v, &m), s) in row.iter_mut().zip(mx.iter()).zip(sum.iter_mut()) {
                *v = exp_fast::<FMA>(*v - m);
                *s += *v;
            }
        }
        for s in sum.iter_mut() {
            *s = 1.0 / *s;
        }
        // The heads' weights added in head order, as one head at a time did.
        for (wj, row) in wts.iter_mut().zip(sq.chunks_exact(hd)) {
            let mut acc = 0.0;
            for (&v, &inv) in row.iter().zip(sum.iter()) {
                acc += v * inv;
            }
            *wj = acc;
        }
        let dst = &mut pooled[q * l..(q + 1) * l];
        for j in 0..kd {
            let wj = wts[j] / hd as f32;
            let src = &s.c[(q * kd + j) * l..(q * kd + j + 1) * l];
            for c in 0..l {
                dst[c] = madd::<FMA>(wj, src[c], dst[c]);
            }
        }
    }
    let global = sized(&mut s.global, nq * l);
    dense::<R, FMA>(&net.dec_value, &s.pq, nq, false, global);

    // Local branch.
    let rows = nq * kp;
    let pts = sized(&mut s.a, rows * 3);
    for (d, p) in pts.chunks_exact_mut(3).zip(job.patches) {
        d.copy_from_slice(p);
    }
    let a0 = sized(&mut s.b, rows * w);
    dense::<R, FMA>(&net.c0a, &s.a, rows, true, a0);
    let x = sized(&mut s.x, rows * w);
    dense::<R, FMA>(&net.c0b, &s.b, rows, true, x);
    // Feature transform: three point layers, max over the patch, three per-query layers.
    let [t1, t2, t3] = &net.stn_c[..] else { unreachable!("the local branch has three transform layers") };
    dense::<R, FMA>(t1, &s.x, rows, true, sized(&mut s.b, rows * t1.n));
    dense::<R, FMA>(t2, &s.b, rows, true, sized(&mut s.c, rows * t2.n));
    dense::<R, FMA>(t3, &s.c, rows, true, sized(&mut s.b, rows * t3.n));
    let c4 = t3.n;
    let tmax = sized(&mut s.pq, nq * c4);
    for q in 0..nq {
        let dst = &mut tmax[q * c4..(q + 1) * c4];
        dst.copy_from_slice(&s.b[q * kp * c4..(q * kp + 1) * c4]);
        for p in 1..kp {
            let src = &s.b[(q * kp + p) * c4..(q * kp + p + 1) * c4];
            for c in 0..c4 {
                dst[c] = dst[c].max(src[c]);
            }
        }
    }
    dense::<R, FMA>(&net.stn_f1, &s.pq, nq, true, sized(&mut s.pq2, nq * net.stn_f1.n));
    dense::<R, FMA>(&net.stn_f2, &s.pq2, nq, true, sized(&mut s.pq, nq * net.stn_f2.n));
    dense::<R, FMA>(&net.stn_f3, &s.pq, nq, false, sized(&mut s.pq2, nq * w * w));
    // Per query: M = T·W₁ (w×w), then x·M + b₁ for its patch rows.
    let y1 = sized(&mut s.b, rows * w);
    for q in 0..nq {
        let t = &s.pq2[q * w * w..(q + 1) * w * w];
        let m = sized(&mut s.m, w * w);
        m.fill(0.0);
        // Rows of `m` against rows of `W₁` as slices of one length, so that the inner loop has
        // no bounds checks and runs as one vector multiply-add per row (it was a scalar loop
        // reloading `W₁`: 12 % of the query kernel, `perf annotate`, session 23). Each entry
        // still adds its `w` products in `j` order from zero: the same bits.
        let w1 = &net.conv1.w[..w * w];
        for (mrow, trow) in m.chunks_exact_mut(w).zip(t.chunks_exact(w)) {
            for (&a, wrow) in trow.iter().zip(w1.chunks_exact(w)) {
                for (mv, &wv) in mrow.iter_mut().zip(wrow) {
                    *mv = madd::<FMA>(a, wv, *mv);
                }
            }
        }
        pack_into(&s.m[..w * w], w, w, &mut s.mp);
        let view = View { k: w, n: w, w: &s.m[..w * w], packed: &s.mp, b: &net.conv1.b };
        dense_view::<R, FMA>(view, &s.x[q * kp * w..(q + 1) * kp * w], kp, true, &mut y1[q * kp * w..(q + 1) * kp * w]);
    }
    dense::<R, FMA>(&net.conv2, &s.b, rows, true, sized(&mut s.c, rows * net.conv2.n));
    dense::<R, FMA>(&net.conv3, &s.c, rows, false, sized(&mut s.x, rows * l));
    dense::<R, FMA>(&net.att_query, &s.x, rows, false, sized(&mut s.b, rows));
    let pooled = sized(&mut s.pq, nq * l);
    pooled.fill(0.0);
    for q in 0..nq {
        let sq = &mut s.b[q * kp..(q + 1) * kp];
        softmax::<FMA>(sq);
        let dst = &mut pooled[q * l..(q + 1) * l];
        for p in 0..kp {
            let wp = sq[p];
            let src = &s.x[(q * kp + p) * l..(q * kp + p + 1) * l];
            for c in 0..l {
                dst[c] = madd::<FMA>(wp, src[c], dst[c]);
            }
        }
    }
    dense::<R, FMA>(&net.att_value, &s.pq, nq, false, sized(&mut s.local, nq * l));

    // Head on the sum of the branches.
    let x = sized(&mut s.a, nq * l);
    for ((d, g), lo) in x.iter_mut().zip(&s.global[..nq * l]).zip(&s.local[..nq * l]) {
        *d = g + lo;
    }
    let (mut cur, mut nxt) = (&mut s.a, &mut s.b);
    for layer in &net.head {
        dense::<R, FMA>(layer, cur, nq, true, sized(nxt, nq * layer.n));
        std::mem::swap(&mut cur, &mut nxt);
    }
    let logits = sized(nxt, nq * 2);
    dense::<R, FMA>(&net.out, cur, nq, false, logits);
    for (o, lg) in out.iter_mut().zip(logits.chunks_exact(2)) {
        *o = lg[0] - lg[1];
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Values with full mantissas, so that a different order or a fused multiply-add shows.
    fn values(n: usize, seed: u64) -> Vec<f32> {
        let mut r = super::super::knn::Rng(seed);
        (0..n).map(|_| (r.f64() * 2.0 - 1.0) as f32 * 1.37).collect()
    }

    /// `y = act(x·W + b)` one output at a time, each adding its products in order.
    fn dots<const FMA: bool>(d: &Dense, x: &[f32], rows: usize, relu: bool) -> Vec<f32> {
        let (k, n) = (d.k, d.n);
        let mut y = vec![0f32; rows * n];
        for r in 0..rows {
            for c in 0..n {
                let mut acc = d.b[c];
                for kk in 0..k {
                    acc = madd::<FMA>(x[r * k + kk], d.w[kk * n + c], acc);
                }
                y[r * n + c] = if relu { acc.max(0.0) } else { acc };
            }
        }
        y
    }

    #[test]
    fn narrow_rows_in_blocks_give_the_dot_products_bits() {
        // Rows below, at and past a multiple of NARROW_ROWS (the tail runs one row at a time).
        for n in [1usize, 2, 3, 12] {
            for k in [1usize, 17, 64] {
                let d = Dense::new(k, n, values(k * n, 5 + n as u64), values(n, 6 + k as u64));
                for rows in [1usize, 7, 8, 9, 17, 64] {
                    let x = values(rows * k, 7 + rows as u64);
                    for relu in [false, true] {
                        for fma in [false, true] {
                            let want = if fma { dots::<true>(&d, &x, rows, relu) } else { dots::<false>(&d, &x, rows, relu) };
                            let mut got = vec![0f32; rows * n];
                            if fma {
                                dense_narrow::<true>(d.view(), &x, rows, relu, &mut got);
                            } else {
                                dense_narrow::<false>(d.view(), &x, rows, relu, &mut got);
                            }
                            let same = want.iter().zip(&got).all(|(a, b)| a.to_bits() == b.to_bits());
                            assert!(same, "n {n}, k {k}, rows {rows}, relu {relu}, fma {fma}: narrow blocks differ");
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn column_blocks_give_the_dot_products_bits() {
        // 8 and 24 outputs take the half-width blocks, 16, 32 and 48 the full ones (AVX-512: one
        // block, a pair, a pair and one), 3 and 12 the narrow path.
        let mut simd = Vec::new();
        #[cfg(target_arch = "x86_64")]
        {
            if matches!(Isa::detect(), Isa::Avx512) {
                simd.push(Isa::Avx512);
            }
            if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
                simd.push(Isa::Avx2);
            }
        }
        for n in [3usize, 8, 12, 16, 24, 32, 48] {
            for k in [1usize, 3, 17, 128] {
                let d = Dense::new(k, n, values(k * n, 1 + n as u64), values(n, 2 + k as u64));
                for rows in [1usize, 7, 8, 9, 64] {
                    let x = values(rows * k, 3 + rows as u64);
                    for relu in [false, true] {
                        let mut want = vec![0f32; rows * n];
                        dense_narrow::<false>(d.view(), &x, rows, relu, &mut want);
                        let mut got = vec![0f32; rows * n];
                        dense::<4, false>(&d, &x, rows, relu, &mut got);
                        let same = want.iter().zip(&got).all(|(a, b)| a.to_bits() == b.to_bits());
                        assert!(same, "n {n}, k {k}, rows {rows}, relu {relu}: blocks differ from the dot products");
                        // The detected SIMD kernels (and the AVX2 ones on an AVX-512 machine)
                        // against the dot products with multiply-adds.
                        for isa in simd.iter().copied() {
                            dense_narrow::<true>(d.view(), &x, rows, relu, &mut want);
                            isa.dense(&d, &x, rows, relu, &mut got);
                            let same = want.iter().zip(&got).all(|(a, b)| a.to_bits() == b.to_bits());
                            assert!(same, "n {n}, k {k}, rows {rows}, relu {relu}: {} blocks differ", isa.name());
                        }
                    }
                }
            }
        }
    }
}
