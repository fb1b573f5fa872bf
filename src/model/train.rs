//! One training step and batch evaluation: forward through both branches, cross-entropy on the
//! 2-class logits (class 1 = inside), AdamW.

use burn::module::Module;
use burn::nn::loss::CrossEntropyLossConfig;
use burn::optim::{AdamWConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Int, Tensor, TensorData};
use rayon::prelude::*;

use super::batch::{Sample, encoder_batch, prepare_training, query_batch};
use super::net::{NetConfig, PpsurfNet};

/// Which branches feed the head (ablations; the product uses both).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Branches {
    /// Global + local, summed (PPSurf).
    #[default]
    Both,
    /// Global only (POCO-like).
    GlobalOnly,
    /// Local only.
    LocalOnly,
}

/// Logits of a batch prepared as in training (decoder neighbours among the subsample).
pub fn forward_batch(model: &PpsurfNet, cfg: &NetConfig, samples: &[Sample], seeds: &[u64], device: &Device) -> Tensor<2> {
    forward_batch_with(model, cfg, samples, seeds, device, Branches::Both)
}

/// [`forward_batch`] with a choice of branches.
pub fn forward_batch_with(
    model: &PpsurfNet,
    cfg: &NetConfig,
    samples: &[Sample],
    seeds: &[u64],
    device: &Device,
    branches: Branches,
) -> Tensor<2> {
    let preps: Vec<_> = samples.par_iter().zip(seeds.par_iter()).map(|(s, &seed)| prepare_training(s, cfg, seed)).collect();
    let encs: Vec<_> = preps.iter().map(|p| &p.0).collect();
    let qs: Vec<_> = preps.iter().map(|p| &p.1).collect();
    let enc = encoder_batch(&encs, device);
    let n0 = encs[0].levels[0].len();
    let (dec_idx, dec_off, patches) = query_batch(&qs, n0, cfg, device);
    let latents = model.encoder.forward(&enc); // [B, N0, L]
    let [b, n, l] = latents.dims();
    let [nq, k, _] = dec_off.dims();
    let z = latents.reshape([b * n, l]).select(0, dec_idx).reshape([nq, k, l]);
    let global = model.decoder.forward(z, dec_off);
    let local = model.local.forward(patches);
    match branches {
        Branches::Both => model.merge(global, local),
        Branches::GlobalOnly => model.merge(global.clone(), global.zeros_like()),
        Branches::LocalOnly => model.merge(local.zeros_like(), local),
    }
}

/// Training state.
pub struct Trainer {
    /// The network (on the autodiff device).
    pub model: PpsurfNet,
    /// Optimiser state.
    pub optim: ModuleOptimizer,
    /// Sizes.
    pub cfg: NetConfig,
    /// Branches used (ablations).
    pub branches: Branches,
    /// Autodiff device.
    pub device: Device,
}

/// Loss and accuracy of a step.
#[derive(Debug, Clone, Copy)]
pub struct StepStats {
    /// Mean cross-entropy.
    pub loss: f32,
    /// Fraction of queries classified right.
    pub accuracy: f32,
}

/// The reference's AdamW settings (reference §2).
pub fn adamw() -> ModuleOptimizer {
    AdamWConfig::new().with_beta_1(0.9).with_beta_2(0.999).with_epsilon(1e-5).with_weight_decay(1e-2).init()
}

fn labels(samples: &[Sample], device: &Device) -> (Tensor<1, Int>, Vec<u8>) {
    let v: Vec<u8> = samples.iter().flat_map(|s| s.labels.iter().copied()).collect();
    let t: Vec<i64> = v.iter().map(|&l| l as i64).collect();
    let n = t.len();
    (Tensor::from_data(TensorData::new(t, [n]), device), v)
}

/// Accuracy of logits against labels.
pub fn accuracy(logits: &[f32], labels: &[u8]) -> f32 {
    let right = labels.iter().enumerate().filter(|&(i, &l)| u8::from(logits[2 * i + 1] > logits[2 * i]) == l).count();
    right as f32 / labels.len().max(1) as f32
}

impl Trainer {
    /// A new network and optimiser; `seed` fixes the initial weights.
    pub fn new(cfg: NetConfig, seed: u64) -> Trainer {
        let device = Device::flex().autodiff();
        device.seed(seed);
        let model = PpsurfNet::new(&cfg, &device);
        Trainer { model, optim: adamw(), cfg, device, branches: Branches::Both }
    }

    /// One optimiser step on `samples` (one seed per sample for its subsampling).
    pub fn step(&mut self, samples: &[Sample], seeds: &[u64], lr: f64) -> StepStats {
        let logits = forward_batch_with(&self.model, &self.cfg, samples, seeds, &self.device, self.branches);
        let (targets, lab) = labels(samples, &self.device);
        let loss = CrossEntropyLossConfig::new().init(&self.device).forward(logits.clone(), targets);
        let loss_value: f32 = loss.clone().into_data().try_to_vec::<f32>().map(|v| v[0]).unwrap_or(f32::NAN);
        let lg: Vec<f32> = logits.detach().into_data().try_to_vec::<f32>().unwrap_or_default();
        let grads = GradientsParams::from_grads(loss.backward(), &self.model);
        self.model = self.optim.step(lr, self.model.clone(), grads);
        StepStats { loss: loss_value, accuracy: accuracy(&lg, &lab) }
    }

    /// Accuracy of the current weights (inference mode) on samples.
    pub fn evaluate(&self, samples: &[Sample], seeds: &[u64]) -> f32 {
        let model = self.model.valid();
        let device = Device::flex();
        let logits = forward_batch_with(&model, &self.cfg, samples, seeds, &device, self.branches);
        let lg: Vec<f32> = logits.into_data().try_to_vec::<f32>().unwrap_or_default();
        let lab: Vec<u8> = samples.iter().flat_map(|s| s.labels.iter().copied()).collect();
        accuracy(&lg, &lab)
    }
}

/// The inference copy of a trained module.
pub fn inference_model(model: &PpsurfNet) -> PpsurfNet {
    model.valid().to_device(&Device::flex())
}

impl Trainer {
    /// Accuracy with training-mode statistics (batch norm on the batch), without a step.
    pub fn evaluate_train_mode(&self, samples: &[Sample], seeds: &[u64]) -> f32 {
        let logits = forward_batch_with(&self.model, &self.cfg, samples, seeds, &self.device, self.branches);
        let lg: Vec<f32> = logits.detach().into_data().try_to_vec::<f32>().unwrap_or_default();
        let lab: Vec<u8> = samples.iter().flat_map(|s| s.labels.iter().copied()).collect();
        accuracy(&lg, &lab)
    }
}

impl Trainer {
    /// Re-estimates the batch-norm running statistics for the current weights: forward passes in
    /// training mode without a step. Running means trail the weights by ~1/momentum steps, which
    /// matters after short runs (tests, fine-tuning) and costs only forward passes.
    pub fn calibrate_batch_norm(&mut self, samples: &[Sample], passes: u64) {
        for p in 0..passes {
            let seeds: Vec<u64> = (0..samples.len() as u64).map(|i| 1_000_000 + p * 1000 + i).collect();
            let _ = forward_batch_with(&self.model, &self.cfg, samples, &seeds, &self.device, self.branches);
        }
    }
}
