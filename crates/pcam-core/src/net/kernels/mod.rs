//! Runtime CPU dispatch for the hot loops, and a vectorisable `exp`.
//!
//! The default x86-64 target only guarantees SSE2. The hot loops are written once as
//! `#[inline(always)]` bodies and instantiated under `avx512f` and `avx2,fma` target features;
//! [`level`] picks the best the CPU has, once.
//!
//! This file holds the dispatch: [`Level`] and [`level`] (AVX-512 if the CPU has `avx512f`, else
//! AVX2 if it has `avx2` and `fma`, else the generic code; `PCAM_SIMD=avx2` or `generic` in the
//! environment caps it, to measure or test a lower level on a CPU that has more, and
//! `PCAM_NO_SIMD` set means `generic`), the `dispatch!` macro that instantiates a portable body under each
//! level, and the portable [`exp`]. The hand-written `#[target_feature]` kernels live in a file per
//! instruction set, [`avx512`] and [`avx2`] (x86-64 only); their callers, next to the portable
//! fallbacks in `fkaconv.rs` and `attention.rs`, call one when [`level`] returns its level. The
//! bf16 products of [`crate::gemm`] have theirs in [`amx`] (tiles, inline assembly) and
//! [`avx512bf16`].

use std::sync::OnceLock;

#[cfg(target_arch = "x86_64")]
pub(crate) mod amx;
#[cfg(target_arch = "x86_64")]
pub(crate) mod avx2;
#[cfg(target_arch = "x86_64")]
pub(crate) mod avx512;
#[cfg(target_arch = "x86_64")]
pub(crate) mod avx512bf16;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Level {
    Avx512,
    Avx2,
    Generic,
}

impl Level {
    pub(crate) fn name(self) -> &'static str {
        match self {
            Level::Avx512 => "avx512",
            Level::Avx2 => "avx2",
            Level::Generic => "generic",
        }
    }
}

pub(crate) fn level() -> Level {
    static LEVEL: OnceLock<Level> = OnceLock::new();
    *LEVEL.get_or_init(|| {
        // The cap asked for in the environment (an unknown value caps nothing).
        let cap = match std::env::var("PCAM_SIMD").as_deref() {
            _ if std::env::var_os("PCAM_NO_SIMD").is_some() => Level::Generic,
            Ok("generic") => Level::Generic,
            Ok("avx2") => Level::Avx2,
            _ => Level::Avx512,
        };
        #[cfg(target_arch = "x86_64")]
        {
            if cap == Level::Avx512 && std::arch::is_x86_feature_detected!("avx512f") {
                return Level::Avx512;
            }
            if cap != Level::Generic
                && std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                return Level::Avx2;
            }
        }
        let _ = cap;
        Level::Generic
    })
}

/// The instruction set pcam's own kernels run on in this process (`avx512`, `avx2` or
/// `generic`): the best the CPU has, capped by `PCAM_SIMD`. faer's GEMM picks its own.
pub fn kernel_level() -> &'static str {
    level().name()
}

/// Instantiate `$body` (an `#[inline(always)]` fn) under each dispatch level and call the best.
macro_rules! dispatch {
    ($name:ident, $body:ident, ($($arg:ident : $ty:ty),* $(,)?) $(-> $ret:ty)?) => {
        pub(crate) fn $name($($arg: $ty),*) $(-> $ret)? {
            #[cfg(target_arch = "x86_64")]
            {
                /// # Safety
                /// The CPU must support AVX-512F/VL, AVX2 and FMA.
                #[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
                unsafe fn v512($($arg: $ty),*) $(-> $ret)? { $body($($arg),*) }
                /// # Safety
                /// The CPU must support AVX2 and FMA.
                #[target_feature(enable = "avx2,fma")]
                unsafe fn v256($($arg: $ty),*) $(-> $ret)? { $body($($arg),*) }
                match $crate::simd::level() {
                    // SAFETY: the CPU supports the features (checked at run time by `level`).
                    $crate::simd::Level::Avx512 => return unsafe { v512($($arg),*) },
                    $crate::simd::Level::Avx2 => return unsafe { v256($($arg),*) },
                    $crate::simd::Level::Generic => {}
                }
            }
            $body($($arg),*)
        }
    };
}
pub(crate) use dispatch;

/// `e^x` for f32, branch-free so that loops over it vectorise. Accurate to about 2 ulp over the
/// normal range; results below 2⁻¹²⁶ are produced as denormals (two-step scaling), down to 0
/// below ≈ −103.97, like `expf`. Not for NaN inputs.
#[inline(always)]
pub(crate) fn exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    const ROUND: f32 = 12_582_912.0; // 1.5 · 2^23
    let x = x.clamp(-104.0, 88.72);
    let t = x * LOG2E + ROUND;
    let n = t - ROUND;
    let r = (x - n * LN2_HI) - n * LN2_LO;
    // e^r on |r| ≤ ln2/2: degree-6 Taylor/minimax-like polynomial (Horner).
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (0.166_666_67 + r * (0.041_666_88 + r * (0.008_333_36 + r * 0.001_388_89)))));
    let ni = (t.to_bits() as i32).wrapping_sub(0x4B40_0000);
    // 2^n as two factors so that n down to −150 gives a denormal instead of garbage.
    let n1 = ni >> 1;
    let n2 = ni - n1;
    let s1 = f32::from_bits(((n1 + 127) as u32) << 23);
    let s2 = f32::from_bits(((n2 + 127) as u32) << 23);
    p * s1 * s2
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_matches_std_over_the_range() {
        let mut worst = 0.0f64;
        let mut x = -87.0f32;
        while x < 88.0 {
            let a = exp(x) as f64;
            let b = (x as f64).exp();
            worst = worst.max(((a - b) / b).abs());
            x += 0.0137;
        }
        assert!(worst < 4e-7, "relative error {worst:e}");
    }

    #[test]
    fn exp_gives_denormals_and_zero_like_expf() {
        for x in [-88.0f32, -95.0, -100.0, -103.0] {
            let a = exp(x);
            let b = x.exp();
            assert!(a > 0.0 && a < f32::MIN_POSITIVE);
            // Denormals have absolute resolution 2^-149.
            assert!(
                ((a - b).abs() as f64) <= 2.0 * 1.4e-45 + 1e-6 * b as f64,
                "{x}: {a:e} vs {b:e}"
            );
        }
        assert_eq!(exp(-110.0), 0.0);
        assert_eq!(exp(0.0), 1.0);
    }
}
