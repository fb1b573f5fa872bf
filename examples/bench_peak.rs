//! The machine's multiply-add peak: independent chains of AVX-512 / AVX2 fused multiply-adds
//! (f32) and AVX-512 VNNI `vpdpbusd` (u8 × i8 into i32) on 1 and 2 threads, so that a kernel's
//! GFLOP/s (`bench_model`, `bench_encoder`) can be read against what the cores can do.
//!
//! `cargo run --release --example bench_peak`

use std::time::Instant;

/// Multiply-add instructions per thread and measurement.
const OPS: u64 = 400_000_000;
/// Independent accumulator chains (more than latency × ports on current x86 cores).
const CHAINS: usize = 12;

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn fma512() -> f32 {
    use std::arch::x86_64::*;
    let mut acc = [_mm512_set1_ps(0.001); CHAINS];
    let (x, y) = (_mm512_set1_ps(0.999_999), _mm512_set1_ps(1e-7));
    for _ in 0..OPS / CHAINS as u64 {
        for a in acc.iter_mut() {
            *a = _mm512_fmadd_ps(*a, x, y);
        }
    }
    acc.iter().map(|&a| _mm512_reduce_add_ps(a)).sum()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn fma256() -> f32 {
    use std::arch::x86_64::*;
    let mut acc = [_mm256_set1_ps(0.001); CHAINS];
    let (x, y) = (_mm256_set1_ps(0.999_999), _mm256_set1_ps(1e-7));
    for _ in 0..OPS / CHAINS as u64 {
        for a in acc.iter_mut() {
            *a = _mm256_fmadd_ps(*a, x, y);
        }
    }
    let mut s = 0.0;
    for a in acc {
        let mut v = [0f32; 8];
        // SAFETY: `v` holds 8 floats.
        #[allow(unsafe_code)]
        unsafe {
            _mm256_storeu_ps(v.as_mut_ptr(), a)
        };
        s += v.iter().sum::<f32>();
    }
    s
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vnni")]
fn vnni512() -> f32 {
    use std::arch::x86_64::*;
    let mut acc = [_mm512_set1_epi32(1); CHAINS];
    let (x, y) = (_mm512_set1_epi8(3), _mm512_set1_epi8(-2));
    for _ in 0..OPS / CHAINS as u64 {
        for a in acc.iter_mut() {
            *a = _mm512_dpbusd_epi32(*a, x, y);
        }
    }
    acc.iter().map(|&a| _mm512_reduce_add_epi32(a) as f32).sum()
}

/// Giga multiply-adds × 2 per second of `f` (`lanes` products per instruction) on `threads`.
fn rate(threads: usize, lanes: u64, f: fn() -> f32) -> f64 {
    let t = Instant::now();
    let s: f32 = std::thread::scope(|sc| {
        let hs: Vec<_> = (0..threads).map(|_| sc.spawn(f)).collect();
        hs.into_iter().map(|h| h.join().expect("peak thread")).sum()
    });
    std::hint::black_box(s);
    (threads as u64 * OPS * lanes * 2) as f64 / t.elapsed().as_secs_f64() / 1e9
}

/// A measurement: name, whether the CPU has it, products per instruction, the loop.
#[cfg(target_arch = "x86_64")]
type Run = (&'static str, bool, u64, fn() -> f32);

#[cfg(target_arch = "x86_64")]
#[allow(unsafe_code)]
fn main() {
    // SAFETY (each call below): the features were detected on this CPU first.
    let runs: [Run; 3] = [
        ("f32 FMA, AVX-512", is_x86_feature_detected!("avx512f"), 16, || unsafe { fma512() }),
        ("f32 FMA, AVX2", is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma"), 8, || unsafe { fma256() }),
        ("u8 x i8 VNNI, AVX-512", is_x86_feature_detected!("avx512vnni"), 64, || unsafe { vnni512() }),
    ];
    for (name, ok, lanes, f) in runs {
        if !ok {
            println!("{name}: not on this CPU");
            continue;
        }
        let (one, two) = (rate(1, lanes, f), rate(2, lanes, f));
        println!("{name}: {one:.1} G ops/s on 1 thread, {two:.1} on 2 (multiply-add = 2 ops)");
    }
}

#[cfg(not(target_arch = "x86_64"))]
fn main() {
    println!("bench_peak measures x86-64 instructions only");
}
