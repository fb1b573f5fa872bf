//! The encoder's SiLU loop with `exp_fast`'s polynomial in fused multiply-adds or in separate
//! multiplies and adds, as `x·σ(x)` or `x / (1 + e⁻ˣ)`: nanoseconds an element over 16k values,
//! one thread, best of 5 rounds (the loops `fused_encoder` runs on every neighbour row).
//!
//! `cargo run --release --example bench_silu`

use std::time::Instant;

use ppsurf_stream::model::fused::exp_fast;

#[inline(always)]
fn product<const FMA: bool>(x: f32) -> f32 {
    x * (1.0 / (1.0 + exp_fast::<FMA>(-x)))
}

#[inline(always)]
fn quotient<const FMA: bool>(x: f32) -> f32 {
    x / (1.0 + exp_fast::<FMA>(-x))
}

/// Best nanoseconds an element of `f` over `src` (200 sweeps a round); inlined into the caller,
/// so that the loop is compiled with the caller's target features.
#[inline(always)]
fn time(f: impl Fn(f32) -> f32, src: &[f32], dst: &mut [f32]) -> f64 {
    let mut best = f64::INFINITY;
    for _ in 0..5 {
        let t = Instant::now();
        for _ in 0..200 {
            for (d, &s) in dst.iter_mut().zip(src) {
                *d = f(s);
            }
            std::hint::black_box(&mut *dst);
        }
        best = best.min(t.elapsed().as_secs_f64() * 1e9 / (200.0 * src.len() as f64));
    }
    best
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn avx2(src: &[f32], dst: &mut [f32]) -> [f64; 4] {
    [time(product::<false>, src, dst), time(product::<true>, src, dst), time(quotient::<false>, src, dst), time(quotient::<true>, src, dst)]
}

fn main() {
    let src: Vec<f32> = (0..16_384).map(|i| ((i * 7919) % 2000) as f32 / 200.0 - 5.0).collect();
    let mut dst = vec![0f32; src.len()];
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        // SAFETY: the features were detected on this CPU.
        #[allow(unsafe_code)]
        let [p0, p1, q0, q1] = unsafe { avx2(&src, &mut dst) };
        println!("AVX2, ns an element: x*sigmoid(x) {p0:.3} (separate multiply-adds) / {p1:.3} (fused); x/(1+e^-x) {q0:.3} / {q1:.3}");
        return;
    }
    println!(
        "x*sigmoid(x) {:.3} ns an element; x/(1+e^-x) {:.3}",
        time(product::<false>, &src, &mut dst),
        time(quotient::<false>, &src, &mut dst)
    );
}
