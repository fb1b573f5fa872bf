//! The PPSurf network in burn (reference/ppsurf.md §1): FKAConv U-Net encoder with the global-max
//! fusion, attention-interpolation decoder, attention-PointNet local branch, sum merge, MLP head.
//!
//! Layout is point-major, channels last: a cloud is `[B, N, C]`, so `Linear` acts on the last
//! dimension and BatchNorm sees `[B·N, C]` (the reference's BatchNorm1d over B and N). Neighbour
//! indices are flattened global row indices (`b·N + i`) as `Tensor<1, Int>`, gathered with
//! `select`. Class 1 of the 2 logits is "inside".

use burn::module::{Module, Param, ParamId, RunningState};
use burn::nn::{BatchNorm, BatchNormConfig, Dropout, DropoutConfig, Linear, LinearConfig};
use burn::tensor::activation::{relu, sigmoid, silu, softmax};
use burn::tensor::{Device, Int, Tensor};
use serde::{Deserialize, Serialize};

/// Sizes of one profile.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NetConfig {
    /// Encoder width at level 0 (×2 per level).
    pub hidden: usize,
    /// Encoder levels (level 0 plus downsampled ones).
    pub levels: usize,
    /// Latent size (also the local feature size: the branches are summed).
    pub latent: usize,
    /// Neighbours of an FKAConv kernel.
    pub k_conv: usize,
    /// FKAConv kernel slots (16 in the paper).
    pub kernel_size: usize,
    /// Decoder neighbours.
    pub k_decoder: usize,
    /// Decoder attention heads (averaged).
    pub heads: usize,
    /// Local patch size.
    pub k_patch: usize,
    /// Local PointNet base width (64 in the paper).
    pub local_width: usize,
    /// Head dropout.
    pub dropout: f64,
    /// Points per encoder subsample.
    pub subsample: usize,
    /// Subsampling ratio per level.
    pub level_ratio: f64,
}

impl NetConfig {
    /// The published sizes.
    pub fn paper() -> NetConfig {
        NetConfig {
            hidden: 64,
            levels: 5,
            latent: 256,
            k_conv: 16,
            kernel_size: 16,
            k_decoder: 64,
            heads: 64,
            k_patch: 50,
            local_width: 64,
            dropout: 0.3,
            subsample: 10_000,
            level_ratio: 0.25,
        }
    }

    /// The CPU profile: narrower and with fewer neighbours, chosen by measured throughput.
    pub fn cpu() -> NetConfig {
        NetConfig {
            hidden: 16,
            levels: 4,
            latent: 64,
            k_conv: 16,
            kernel_size: 16,
            k_decoder: 32,
            heads: 16,
            k_patch: 32,
            local_width: 16,
            dropout: 0.3,
            subsample: 4_000,
            level_ratio: 0.25,
        }
    }

    /// A profile by name.
    pub fn by_name(name: &str) -> Option<NetConfig> {
        match name {
            "paper" => Some(NetConfig::paper()),
            "cpu" => Some(NetConfig::cpu()),
            // For tests of the training machinery only.
            "tiny" => Some(NetConfig {
                hidden: 8,
                levels: 3,
                latent: 16,
                k_conv: 8,
                k_decoder: 8,
                heads: 4,
                k_patch: 12,
                local_width: 8,
                subsample: 500,
                ..NetConfig::cpu()
            }),
            _ => None,
        }
    }

    /// Point counts per level for an input of `n` points.
    pub fn level_sizes(&self, n: usize) -> Vec<usize> {
        let mut v = vec![n];
        for _ in 1..self.levels {
            let prev = *v.last().unwrap_or(&n);
            v.push(((prev as f64 * self.level_ratio) as usize).max(1));
        }
        v
    }
}

fn linear(i: usize, o: usize, bias: bool, device: &Device) -> Linear {
    LinearConfig::new(i, o).with_bias(bias).init(device)
}

fn bn(c: usize, device: &Device) -> BatchNorm {
    let mut norm = BatchNormConfig::new(c).init(device);
    norm.running_mean = buffer(norm.running_mean.value());
    norm.running_var = buffer(norm.running_var.value());
    norm
}

std::thread_local! {
    /// The next buffer id; [`PpsurfNet::new`] starts it over (see [`NumberedIds`]).
    static BUFFER_IDS: std::cell::Cell<u64> = const { std::cell::Cell::new(BUFFER_ID_BASE) };
}
/// Buffer ids start here, apart from the parameters' (1, 2, ...).
const BUFFER_ID_BASE: u64 = 1 << 40;

/// A running state (a buffer: batch-norm statistics, FKAConv's radius) with the next numbered
/// id: burn's mappers cannot change a running state's id, so it is given at creation.
fn buffer(value: Tensor<1>) -> RunningState<Tensor<1>> {
    let id = BUFFER_IDS.with(|n| {
        n.set(n.get() + 1);
        n.get()
    });
    RunningState::with_id(ParamId::from(id), value)
}

/// BatchNorm over all points of `[B, N, C]`.
fn bn3(norm: &BatchNorm, x: Tensor<3>) -> Tensor<3> {
    let [b, n, c] = x.dims();
    norm.forward(x.reshape([b * n, c])).reshape([b, n, c])
}

/// Instance norm over (M, K) per sample and channel, affine.
#[derive(Module, Debug)]
pub struct InstanceNorm {
    pub(crate) gamma: Param<Tensor<1>>,
    pub(crate) beta: Param<Tensor<1>>,
}

impl InstanceNorm {
    fn new(c: usize, device: &Device) -> Self {
        InstanceNorm { gamma: Param::from_tensor(Tensor::ones([c], device)), beta: Param::from_tensor(Tensor::zeros([c], device)) }
    }

    /// `x`: `[B, M, K, C]`.
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let [b, m, k, c] = x.dims();
        if k <= 1 {
            return x;
        }
        let flat = x.reshape([b, m * k, c]);
        let mean = flat.clone().mean_dim(1);
        let centred = flat - mean;
        let var = centred.clone().square().mean_dim(1);
        let y = centred / (var + 1e-5).sqrt();
        let y = y * self.gamma.val().reshape([1, 1, c]) + self.beta.val().reshape([1, 1, c]);
        y.reshape([b, m, k, c])
    }
}

/// Neighbourhood of a convolution: support points and the flattened global neighbour rows.
#[derive(Debug, Clone)]
pub struct Neigh {
    /// Support positions `[B, M, 3]`.
    pub support: Tensor<3>,
    /// Neighbour rows into the flattened source `[B·Nsrc]`, length `B·M·K`.
    pub idx: Tensor<1, Int>,
    /// K.
    pub k: usize,
}

/// One FKAConv point convolution (reference §1.1).
#[derive(Module, Debug)]
pub struct FkaConv {
    pub(crate) fc1: Linear,
    pub(crate) fc2: Linear,
    pub(crate) fc3: Linear,
    pub(crate) in1: InstanceNorm,
    pub(crate) in2: InstanceNorm,
    pub(crate) alpha: Param<Tensor<1>>,
    pub(crate) beta: Param<Tensor<1>>,
    pub(crate) cv: Linear,
    pub(crate) norm_radius: RunningState<Tensor<1>>,
    pub(crate) kernel: usize,
}

impl FkaConv {
    fn new(cin: usize, cout: usize, kernel: usize, device: &Device) -> Self {
        FkaConv {
            fc1: linear(3, kernel, false, device),
            fc2: linear(2 * kernel, kernel, false, device),
            fc3: linear(2 * kernel, kernel, false, device),
            in1: InstanceNorm::new(kernel, device),
            in2: InstanceNorm::new(kernel, device),
            alpha: Param::from_tensor(Tensor::ones([1], device)),
            beta: Param::from_tensor(Tensor::ones([1], device)),
            cv: linear(cin * kernel, cout, false, device),
            norm_radius: buffer(Tensor::ones([1], device)),
            kernel,
        }
    }

    /// # Shapes
    /// - `x`: `[B, Nsrc, Cin]`, `src`: `[B, Nsrc, 3]` → `[B, M, Cout]`
    fn forward(&self, x: Tensor<3>, src: Tensor<3>, nb: &Neigh) -> Tensor<3> {
        let [b, nsrc, cin] = x.dims();
        let [_, m, _] = nb.support.dims();
        let k = nb.k;
        let ks = self.kernel;
        let pts = src.reshape([b * nsrc, 3]).select(0, nb.idx.clone()).reshape([b, m, k, 3]);
        let local = pts - nb.support.clone().reshape([b, m, 1, 3]); // [B, M, K, 3]
        let dist = local.clone().square().sum_dim(3).sqrt().detach(); // [B, M, K, 1]
        let training = x.device().is_autodiff();
        let radius = if training {
            let batch_r = dist.clone().max_dim(2).mean().reshape([1]);
            let r = self.norm_radius.value_sync().mul_scalar(0.9) + batch_r.mul_scalar(0.1);
            self.norm_radius.update(r.clone().detach());
            r.detach()
        } else {
            self.norm_radius.value()
        };
        let local = local / radius.reshape([1, 1, 1, 1]);
        let w = sigmoid(dist * self.alpha.val().reshape([1, 1, 1, 1]).neg() + self.beta.val().reshape([1, 1, 1, 1]));
        let wsum = w.clone().sum_dim(2); // [B, M, 1, 1]
        let zero = wsum.clone().equal_elem(0.0).float();
        let w = w / (wsum + zero + 1e-6) * (k as f64); // [B, M, K, 1]
        let a = silu(self.in1.forward(self.fc1.forward(local))); // [B, M, K, ks]
        let g1 = (a.clone() * w.clone()).max_dim(2).expand([b, m, k, ks]);
        let a = Tensor::cat(vec![a, g1], 3);
        let a = silu(self.in2.forward(self.fc2.forward(a)));
        let g2 = (a.clone() * w.clone()).max_dim(2).expand([b, m, k, ks]);
        let a = Tensor::cat(vec![a, g2], 3);
        let kern = silu(self.fc3.forward(a)) * w; // [B, M, K, ks]
        let feats = x.reshape([b * nsrc, cin]).select(0, nb.idx.clone()).reshape([b * m, k, cin]);
        let out = feats.swap_dims(1, 2).matmul(kern.reshape([b * m, k, ks])); // [B·M, Cin, ks]
        self.cv.forward(out.reshape([b, m, cin * ks]))
    }
}

/// Bottleneck residual block with an FKAConv in the middle (reference §1.2).
#[derive(Module, Debug)]
pub struct ResBlock {
    pub(crate) cv0: Linear,
    pub(crate) bn0: BatchNorm,
    pub(crate) conv: FkaConv,
    pub(crate) bn1: BatchNorm,
    pub(crate) cv2: Linear,
    pub(crate) bn2: BatchNorm,
    pub(crate) shortcut: Option<Linear>,
    pub(crate) bn_short: Option<BatchNorm>,
}

impl ResBlock {
    fn new(cin: usize, cout: usize, kernel: usize, device: &Device) -> Self {
        let mid = cin / 2;
        let (shortcut, bn_short) = if cin != cout { (Some(linear(cin, cout, true, device)), Some(bn(cout, device))) } else { (None, None) };
        ResBlock {
            cv0: linear(cin, mid, true, device),
            bn0: bn(mid, device),
            conv: FkaConv::new(mid, mid, kernel, device),
            bn1: bn(mid, device),
            cv2: linear(mid, cout, true, device),
            bn2: bn(cout, device),
            shortcut,
            bn_short,
        }
    }

    /// `downsample`: the support differs from the source (shortcut max-pooled over `nb`).
    fn forward(&self, x: Tensor<3>, src: Tensor<3>, nb: &Neigh, downsample: bool) -> Tensor<3> {
        let [b, nsrc, _] = x.dims();
        let [_, m, _] = nb.support.dims();
        let h = relu(bn3(&self.bn0, self.cv0.forward(x.clone())));
        let h = relu(bn3(&self.bn1, self.conv.forward(h, src, nb)));
        let h = bn3(&self.bn2, self.cv2.forward(h));
        let mut s = x;
        if let (Some(l), Some(n)) = (&self.shortcut, &self.bn_short) {
            s = bn3(n, l.forward(s));
        }
        if downsample {
            let c = s.dims()[2];
            s = s.reshape([b * nsrc, c]).select(0, nb.idx.clone()).reshape([b, m, nb.k, c]).max_dim(2).reshape([b, m, c]);
        }
        relu(h + s)
    }
}

/// Level structure of one encoder input (all shapes of a batch share the sizes).
#[derive(Debug, Clone)]
pub struct EncoderInput {
    /// Positions per level `[B, N_l, 3]`.
    pub points: Vec<Tensor<3>>,
    /// Same-level neighbourhoods per level.
    pub same: Vec<Neigh>,
    /// Downsampling neighbourhoods level l-1 → l (index l-1).
    pub down: Vec<Neigh>,
    /// Nearest coarse point of each fine point, level l → l-1 (index l-1), flattened rows.
    pub up: Vec<Tensor<1, Int>>,
}

/// The FKAConv U-Net encoder (reference §1.3), with the global-max fusion enabled.
#[derive(Module, Debug)]
pub struct Encoder {
    pub(crate) cv0: FkaConv,
    pub(crate) bn0: BatchNorm,
    pub(crate) res_same0: ResBlock,
    pub(crate) res_down: Vec<ResBlock>,
    pub(crate) res_same: Vec<ResBlock>,
    pub(crate) cv5: Linear,
    pub(crate) bn5: BatchNorm,
    pub(crate) up: Vec<Linear>,
    pub(crate) up_bn: Vec<BatchNorm>,
    pub(crate) fcout: Linear,
}

impl Encoder {
    fn new(cfg: &NetConfig, device: &Device) -> Self {
        let w: Vec<usize> = (0..cfg.levels).map(|l| cfg.hidden << l).collect();
        let ks = cfg.kernel_size;
        let last = *w.last().expect("at least one level");
        Encoder {
            cv0: FkaConv::new(3, w[0], ks, device),
            bn0: bn(w[0], device),
            res_same0: ResBlock::new(w[0], w[0], ks, device),
            res_down: (1..cfg.levels).map(|l| ResBlock::new(w[l - 1], w[l], ks, device)).collect(),
            res_same: (1..cfg.levels).map(|l| ResBlock::new(w[l], w[l], ks, device)).collect(),
            cv5: linear(2 * last, last, true, device),
            bn5: bn(last, device),
            // Up step to level l (l = levels-2 .. 0): cat(w[l+1], w[l]) → w[l]; stored from the
            // coarsest step down, as the reference names them cv3d, cv2d, cv1d, cv0d.
            up: (0..cfg.levels - 1).rev().map(|l| linear(w[l + 1] + w[l], w[l], true, device)).collect(),
            up_bn: (0..cfg.levels - 1).rev().map(|l| bn(w[l], device)).collect(),
            fcout: linear(w[0], cfg.latent, true, device),
        }
    }

    /// Latents `[B, N0, latent]`.
    pub fn forward(&self, inp: &EncoderInput) -> Tensor<3> {
        let p0 = inp.points[0].clone();
        let [b, n0, _] = p0.dims();
        let ones = Tensor::<3>::ones([b, n0, 3], &p0.device());
        let x0 = relu(bn3(&self.bn0, self.cv0.forward(ones, p0.clone(), &inp.same[0])));
        let mut skips = vec![self.res_same0.forward(x0, p0, &inp.same[0], false)];
        for l in 1..inp.points.len() {
            let prev = skips[l - 1].clone();
            let x = self.res_down[l - 1].forward(prev, inp.points[l - 1].clone(), &inp.down[l - 1], true);
            let x = self.res_same[l - 1].forward(x, inp.points[l].clone(), &inp.same[l], false);
            skips.push(x);
        }
        let top = skips.pop().expect("levels >= 1");
        let [_, nt, ct] = top.dims();
        let gmax = top.clone().max_dim(1).expand([b, nt, ct]);
        let mut x = relu(bn3(&self.bn5, self.cv5.forward(Tensor::cat(vec![top, gmax], 2))));
        for (step, l) in (0..inp.points.len() - 1).rev().enumerate() {
            let [_, nc, c] = x.dims();
            let nf = inp.points[l].dims()[1];
            let upx = x.reshape([b * nc, c]).select(0, inp.up[l].clone()).reshape([b, nf, c]);
            let cat = Tensor::cat(vec![upx, skips[l].clone()], 2);
            x = relu(bn3(&self.up_bn[step], self.up[step].forward(cat)));
        }
        self.fcout.forward(x)
    }
}

/// Attention interpolation from the k nearest encoded points (reference §1.4).
#[derive(Module, Debug)]
pub struct Decoder {
    /// First layer; linear in cat(z, x − p), so inference can precompute `W_z·z + b` per point.
    pub fc1: Linear,
    pub(crate) fc2: Linear,
    pub(crate) fc3: Linear,
    pub(crate) fc_query: Linear,
    /// Value projection; linear, so inference applies it once to the weighted sum.
    pub fc_value: Linear,
    pub(crate) fc8: Linear,
    pub(crate) heads: usize,
}

impl Decoder {
    fn new(cfg: &NetConfig, device: &Device) -> Self {
        let l = cfg.latent;
        Decoder {
            fc1: linear(l + 3, l, true, device),
            fc2: linear(l, l, true, device),
            fc3: linear(l, l, true, device),
            fc_query: linear(l, cfg.heads, true, device),
            fc_value: linear(l, l, true, device),
            fc8: linear(l, l, true, device),
            heads: cfg.heads,
        }
    }

    /// # Shapes
    /// - `first`: fc1 output before ReLU `[Q, K, L]` → global feature `[Q, L]`
    pub fn forward_from_first(&self, first: Tensor<3>) -> Tensor<2> {
        let h = relu(self.fc3.forward(relu(self.fc2.forward(relu(first)))));
        let [q, _, _] = h.dims();
        let w = softmax(self.fc_query.forward(h.clone()), 1).mean_dim(2); // [Q, K, 1]
        let pooled = (h * w).sum_dim(1); // Σ w_j h_j: [Q, 1, L]
        let l = pooled.dims()[2];
        let v = self.fc_value.forward(pooled.reshape([q, l]));
        self.fc8.forward(v)
    }

    /// # Shapes
    /// - `z`: neighbour latents `[Q, K, L]`, `offset`: query − neighbour `[Q, K, 3]` → `[Q, L]`
    pub fn forward(&self, z: Tensor<3>, offset: Tensor<3>) -> Tensor<2> {
        self.forward_from_first(self.fc1.forward(Tensor::cat(vec![z, offset], 2)))
    }

    /// Heads (for reports).
    pub fn heads(&self) -> usize {
        self.heads
    }
}

/// The local PointNet with feature transform and attention pooling (reference §1.5).
#[derive(Module, Debug)]
pub struct LocalNet {
    pub(crate) conv0a: Linear,
    pub(crate) bn0a: BatchNorm,
    pub(crate) conv0b: Linear,
    pub(crate) bn0b: BatchNorm,
    pub(crate) stn_c: Vec<Linear>,
    pub(crate) stn_cbn: Vec<BatchNorm>,
    pub(crate) stn_f1: Linear,
    pub(crate) stn_f1bn: BatchNorm,
    pub(crate) stn_f2: Linear,
    pub(crate) stn_f2bn: BatchNorm,
    pub(crate) stn_f3: Linear,
    pub(crate) conv1: Linear,
    pub(crate) bn1: BatchNorm,
    pub(crate) conv2: Linear,
    pub(crate) bn2: BatchNorm,
    pub(crate) conv3: Linear,
    pub(crate) bn3: BatchNorm,
    pub(crate) att_query: Linear,
    pub(crate) att_value: Linear,
    pub(crate) width: usize,
}

impl LocalNet {
    fn new(cfg: &NetConfig, device: &Device) -> Self {
        let w = cfg.local_width;
        let l = cfg.latent;
        LocalNet {
            conv0a: linear(3, w, true, device),
            bn0a: bn(w, device),
            conv0b: linear(w, w, true, device),
            bn0b: bn(w, device),
            stn_c: vec![linear(w, w, true, device), linear(w, 2 * w, true, device), linear(2 * w, 4 * w, true, device)],
            stn_cbn: vec![bn(w, device), bn(2 * w, device), bn(4 * w, device)],
            stn_f1: linear(4 * w, 2 * w, true, device),
            stn_f1bn: bn(2 * w, device),
            stn_f2: linear(2 * w, w, true, device),
            stn_f2bn: bn(w, device),
            stn_f3: linear(w, w * w, true, device),
            conv1: linear(w, w, true, device),
            bn1: bn(w, device),
            conv2: linear(w, 2 * w, true, device),
            bn2: bn(2 * w, device),
            conv3: linear(2 * w, l, true, device),
            bn3: bn(l, device),
            att_query: linear(l, 1, true, device),
            att_value: linear(l, l, true, device),
            width: w,
        }
    }

    /// # Shapes
    /// - `patch`: normalised patch `[Q, P, 3]` → local feature `[Q, L]`
    pub fn forward(&self, patch: Tensor<3>) -> Tensor<2> {
        let [q, _, _] = patch.dims();
        let w = self.width;
        let x = relu(bn3(&self.bn0a, self.conv0a.forward(patch)));
        let x = relu(bn3(&self.bn0b, self.conv0b.forward(x)));
        let mut t = x.clone();
        for (c, n) in self.stn_c.iter().zip(&self.stn_cbn) {
            t = relu(bn3(n, c.forward(t)));
        }
        let c4 = t.dims()[2];
        let t = t.max_dim(1).reshape([q, c4]);
        let t = relu(self.stn_f1bn.forward(self.stn_f1.forward(t)));
        let t = relu(self.stn_f2bn.forward(self.stn_f2.forward(t)));
        let eye = Tensor::<2>::eye(w, &x.device()).reshape([1, w * w]);
        let trans = (self.stn_f3.forward(t) + eye).reshape([q, w, w]);
        let x = x.matmul(trans); // [Q, P, w]
        let x = relu(bn3(&self.bn1, self.conv1.forward(x)));
        let x = relu(bn3(&self.bn2, self.conv2.forward(x)));
        let x = bn3(&self.bn3, self.conv3.forward(x)); // no ReLU
        let score = softmax(self.att_query.forward(x.clone()), 1); // [Q, P, 1]
        let v = self.att_value.forward(x); // [Q, P, L]
        let l = v.dims()[2];
        (v * score).sum_dim(1).reshape([q, l])
    }
}

/// The final MLP f_o.
#[derive(Module, Debug)]
pub struct Head {
    pub(crate) fc: Vec<Linear>,
    pub(crate) bn: Vec<BatchNorm>,
    pub(crate) out: Linear,
    pub(crate) dropout: Dropout,
}

impl Head {
    fn new(cfg: &NetConfig, device: &Device) -> Self {
        let l = cfg.latent;
        Head {
            fc: vec![linear(l, l, true, device), linear(l, l, true, device)],
            bn: vec![bn(l, device), bn(l, device)],
            out: linear(l, 2, true, device),
            dropout: DropoutConfig::new(cfg.dropout).init(),
        }
    }

    /// `[Q, L]` → logits `[Q, 2]`.
    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        let mut x = x;
        for (f, n) in self.fc.iter().zip(&self.bn) {
            x = self.dropout.forward(relu(n.forward(f.forward(x))));
        }
        self.out.forward(x)
    }
}

/// The whole network.
#[derive(Module, Debug)]
pub struct PpsurfNet {
    /// Global encoder.
    pub encoder: Encoder,
    /// Global decoder.
    pub decoder: Decoder,
    /// Local branch.
    pub local: LocalNet,
    /// Head.
    pub head: Head,
}

/// Parameter counts per branch.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct ParamCounts {
    /// Encoder.
    pub encoder: usize,
    /// Decoder.
    pub decoder: usize,
    /// Local branch.
    pub local: usize,
    /// Head.
    pub head: usize,
    /// Total.
    pub total: usize,
}

impl PpsurfNet {
    /// A freshly initialised network, its parameters numbered in module order.
    pub fn new(cfg: &NetConfig, device: &Device) -> Self {
        BUFFER_IDS.with(|n| n.set(BUFFER_ID_BASE));
        PpsurfNet {
            encoder: Encoder::new(cfg, device),
            decoder: Decoder::new(cfg, device),
            local: LocalNet::new(cfg, device),
            head: Head::new(cfg, device),
        }
        .map(&mut NumberedIds(0))
    }

    /// Trainable parameters per branch, counted from the modules.
    pub fn param_counts(&self) -> ParamCounts {
        let (e, d, l, h) = (trainable(&self.encoder), trainable(&self.decoder), trainable(&self.local), trainable(&self.head));
        ParamCounts { encoder: e, decoder: d, local: l, head: h, total: e + d + l + h }
    }

    /// Logits from the two branch features: `f_o(f_g + f_l)`.
    pub fn merge(&self, global: Tensor<2>, local: Tensor<2>) -> Tensor<2> {
        self.head.forward(global + local)
    }
}

/// Gives each parameter the next id in module order. burn draws every parameter's and buffer's
/// id at random and writes it into the weights record, so two runs with one seed wrote files
/// that differed in those ids alone; numbered (buffers by [`buffer`]), one seed gives one file,
/// byte for byte. The optimiser's state is keyed by these ids, so they are set once, at
/// creation (a loaded network takes its file's). Only the id changes: a lazily initialised
/// parameter stays so, and draws its values when and as it did.
struct NumberedIds(u64);

impl NumberedIds {
    fn next(&mut self) -> ParamId {
        self.0 += 1;
        ParamId::from(self.0)
    }
}

impl burn::module::ModuleMapper for NumberedIds {
    fn map_float<const D: usize>(&mut self, mut param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        param.id = self.next();
        param
    }
    fn map_int<const D: usize>(&mut self, mut param: Param<Tensor<D, Int>>) -> Param<Tensor<D, Int>> {
        param.id = self.next();
        param
    }
    fn map_bool<const D: usize>(&mut self, mut param: Param<Tensor<D, burn::tensor::Bool>>) -> Param<Tensor<D, burn::tensor::Bool>> {
        param.id = self.next();
        param
    }
}

/// Counts trainable parameters: every float parameter except running statistics (BatchNorm
/// means/variances and FKAConv radii are buffers, not optimiser targets).
pub fn trainable<M: Module>(m: &M) -> usize {
    struct Counter {
        path: Vec<String>,
        count: usize,
    }
    impl burn::module::ModuleVisitor for Counter {
        fn enter_module(&mut self, name: &str, _container: &str) {
            self.path.push(name.to_string());
        }
        fn exit_module(&mut self, _name: &str, _container: &str) {
            self.path.pop();
        }
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let buffer = self.path.last().is_some_and(|n| matches!(n.as_str(), "running_mean" | "running_var" | "norm_radius"));
            if !buffer {
                self.count += param.lazy_shape().num_elements();
            }
        }
    }
    let mut c = Counter { path: Vec::new(), count: 0 };
    m.visit(&mut c);
    c.count
}

/// Floating-point operations (multiply-adds count 2) of one occupancy query on the inference
/// path (decoder with the precomputed first layer, local branch, head), in MFLOP. The encoder
/// runs once per point, not per query, and is reported separately.
pub fn mflop_per_query(cfg: &NetConfig) -> f64 {
    let (l, h, w) = (cfg.latent as f64, cfg.heads as f64, cfg.local_width as f64);
    let (kd, p) = (cfg.k_decoder as f64, cfg.k_patch as f64);
    let dec_per_nb = 2.0 * 3.0 * l + 2.0 * 2.0 * l * l + 2.0 * l * h + 2.0 * l;
    let dec = kd * dec_per_nb + 2.0 * 2.0 * l * l;
    let local_per_pt =
        2.0 * (3.0 * w + w * w + (w * w + 2.0 * w * w + 8.0 * w * w) + w * w + 2.0 * w * w + 2.0 * w * l + l + l * l) + 2.0 * w * w;
    let local = p * local_per_pt + 2.0 * (8.0 * w * w + 2.0 * w * w + w * w * w);
    let head = 2.0 * (2.0 * l * l + 2.0 * l);
    (dec + local + head) / 1e6
}
