//! Fused CPU inference of the FKAConv U-Net encoder: the weights copied out of burn once, batch
//! norms folded into the layers before them, and each point convolution run as three passes
//! over its `[M·K]` neighbour rows (the two instance norms need whole-layer statistics) with the
//! query path's multiply-add kernels, instead of dozens of burn ops on `[M, K, 16]` tensors per
//! conv.
//!
//! Exact rewrites (equal up to rounding): folded inference batch norms; `fc2`/`fc3` act on
//! `cat(a, max_j a)`, so each is split into the part on `a` (per neighbour row) and the part on
//! the max (once per support point); instance-norm variance from f64 sums in a fixed chunk order
//! (deterministic for any thread count).

use burn::module::Module;
use rayon::prelude::*;

use super::batch::EncoderPrep;
use super::fused::{Dense, Isa, exp_fast, madd, sized, sized_fresh, vec1, zeros, zeros_par};
use super::net::{Encoder, FkaConv, InstanceNorm, NetConfig, PpsurfNet, ResBlock};

/// Support points per parallel chunk.
const CHUNK: usize = 64;

/// Rows of latents the encoder hands out at a time ([`FusedEncoder::forward_each`]): whole
/// 64-row chunks, 4 MiB at 64 latents.
const SLAB: usize = 64 * 256;

#[inline(always)]
fn sigmoid<const FMA: bool>(x: f32) -> f32 {
    1.0 / (1.0 + exp_fast::<FMA>(-x))
}

/// `x·σ(x)` as `x / (1 + e⁻ˣ)`: one rounding fewer than the product with the sigmoid, and one
/// multiply less per element (`examples/bench_silu`: 0.67–0.72 against 0.70–0.73 ns).
#[inline(always)]
fn silu<const FMA: bool>(x: f32) -> f32 {
    x / (1.0 + exp_fast::<FMA>(-x))
}

/// Affine instance norm parameters.
struct Norm {
    gamma: Vec<f32>,
    beta: Vec<f32>,
}

impl Norm {
    fn new(n: &InstanceNorm) -> Norm {
        Norm { gamma: vec1(n.gamma.val()), beta: vec1(n.beta.val()) }
    }

    /// Per-channel `(scale, shift)` from the chunks' `(Σx, Σx²)` and the row count.
    fn affine(&self, partials: &[Vec<f64>], rows: usize) -> (Vec<f32>, Vec<f32>) {
        let c = self.gamma.len();
        let mut s = vec![0f64; 2 * c];
        for p in partials {
            for (a, b) in s.iter_mut().zip(p) {
                *a += b;
            }
        }
        let n = rows.max(1) as f64;
        let mut scale = vec![0f32; c];
        let mut shift = vec![0f32; c];
        for ch in 0..c {
            let mean = s[ch] / n;
            let var = (s[c + ch] / n - mean * mean).max(0.0);
            let sc = self.gamma[ch] as f64 / (var + 1e-5).sqrt();
            scale[ch] = sc as f32;
            shift[ch] = (self.beta[ch] as f64 - mean * sc) as f32;
        }
        (scale, shift)
    }
}

/// `(Σx, Σx²)` per channel of `rows × c` values, in f64.
#[inline(always)]
fn moments_body<const FMA: bool>(_isa: Isa, v: &[f32], c: usize) -> Vec<f64> {
    if c == 16 { moments_fixed::<16>(v) } else { moments_general(v, c) }
}

#[inline(always)]
fn moments_general(v: &[f32], c: usize) -> Vec<f64> {
    let mut s = vec![0f64; 2 * c];
    for row in v.chunks_exact(c) {
        for (ch, &x) in row.iter().enumerate() {
            let x = x as f64;
            s[ch] += x;
            s[c + ch] += x * x;
        }
    }
    s
}

/// [`moments_general`] for `C` channels, the sums in fixed arrays so that they stay in vector
/// registers (the general loop was 8 % of a block's encode, `perf`). Each channel still adds
/// its rows in order, so the sums are the same bits.
#[inline(always)]
fn moments_fixed<const C: usize>(v: &[f32]) -> Vec<f64> {
    let (mut s1, mut s2) = ([0f64; C], [0f64; C]);
    for row in v.chunks_exact(C) {
        let row: &[f32; C] = row.try_into().expect("row of C channels");
        for ch in 0..C {
            let x = row[ch] as f64;
            s1[ch] += x;
            s2[ch] += x * x;
        }
    }
    let mut s = s1.to_vec();
    s.extend_from_slice(&s2);
    s
}

/// The row buffers of the point convolutions (`[M·K]` weights and `[M·K × ks]` activations),
/// reused by every conv of an encode (fresh ones cost a page fault per 4 KiB each time), and
/// their budget.
#[derive(Default)]
pub struct Workspace {
    w: Vec<f32>,
    a: Vec<f32>,
    /// Most bytes of rows a conv holds at once (0: all of them).
    cap_bytes: usize,
}

impl Workspace {
    /// A workspace whose buffers stay within about `bytes` (0: unbounded; at least one chunk
    /// of support points is always held); a conv with more rows runs in groups and recomputes
    /// (see `Conv::forward`).
    pub fn with_budget(bytes: usize) -> Workspace {
        Workspace { cap_bytes: bytes, ..Workspace::default() }
    }
}

/// One FKAConv (reference §1.1), inference mode.
struct Conv {
    ks: usize,
    cin: usize,
    fc1: Dense,
    fc2_a: Dense,
    fc2_g: Dense,
    fc3_a: Dense,
    fc3_g: Dense,
    in1: Norm,
    in2: Norm,
    alpha: f32,
    beta: f32,
    radius: f32,
    /// `cv` with the batch norm after the conv folded in.
    cv: Dense,
}

impl Conv {
    fn new(c: &FkaConv, bn: &burn::nn::BatchNorm) -> Conv {
        let ks = c.kernel;
        let fc2 = Dense::from_linear(&c.fc2, None);
        let fc3 = Dense::from_linear(&c.fc3, None);
        let cv = Dense::from_linear(&c.cv, Some(bn));
        Conv {
            ks,
            cin: cv.dims().0 / ks,
            fc1: Dense::from_linear(&c.fc1, None),
            fc2_a: fc2.row_block(0, ks),
            fc2_g: fc2.row_block(ks, 2 * ks),
            fc3_a: fc3.row_block(0, ks),
            fc3_g: fc3.row_block(ks, 2 * ks),
            in1: Norm::new(&c.in1),
            in2: Norm::new(&c.in2),
            alpha: vec1(c.alpha.val())[0],
            beta: vec1(c.beta.val())[0],
            radius: vec1(c.norm_radius.value())[0],
            cv,
        }
    }

    /// `x`: `[Nsrc × cin]` at `src`; `idx`: `[M·k]` rows of `src` around each `support` point
    /// → `[M × cout]` (batch norm applied, then the ReLU that follows every conv of the encoder).
    ///
    /// The three passes work on `[M·k × ks]` neighbour rows, and the two instance norms need
    /// statistics over all of them before the next pass. A block's keyed pass can hold a few
    /// hundred thousand support points (224 MB of rows at level 0, heaptrack), so when the rows
    /// exceed the workspace's budget the support points run in groups of whole chunks and a
    /// group's earlier passes are recomputed instead of kept. The chunks, their moments and
    /// their order are those of the ungrouped conv, so the result is the same bits.
    fn forward(&self, isa: Isa, x: &[f32], nb: &Nbhd<'_>, ws: &mut Workspace) -> Vec<f32> {
        let Nbhd { support, idx, k, .. } = *nb;
        let (ks, m) = (self.ks, support.len());
        assert_eq!(idx.len(), m * k, "neighbour rows");
        let rows = m * k;
        let cout = self.cv.dims().1;
        let mut y = zeros_par(m * cout);
        if m == 0 {
            return y;
        }
        // Support points per group: whole chunks, one weight and `ks` values per row.
        let group = match ws.cap_bytes {
            0 => m,
            cap => ((cap / (4 * (1 + ks) * k.max(1) * CHUNK)).max(1) * CHUNK).min(m),
        };
        let groups: Vec<(usize, usize)> = (0..m).step_by(group).map(|s| (s, (s + group).min(m))).collect();
        let Workspace { w, a, .. } = ws;
        let w = sized_fresh(w, group * k);
        let a = sized_fresh(a, group * k * ks);
        // A recomputed pass computes only what the later passes read (`Want`).
        let (again, last) = (Want { weights: true, moments: false }, groups.len() - 1);
        // Sweep 1: moments of fc1 (the last group's output and weights stay in the buffers).
        let mut p1 = Vec::with_capacity(m.div_ceil(CHUNK));
        for (gi, &g) in groups.iter().enumerate() {
            p1.extend(self.offsets_pass(isa, nb, g, w, a, Want { weights: gi == last, moments: true }));
        }
        let (sc1, sh1) = self.in1.affine(&p1, rows);
        // Sweep 2, last group first (its fc1 output is still there): moments of fc2.
        let mut p2: Vec<Vec<Vec<f64>>> = vec![Vec::new(); groups.len()];
        for (gi, &g) in groups.iter().enumerate().rev() {
            if gi != last {
                self.offsets_pass(isa, nb, g, w, a, again);
            }
            p2[gi] = self.mix_pass(isa, k, g, (&sc1, &sh1), w, a, true);
        }
        let p2: Vec<Vec<f64>> = p2.into_iter().flatten().collect();
        let (sc2, sh2) = self.in2.affine(&p2, rows);
        // Sweep 3, first group first (its fc2 output is still there): kernel, aggregate, cv.
        for (gi, &g) in groups.iter().enumerate() {
            if gi != 0 {
                self.offsets_pass(isa, nb, g, w, a, again);
                self.mix_pass(isa, k, g, (&sc1, &sh1), w, a, false);
            }
            self.kernel_pass(isa, x, nb, g, (&sc2, &sh2), w, a, &mut y);
        }
        y
    }

    /// Pass 1 on support points `s..e`: normalised offsets, distance weights and fc1 into the
    /// group buffers; the chunks' moments for the first norm (each of these as `want` says;
    /// without moments, each chunk's are empty).
    #[allow(clippy::too_many_arguments)]
    fn offsets_pass(&self, isa: Isa, nb: &Nbhd<'_>, (s, e): (usize, usize), w: &mut [f32], a: &mut [f32], want: Want) -> Vec<Vec<f64>> {
        let Nbhd { src, support, idx, k } = *nb;
        let (ks, n) = (self.ks, e - s);
        a[..n * k * ks]
            .par_chunks_mut(CHUNK * k * ks)
            .zip(w[..n * k].par_chunks_mut(CHUNK * k))
            .enumerate()
            .map_init(Vec::new, |local, (ci, (ac, wc))| {
                let m0 = s + ci * CHUNK;
                let n = wc.len() / k;
                let c = Nbhd { src, support: &support[m0..m0 + n], idx: &idx[m0 * k..(m0 + n) * k], k };
                offsets_weights(isa, self, &c, wc, ac, local, want)
            })
            .collect()
    }

    /// Pass 2 on a group: silu(norm), max over the weighted neighbours, fc2 on cat(a, g). Its
    /// output replaces `a` chunk by chunk (each chunk reads only its own rows), so the conv
    /// holds one rows × ks buffer, not two. Returns the chunks' moments for the second norm
    /// (empty ones unless `moments_too`).
    #[allow(clippy::too_many_arguments)]
    fn mix_pass(
        &self,
        isa: Isa,
        k: usize,
        (s, e): (usize, usize),
        (sc, sh): (&[f32], &[f32]),
        w: &[f32],
        a: &mut [f32],
        moments_too: bool,
    ) -> Vec<Vec<f64>> {
        let (ks, n) = (self.ks, e - s);
        a[..n * k * ks]
            .par_chunks_mut(CHUNK * k * ks)
            .zip(w[..n * k].par_chunks(CHUNK * k))
            .map_init(Scratch::default, |sc_, (ac, wc)| {
                let n = wc.len() / k;
                let Scratch { tmp, mix: ms, .. } = sc_;
                let mix = Mix { k, ks, scale: sc, shift: sh, wa: &self.fc2_a, wg: &self.fc2_g };
                activate_and_mix_over(isa, &mix, ac, tmp, wc, n, ms);
                if moments_too { moments(isa, ac, ks) } else { Vec::new() }
            })
            .collect()
    }

    /// Pass 3 on a group: silu(norm), fc3 on cat(b, g), kernel weights, aggregation of the
    /// features, then `cv` on each chunk's aggregate into `y` (rows are independent in `cv`,
    /// and the chunks start at multiples of 64 rows as `dense_par`'s do, so the result is the
    /// same).
    #[allow(clippy::too_many_arguments)]
    fn kernel_pass(
        &self,
        isa: Isa,
        x: &[f32],
        nb: &Nbhd<'_>,
        (s, e): (usize, usize),
        (sc, sh): (&[f32], &[f32]),
        w: &[f32],
        a: &mut [f32],
        y: &mut [f32],
    ) {
        let Nbhd { src, support, idx, k } = *nb;
        let (ks, cin, n) = (self.ks, self.cin, e - s);
        let cout = self.cv.dims().1;
        y[s * cout..e * cout]
            .par_chunks_mut(CHUNK * cout)
            .zip(a[..n * k * ks].par_chunks_mut(CHUNK * k * ks))
            .zip(w[..n * k].par_chunks(CHUNK * k))
            .enumerate()
            .for_each_init(Scratch::default, |scratch, (ci, ((yc, bc), wc))| {
                let m0 = s + ci * CHUNK;
                let n = wc.len() / k;
                let mix = Mix { k, ks, scale: sc, shift: sh, wa: &self.fc3_a, wg: &self.fc3_g };
                let c = Nbhd { src, support: &support[m0..m0 + n], idx: &idx[m0 * k..(m0 + n) * k], k };
                kernel_and_aggregate(isa, &mix, &c, bc, wc, x, cin, scratch);
                isa.dense(&self.cv, &scratch.agg[..n * cin * ks], n, true, yc);
            });
    }
}

/// Support points, their neighbour rows (`k` per point) and the source points the rows index.
#[derive(Clone, Copy)]
struct Nbhd<'a> {
    src: &'a [[f32; 3]],
    support: &'a [[f32; 3]],
    idx: &'a [u32],
    k: usize,
}

/// One `silu(norm(·))` then `cat(a, max_j a·w)·W` step.
struct Mix<'a> {
    k: usize,
    ks: usize,
    scale: &'a [f32],
    shift: &'a [f32],
    wa: &'a Dense,
    wg: &'a Dense,
}

/// Buffers of one chunk's passes, kept by each rayon job across its chunks: allocating and
/// zero-filling them per chunk (64 support points) was 7 % of `bench_encoder`'s instructions
/// (`memset`, callgrind, session 32). Every value a pass reads it has written first.
#[derive(Default)]
struct Scratch {
    mix: MixScratch,
    kern: Vec<f32>,
    xs: Vec<f32>,
    agg: Vec<f32>,
    tmp: Vec<f32>,
}

/// The per-support-point buffers of [`activate_and_mix`].
#[derive(Default)]
struct MixScratch {
    g: Vec<f32>,
    gw: Vec<f32>,
}

/// Generates the run-time dispatch of a chunk function to copies compiled with AVX-512 or
/// AVX2+FMA enabled (so that its loops vectorise), like the dense kernels of [`super::fused`].
macro_rules! dispatched {
    ($name:ident, $body:ident, $avx512:ident, $avx2:ident, ($($arg:ident: $ty:ty),*) -> $ret:ty) => {
        // Calling a `#[target_feature]` function is unsafe; `Isa::detect` checked the features.
        #[allow(unsafe_code, clippy::too_many_arguments)]
        fn $name(isa: Isa, $($arg: $ty),*) -> $ret {
            match isa {
                // SAFETY: the features were detected on this CPU.
                #[cfg(target_arch = "x86_64")]
                Isa::Avx512 => unsafe { $avx512(isa, $($arg),*) },
                // SAFETY: as above.
                #[cfg(target_arch = "x86_64")]
                Isa::Avx2 => unsafe { $avx2(isa, $($arg),*) },
                Isa::Portable => $body::<false>(isa, $($arg),*),
            }
        }
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx512f,avx2,fma")]
        #[allow(clippy::too_many_arguments)]
        fn $avx512(isa: Isa, $($arg: $ty),*) -> $ret {
            $body::<true>(isa, $($arg),*)
        }
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx2,fma")]
        #[allow(clippy::too_many_arguments)]
        fn $avx2(isa: Isa, $($arg: $ty),*) -> $ret {
            $body::<true>(isa, $($arg),*)
        }
    };
}

dispatched!(moments, moments_body, moments_avx512, moments_avx2, (v: &[f32], c: usize) -> Vec<f64>);
dispatched!(offsets_weights, offsets_weights_body, offsets_weights_avx512, offsets_weights_avx2,
    (conv: &Conv, c: &Nbhd<'_>, wc: &mut [f32], ac: &mut [f32], local: &mut Vec<f32>, want: Want) -> Vec<f64>);
// The tests call the in-place mix alone; the encoder reaches it through the aggregation.
#[cfg(test)]
dispatched!(activate_and_mix, activate_and_mix_body, activate_and_mix_avx512, activate_and_mix_avx2,
    (mix: &Mix<'_>, a: &mut [f32], w: &[f32], n: usize, out: &mut [f32], s: &mut MixScratch) -> ());
dispatched!(activate_and_mix_over, activate_and_mix_over_body, activate_and_mix_over_avx512, activate_and_mix_over_avx2,
    (mix: &Mix<'_>, a: &mut [f32], tmp: &mut Vec<f32>, w: &[f32], n: usize, s: &mut MixScratch) -> ());
dispatched!(kernel_and_aggregate, kernel_and_aggregate_body, kernel_and_aggregate_avx512, kernel_and_aggregate_avx2,
    (mix: &Mix<'_>, c: &Nbhd<'_>, b: &mut [f32], w: &[f32], x: &[f32], cin: usize, s: &mut Scratch) -> ());

/// What a pass over a group computes beyond its rows: a conv whose rows exceed the workspace
/// recomputes earlier passes of a group (see `Conv::forward`), and a recomputation needs
/// neither the moments (taken in the first sweep) nor, in the first sweep, the distance
/// weights of groups whose buffers the next sweep overwrites.
#[derive(Clone, Copy)]
struct Want {
    weights: bool,
    moments: bool,
}

/// Normalised offsets and (when `want.weights`) distance weights of a chunk's neighbour
/// rows, then `fc1`; returns the chunk's moments of the `fc1` output (empty unless
/// `want.moments`).
#[inline(always)]
fn offsets_weights_body<const FMA: bool>(
    isa: Isa,
    conv: &Conv,
    c: &Nbhd<'_>,
    wc: &mut [f32],
    ac: &mut [f32],
    local: &mut Vec<f32>,
    want: Want,
) -> Vec<f64> {
    let k = c.k;
    let n = c.support.len();
    let local = sized(local, n * k * 3);
    for (i, s) in c.support.iter().enumerate() {
        let wi = &mut wc[i * k..(i + 1) * k];
        for (j, wv) in wi.iter_mut().enumerate() {
            let p = c.src[c.idx[i * k + j] as usize];
            let d = [p[0] - s[0], p[1] - s[1], p[2] - s[2]];
            let l = &mut local[(i * k + j) * 3..(i * k + j) * 3 + 3];
            // Division, not multiplication by the inverse: what burn computes.
            l[0] = d[0] / conv.radius;
            l[1] = d[1] / conv.radius;
            l[2] = d[2] / conv.radius;
            *wv = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        }
        if !want.weights {
            continue;
        }
        // The sigmoids in a loop of their own, away from the gather, so that it can vectorise;
        // the sum still adds them in neighbour order.
        for wv in wi.iter_mut() {
            *wv = sigmoid::<FMA>(madd::<FMA>(-*wv, conv.alpha, conv.beta));
        }
        let wsum = wi.iter().fold(0f32, |acc, &v| acc + v);
        let zero = if wsum == 0.0 { 1.0 } else { 0.0 };
        for v in wi.iter_mut() {
            *v = *v / (wsum + zero + 1e-6) * k as f32;
        }
    }
    isa.dense(&conv.fc1, local, n * k, false, ac);
    if want.moments { moments(isa, ac, conv.ks) } else { Vec::new() }
}

/// `a ← silu(a·scale + shift)`; `g_i = max_j a_ij·w_ij`; `out_ij = a_ij·Wa + g_i·Wg` for `n`
/// support points of `k` neighbour rows each.
#[inline(always)]
fn activate_and_mix_body<const FMA: bool>(
    isa: Isa,
    mix: &Mix<'_>,
    a: &mut [f32],
    w: &[f32],
    n: usize,
    out: &mut [f32],
    s: &mut MixScratch,
) {
    if mix.ks == 16 {
        activate_fixed::<16, FMA>(mix, a);
        mix_fixed::<16>(isa, mix, a, w, n, out, s);
    } else {
        activate_and_mix_general::<FMA>(isa, mix, a, w, n, out);
    }
}

/// [`activate_and_mix_body`] with the output written over its input `a`: the activations go
/// to `tmp` on their way (one pass over the rows; copying the rows to `tmp` first and
/// activating them there was a second one: the encoder's `memmove`, 7 % of a one-thread
/// `bench_encoder` pass, with the aggregation's gathers).
#[inline(always)]
fn activate_and_mix_over_body<const FMA: bool>(
    isa: Isa,
    mix: &Mix<'_>,
    a: &mut [f32],
    tmp: &mut Vec<f32>,
    w: &[f32],
    n: usize,
    s: &mut MixScratch,
) {
    let t = sized(tmp, a.len());
    if mix.ks == 16 {
        activate_from_fixed::<16, FMA>(mix, a, t);
        mix_fixed::<16>(isa, mix, t, w, n, a, s);
    } else {
        t.copy_from_slice(a);
        activate_and_mix_general::<FMA>(isa, mix, t, w, n, a);
    }
}

/// [`activate_and_mix_body`] for any number of kernel points.
#[inline(always)]
fn activate_and_mix_general<const FMA: bool>(isa: Isa, mix: &Mix<'_>, a: &mut [f32], w: &[f32], n: usize, out: &mut [f32]) {
    let (k, ks) = (mix.k, mix.ks);
    for row in a.chunks_exact_mut(ks) {
        for ((v, &sc), &sh) in row.iter_mut().zip(mix.scale).zip(mix.shift) {
            *v = silu::<FMA>(madd::<FMA>(*v, sc, sh));
        }
    }
    let mut g = vec![f32::NEG_INFINITY; n * ks];
    for ((gi, ai), wi) in g.chunks_exact_mut(ks).zip(a.chunks_exact(k * ks)).zip(w.chunks_exact(k)) {
        for (row, &wr) in ai.chunks_exact(ks).zip(wi) {
            for (gv, &v) in gi.iter_mut().zip(row) {
                *gv = gv.max(v * wr);
            }
        }
    }
    isa.dense(mix.wa, a, n * k, false, out);
    let mut gw = zeros(n * ks);
    isa.dense(mix.wg, &g, n, false, &mut gw);
    for (oi, gwi) in out.chunks_exact_mut(k * ks).zip(gw.chunks_exact(ks)) {
        for row in oi.chunks_exact_mut(ks) {
            for (o, &v) in row.iter_mut().zip(gwi) {
                *o += v;
            }
        }
    }
}

/// `max(g, p)` as `f32::max` gives it for non-NaN operands (`p` when it is greater, else `g`),
/// written as a compare so that it compiles to one `vmaxps`: `f32::max`'s NaN handling added a
/// compare and a blend per vector.
#[inline(always)]
fn max_no_nan(g: f32, p: f32) -> f32 {
    if p > g { p } else { g }
}

/// `a ← silu(a·scale + shift)` on rows of `C` (the activation of [`activate_and_mix_body`]
/// for `C` kernel points, 16 in both profiles): with the row width fixed, each row's element
/// loops are whole vectors (the general loops ran 128-bit with NaN handling, `perf annotate`,
/// session 32). The same operations in the same order, so the same bits for finite inputs.
#[inline(always)]
fn activate_fixed<const C: usize, const FMA: bool>(mix: &Mix<'_>, a: &mut [f32]) {
    let scale: &[f32; C] = mix.scale.try_into().expect("C scales");
    let shift: &[f32; C] = mix.shift.try_into().expect("C shifts");
    for row in a.chunks_exact_mut(C) {
        let row: &mut [f32; C] = row.try_into().expect("row of C");
        for c in 0..C {
            row[c] = silu::<FMA>(madd::<FMA>(row[c], scale[c], shift[c]));
        }
    }
}

/// [`activate_fixed`] of `src` into `dst` (the same values).
#[inline(always)]
fn activate_from_fixed<const C: usize, const FMA: bool>(mix: &Mix<'_>, src: &[f32], dst: &mut [f32]) {
    let scale: &[f32; C] = mix.scale.try_into().expect("C scales");
    let shift: &[f32; C] = mix.shift.try_into().expect("C shifts");
    for (d, r) in dst.chunks_exact_mut(C).zip(src.chunks_exact(C)) {
        let d: &mut [f32; C] = d.try_into().expect("row of C");
        let r: &[f32; C] = r.try_into().expect("row of C");
        for c in 0..C {
            d[c] = silu::<FMA>(madd::<FMA>(r[c], scale[c], shift[c]));
        }
    }
}

/// The mix of [`activate_and_mix_body`] on activated rows `a` of `C` kernel points: `g_i`,
/// then `out = a·Wa + g·Wg`, in the general loops' order.
#[inline(always)]
fn mix_fixed<const C: usize>(isa: Isa, mix: &Mix<'_>, a: &[f32], w: &[f32], n: usize, out: &mut [f32], s: &mut MixScratch) {
    let k = mix.k;
    let g = sized(&mut s.g, n * C);
    for ((gi, ai), wi) in g.chunks_exact_mut(C).zip(a.chunks_exact(k * C)).zip(w.chunks_exact(k)) {
        let mut m = [f32::NEG_INFINITY; C];
        for (row, &wr) in ai.chunks_exact(C).zip(wi) {
            let row: &[f32; C] = row.try_into().expect("row of C");
            for c in 0..C {
                m[c] = max_no_nan(m[c], row[c] * wr);
            }
        }
        gi.copy_from_slice(&m);
    }
    isa.dense(mix.wa, a, n * k, false, out);
    let gw = sized(&mut s.gw, n * C);
    isa.dense(mix.wg, g, n, false, gw);
    for (oi, gwi) in out.chunks_exact_mut(k * C).zip(gw.chunks_exact(C)) {
        let gwi: &[f32; C] = gwi.try_into().expect("row of C");
        for row in oi.chunks_exact_mut(C) {
            let row: &mut [f32; C] = row.try_into().expect("row of C");
            for c in 0..C {
                row[c] += gwi[c];
            }
        }
    }
}

/// `kern = silu(mix(b))·w`, then `agg_i[c·ks + s] = Σ_j x[idx_ij][c] · kern_ij[s]` into the
/// first `n · cin · ks` values of `s.agg`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn kernel_and_aggregate_body<const FMA: bool>(
    isa: Isa,
    mix: &Mix<'_>,
    c: &Nbhd<'_>,
    b: &mut [f32],
    w: &[f32],
    x: &[f32],
    cin: usize,
    s: &mut Scratch,
) {
    let (k, ks) = (mix.k, mix.ks);
    let n = c.support.len();
    let kern = sized(&mut s.kern, n * k * ks);
    let agg = sized(&mut s.agg, n * cin * ks);
    activate_and_mix_body::<FMA>(isa, mix, b, w, n, kern, &mut s.mix);
    if ks == 16 {
        for (v, &wr) in kern.chunks_exact_mut(16).zip(w) {
            let v: &mut [f32; 16] = v.try_into().expect("row of 16");
            for e in v {
                *e = silu::<FMA>(*e) * wr;
            }
        }
    } else {
        for (v, &wr) in kern.chunks_exact_mut(ks).zip(w) {
            for e in v {
                *e = silu::<FMA>(*e) * wr;
            }
        }
    }
    // Channel-outer, so each output row accumulates in registers over the k neighbours.
    for (i, out) in agg.chunks_exact_mut(cin * ks).enumerate() {
        let ids = &c.idx[i * k..(i + 1) * k];
        let ki = &kern[i * k * ks..(i + 1) * k * ks];
        if ks == 16 && k <= MAX_GATHER {
            // The neighbours' feature rows read where they are: copying each into a
            // contiguous block first was a `memcpy` call per neighbour (`perf`, session 35).
            let mut rows: [&[f32]; MAX_GATHER] = [&[]; MAX_GATHER];
            for (r, &id) in rows.iter_mut().zip(ids) {
                *r = &x[id as usize * cin..][..cin];
            }
            let rows = &rows[..k];
            // Four channels at a time: eight independent accumulator registers per kernel row
            // loaded once, where one channel's two were a chain of dependent adds (latency
            // bound). Each output still adds its products in neighbour order, so the bits are
            // the same.
            let mut quads = out.chunks_exact_mut(4 * 16);
            for (q, oq) in (&mut quads).enumerate() {
                let ch = 4 * q;
                let mut acc = [[0f32; 16]; 4];
                for (kr, xrow) in ki.chunks_exact(16).zip(rows) {
                    let xr: &[f32; 4] = xrow[ch..ch + 4].try_into().expect("four channels");
                    for (ac, &xv) in acc.iter_mut().zip(xr) {
                        for (a, &kv) in ac.iter_mut().zip(kr) {
                            *a += xv * kv;
                        }
                    }
                }
                for (oc, ac) in oq.chunks_exact_mut(16).zip(&acc) {
                    oc.copy_from_slice(ac);
                }
            }
            let done = cin / 4 * 4;
            for (r, oc) in quads.into_remainder().chunks_exact_mut(16).enumerate() {
                let ch = done + r;
                let mut acc = [0f32; 16];
                for (kr, xrow) in ki.chunks_exact(16).zip(rows) {
                    let xv = xrow[ch];
                    for (a, &kv) in acc.iter_mut().zip(kr) {
                        *a += xv * kv;
                    }
                }
                oc.copy_from_slice(&acc);
            }
        } else {
            let xs = sized(&mut s.xs, k * cin);
            for (xj, &id) in xs.chunks_exact_mut(cin).zip(ids) {
                xj.copy_from_slice(&x[id as usize * cin..][..cin]);
            }
            // These loops add onto the row (the buffer comes from the chunk's scratch).
            out.fill(0.0);
            for (ch, oc) in out.chunks_exact_mut(ks).enumerate() {
                for (j, kr) in ki.chunks_exact(ks).enumerate() {
                    let xv = xs[j * cin + ch];
                    for (o, &kv) in oc.iter_mut().zip(kr) {
                        *o += xv * kv;
                    }
                }
            }
        }
    }
}

/// Most neighbours per support point whose feature rows [`kernel_and_aggregate`] reads in
/// place (16 in both profiles); more go through a copy.
const MAX_GATHER: usize = 32;

/// `y = x·W + b` over `rows` rows (then `max(·, 0)` when `relu`), parallel over row chunks.
fn dense_par(isa: Isa, d: &Dense, x: &[f32], rows: usize, relu: bool) -> Vec<f32> {
    let mut y = zeros_par(rows * d.dims().1);
    d.forward_with(isa, x, rows, relu, &mut y);
    y
}

/// `relu(cat_i · W + b)` for `rows` rows whose concatenated inputs `fill(i, row)` writes,
/// built 64 rows at a time (the chunks of [`dense_par`], so the same bits) instead of as one
/// `rows × k` matrix: at level 0 of a block's pass that matrix was tens of MB.
fn dense_cat_relu(isa: Isa, d: &Dense, rows: usize, fill: impl Fn(usize, &mut [f32]) + Sync) -> Vec<f32> {
    dense_cat_relu_then(isa, d, None, rows, fill)
}

/// [`dense_cat_relu`], then `then` (no activation) on each chunk of its output when given: the
/// last up-sampling layer and `fcout` run chunk by chunk, so level 0's `rows × n` activations
/// are never held whole (56 MB at a block pass of 218k points). The chunks start at multiples
/// of 64 rows, as [`dense_par`]'s do, so the result is the same bits.
fn dense_cat_relu_then(isa: Isa, d: &Dense, then: Option<&Dense>, rows: usize, fill: impl Fn(usize, &mut [f32]) + Sync) -> Vec<f32> {
    let (k, n) = d.dims();
    let out_cols = then.map_or(n, |t| t.dims().1);
    let mut y = zeros_par(rows * out_cols);
    y.par_chunks_mut(64 * out_cols).enumerate().for_each_init(
        || (Vec::new(), Vec::new()),
        |(buf, mid), (ci, yc)| {
            let nr = yc.len() / out_cols;
            buf.clear();
            buf.resize(nr * k, 0.0);
            for (r, row) in buf.chunks_exact_mut(k).enumerate() {
                fill(ci * 64 + r, row);
            }
            match then {
                None => isa.dense(d, buf, nr, true, yc),
                Some(t) => {
                    mid.clear();
                    mid.resize(nr * n, 0.0);
                    isa.dense(d, buf, nr, true, mid);
                    isa.dense(t, mid, nr, false, yc);
                }
            }
        },
    );
    y
}

/// The input row `i` of an up-sampling layer: the coarse level's features `x` (`c` wide) at the
/// point's parent `up[i]`, then its own skip features (`cs` wide).
fn up_row(x: &[f32], c: usize, skip: &[f32], cs: usize, up: &[u32], i: usize, row: &mut [f32]) {
    let u = up[i] as usize;
    row[..c].copy_from_slice(&x[u * c..(u + 1) * c]);
    row[c..].copy_from_slice(&skip[i * cs..(i + 1) * cs]);
}

/// Bottleneck residual block (reference §1.2).
struct Res {
    cv0: Dense,
    conv: Conv,
    cv2: Dense,
    short: Option<Dense>,
}

impl Res {
    fn new(r: &ResBlock) -> Res {
        Res {
            cv0: Dense::from_linear(&r.cv0, Some(&r.bn0)),
            conv: Conv::new(&r.conv, &r.bn1),
            cv2: Dense::from_linear(&r.cv2, Some(&r.bn2)),
            short: r.shortcut.as_ref().map(|l| Dense::from_linear(l, r.bn_short.as_ref())),
        }
    }

    fn forward(&self, isa: Isa, x: &[f32], nb: &Nbhd<'_>, downsample: bool, ws: &mut Workspace) -> Vec<f32> {
        let Nbhd { src, support, idx, k } = *nb;
        let nsrc = src.len();
        // The ReLUs run inside the kernels (the same `max`, on the same values) and the
        // shortcut below in parallel chunks: on the calling thread these element loops ran
        // with the other core idle (370 of the 1M block's 32,219 two-core 2 ms bins, `perf
        // record -a`, session 31).
        let h0 = dense_par(isa, &self.cv0, x, nsrc, true);
        let h = self.conv.forward(isa, &h0, nb, ws);
        // Freed as soon as they are read: at level 0 of a block's pass each is megabytes.
        drop(h0);
        let mut out = dense_par(isa, &self.cv2, &h, support.len(), false);
        drop(h);
        let cout = self.cv2.dims().1;
        let projected;
        let s: &[f32] = match &self.short {
            Some(d) => {
                projected = dense_par(isa, d, x, nsrc, false);
                &projected
            }
            None => x,
        };
        let chunk = CHUNK * cout;
        if downsample {
            out.par_chunks_mut(chunk).enumerate().for_each_init(Vec::new, |mx, (ci, oc)| {
                for (r, o) in oc.chunks_exact_mut(cout).enumerate() {
                    let i = ci * CHUNK + r;
                    mx.clear();
                    mx.resize(cout, f32::NEG_INFINITY);
                    for j in 0..k {
                        let row = &s[idx[i * k + j] as usize * cout..][..cout];
                        for (m, &v) in mx.iter_mut().zip(row) {
                            *m = m.max(v);
                        }
                    }
                    for (v, &m) in o.iter_mut().zip(mx.iter()) {
                        *v = (*v + m).max(0.0);
                    }
                }
            });
        } else {
            out.par_chunks_mut(chunk).zip(s.par_chunks(chunk)).for_each(|(oc, sc)| {
                for (v, sv) in oc.iter_mut().zip(sc) {
                    *v = (*v + sv).max(0.0);
                }
            });
        }
        out
    }
}

/// The encoder's weights, folded for CPU inference.
pub struct FusedEncoder {
    latent: usize,
    cv0: Conv,
    res_same0: Res,
    res_down: Vec<Res>,
    res_same: Vec<Res>,
    cv5: Dense,
    up: Vec<Dense>,
    fcout: Dense,
    portable: bool,
}

impl FusedEncoder {
    /// Copies and folds the encoder of `net` (inference statistics).
    pub fn new(net: &PpsurfNet, cfg: &NetConfig) -> FusedEncoder {
        let net = net.clone().valid();
        let e: &Encoder = &net.encoder;
        FusedEncoder {
            latent: cfg.latent,
            cv0: Conv::new(&e.cv0, &e.bn0),
            res_same0: Res::new(&e.res_same0),
            res_down: e.res_down.iter().map(Res::new).collect(),
            res_same: e.res_same.iter().map(Res::new).collect(),
            cv5: Dense::from_linear(&e.cv5, Some(&e.bn5)),
            up: e.up.iter().zip(&e.up_bn).map(|(l, b)| Dense::from_linear(l, Some(b))).collect(),
            fcout: Dense::from_linear(&e.fcout, None),
            portable: false,
        }
    }

    /// Uses the portable kernels (tests compare them with the SIMD ones).
    pub fn force_portable(&mut self, portable: bool) {
        self.portable = portable;
    }

    /// Latents `[N0 × latent]` of one prepared input (the rows follow level 0's order).
    pub fn forward(&self, prep: &EncoderPrep) -> Vec<f32> {
        self.forward_in(prep, &mut Workspace::default())
    }

    /// [`FusedEncoder::forward`] with the convolutions' row buffers kept in `ws`, so that the
    /// passes of one encode reuse their pages instead of faulting fresh ones in per conv.
    pub fn forward_in(&self, prep: &EncoderPrep, ws: &mut Workspace) -> Vec<f32> {
        let mut out = Vec::with_capacity(prep.levels[0].len() * self.latent);
        self.forward_each(prep, ws, |_, rows| out.extend_from_slice(rows));
        out
    }

    /// [`FusedEncoder::forward_in`] handing the latents to `sink(first_row, rows)` in order, a
    /// slab of [`SLAB`] rows at a time, instead of returning `[N0 × latent]`: a block's pass of
    /// 218k points would hold 56 MB of latents only to add them into the block's sums. The
    /// slabs are whole 64-row chunks, so the rows are the same bits as [`FusedEncoder::forward`].
    pub fn forward_each(&self, prep: &EncoderPrep, ws: &mut Workspace, mut sink: impl FnMut(usize, &[f32])) {
        let isa = if self.portable { Isa::Portable } else { Isa::detect() };
        let lv = &prep.levels;
        let k = |l: usize| prep.same[l].len() / lv[l].len().max(1);
        let p0 = &lv[0];
        let ones = vec![1f32; p0.len() * 3];
        let same = |l: usize| Nbhd { src: &lv[l], support: &lv[l], idx: &prep.same[l], k: k(l) };
        let x0 = self.cv0.forward(isa, &ones, &same(0), ws);
        let mut skips = vec![self.res_same0.forward(isa, &x0, &same(0), false, ws)];
        drop((x0, ones));
        for l in 1..lv.len() {
            let kd = prep.down[l - 1].len() / lv[l].len().max(1);
            let down = Nbhd { src: &lv[l - 1], support: &lv[l], idx: &prep.down[l - 1], k: kd };
            let x = self.res_down[l - 1].forward(isa, &skips[l - 1], &down, true, ws);
            let x = self.res_same[l - 1].forward(isa, &x, &same(l), false, ws);
            skips.push(x);
        }
        let top = skips.pop().expect("levels >= 1");
        let ct = self.cv5.dims().1;
        let nt = top.len() / ct;
        let mut gmax = vec![f32::NEG_INFINITY; ct];
        for row in top.chunks_exact(ct) {
            for (g, &v) in gmax.iter_mut().zip(row) {
                *g = g.max(v);
            }
        }
        let mut x = dense_cat_relu(isa, &self.cv5, nt, |i, row| {
            row[..ct].copy_from_slice(&top[i * ct..(i + 1) * ct]);
            row[ct..].copy_from_slice(&gmax);
        });
        drop(top);
        if lv.len() == 1 {
            let out = dense_par(isa, &self.fcout, &x, p0.len(), false);
            sink(0, &out);
            return;
        }
        for (step, l) in (1..lv.len() - 1).rev().enumerate() {
            let c = x.len() / lv[l + 1].len().max(1);
            // Each skip is used once, on the way up: freed as soon as its level is done.
            let skip = skips.pop().expect("one skip per level below the top");
            let cs = skip.len() / lv[l].len().max(1);
            let up = &prep.up[l];
            x = dense_cat_relu(isa, &self.up[step], lv[l].len(), |i, row| up_row(&x, c, &skip, cs, up, i, row));
        }
        // Level 0: the last up-sampling layer and `fcout`, one slab at a time.
        let step = lv.len() - 2;
        let c = x.len() / lv[1].len().max(1);
        let skip = skips.pop().expect("one skip per level below the top");
        let cs = skip.len() / p0.len().max(1);
        let up = &prep.up[0];
        for s0 in (0..p0.len()).step_by(SLAB) {
            let n = SLAB.min(p0.len() - s0);
            let out = dense_cat_relu_then(isa, &self.up[step], Some(&self.fcout), n, |i, row| up_row(&x, c, &skip, cs, up, s0 + i, row));
            debug_assert_eq!(out.len(), n * self.latent);
            sink(s0, &out);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The formula before the vectorisable rewrite (clamp, saturating cast).
    fn exp_fast_clamped(x: f32) -> f32 {
        const MAGIC: f32 = 12_582_912.0;
        let t = x.clamp(-87.0, 88.0) * std::f32::consts::LOG2_E;
        let n = (t + MAGIC) - MAGIC;
        let f = t - n;
        let p = 1.0
            + f * (std::f32::consts::LN_2
                + f * (0.240_226_5 + f * (0.055_504_11 + f * (0.009_618_129 + f * (0.001_333_355_8 + f * 0.000_154_035_3)))));
        p * f32::from_bits(((n as i32 + 127) << 23) as u32)
    }

    #[test]
    fn exp_fast_keeps_the_clamped_formulas_bits() {
        // Every f32 in [-100, 100] at a stride of 97 bit patterns, plus the clamp's ends and
        // the infinities.
        let mut checked = 0;
        for bits in (0..=100f32.to_bits()).step_by(97) {
            for x in [f32::from_bits(bits), -f32::from_bits(bits)] {
                assert_eq!(exp_fast::<false>(x).to_bits(), exp_fast_clamped(x).to_bits(), "x = {x:e}");
                checked += 1;
            }
        }
        for x in [-87.0, 88.0, -87.000_01, 88.000_01, f32::INFINITY, f32::NEG_INFINITY, f32::MAX, f32::MIN] {
            assert_eq!(exp_fast::<false>(x).to_bits(), exp_fast_clamped(x).to_bits(), "x = {x:e}");
        }
        assert!(checked > 20_000_000);
        // Both forms (fused multiply-adds round once per step) to the same accuracy.
        let rel = |e: f32, x: f32| ((e as f64 - (x as f64).exp()) / (x as f64).exp()).abs();
        for x in [-20.0f32, -1.5, -0.3, 0.0, 0.7, 3.0, 15.0] {
            assert!(rel(exp_fast::<false>(x), x) < 1e-6 && rel(exp_fast::<true>(x), x) < 1e-6, "x = {x}");
        }
        for x in [f32::INFINITY, f32::NEG_INFINITY, f32::MAX, f32::MIN] {
            let (a, b) = (exp_fast::<true>(x) as f64, exp_fast_clamped(x) as f64);
            assert!(((a - b) / b).abs() < 1e-6, "x = {x:e}: {a:e} against {b:e}");
        }
    }

    #[test]
    fn sixteen_channel_moments_are_the_general_loops_bits() {
        let mut r = super::super::knn::Rng(5);
        for rows in [0usize, 1, 63, 1024] {
            let v: Vec<f32> = (0..rows * 16).map(|_| (r.normal() * 3.1) as f32).collect();
            let want = moments_general(&v, 16);
            let got = moments(Isa::detect(), &v, 16);
            assert_eq!(want.len(), got.len());
            assert!(want.iter().zip(&got).all(|(a, b)| a.to_bits() == b.to_bits()), "{rows} rows");
        }
    }

    #[test]
    fn sixteen_point_mix_is_the_general_loops_bits() {
        let mut r = super::super::knn::Rng(7);
        let mut v = |n: usize, s: f64| -> Vec<f32> { (0..n).map(|_| (r.normal() * s) as f32).collect() };
        let (wa, wg) = (Dense::new(16, 16, v(256, 0.3), v(16, 0.1)), Dense::new(16, 16, v(256, 0.3), v(16, 0.1)));
        let (scale, shift) = (v(16, 1.0), v(16, 0.5));
        // One scratch for all the cases, larger ones first: stale values must not leak in.
        let mut scratch = MixScratch::default();
        let mut tmp = Vec::new();
        for (n, k) in [(64usize, 16usize), (1, 1), (3, 16), (5, 7)] {
            let a = v(n * k * 16, 2.0);
            // Weights ≥ 0 as the distance weights are, with exact zeros and ties among them.
            let w: Vec<f32> = v(n * k, 1.0).iter().map(|x| (x.abs() * 4.0).floor() / 4.0).collect();
            let mix = Mix { k, ks: 16, scale: &scale, shift: &shift, wa: &wa, wg: &wg };
            for isa in [Isa::detect(), Isa::Portable] {
                let (mut a1, mut a2) = (a.clone(), a.clone());
                let (mut o1, mut o2) = (vec![0f32; n * k * 16], vec![0f32; n * k * 16]);
                activate_and_mix(isa, &mix, &mut a1, &w, n, &mut o1, &mut scratch);
                // The kernels use fused multiply-adds exactly where the CPU has them.
                match isa {
                    Isa::Portable => activate_and_mix_general::<false>(isa, &mix, &mut a2, &w, n, &mut o2),
                    _ => activate_and_mix_general::<true>(isa, &mix, &mut a2, &w, n, &mut o2),
                }
                // Written over its input, through a scratch that held larger rows before.
                let mut a3 = a.clone();
                activate_and_mix_over(isa, &mix, &mut a3, &mut tmp, &w, n, &mut scratch);
                let bits = |x: &[f32]| x.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&a1), bits(&a2), "{n} x {k}: activations");
                assert_eq!(bits(&o1), bits(&o2), "{n} x {k}: mixed rows");
                assert_eq!(bits(&a3), bits(&o1), "{n} x {k}: mixed rows over their input");
            }
        }
    }
}
