//! The kernels under the network, and the runtime CPU dispatch they run by.
//!
//! The default x86-64 target only guarantees SSE2. The hot loops are written once as
//! `#[inline(always)]` bodies and instantiated under `avx512f` and `avx2,fma` target features;
//! [`level`] picks the best the CPU has, once: AVX-512 if the CPU has `avx512f`, else AVX2 if
//! it has `avx2` and `fma`, else the generic code (`PCAM_SIMD=avx2` or `generic` in the
//! environment caps it, to measure or test a lower level on a CPU that has more, and
//! `PCAM_NO_SIMD` set means `generic`). This file holds [`Level`], [`level`] and the `dispatch!`
//! macro that instantiates a portable body under each level.
//!
//! Each kernel family is a module that owns its portable body and, beside it, its hand-written
//! `#[target_feature]` versions, one file per instruction set (x86-64 only): [`projection`] and
//! [`mix`] (FKAConv), [`soft_match`] (the combined attention), [`exp`], and [`bf16`] (the bf16
//! layout, at the bottom, with the AVX512-BF16 and AMX products of [`crate::net::gemm`]). A
//! kernel calls no code of its callers: `fkaconv`, `attention` and `gemm` call down into it and
//! pick a version by [`level`].

use std::sync::OnceLock;

pub(crate) mod bf16;
pub(crate) mod exp;
pub(crate) mod mix;
pub(crate) mod projection;
pub(crate) mod soft_match;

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
                match $crate::net::kernels::level() {
                    // SAFETY: the CPU supports the features (checked at run time by `level`).
                    $crate::net::kernels::Level::Avx512 => return unsafe { v512($($arg),*) },
                    $crate::net::kernels::Level::Avx2 => return unsafe { v256($($arg),*) },
                    $crate::net::kernels::Level::Generic => {}
                }
            }
            $body($($arg),*)
        }
    };
}
pub(crate) use dispatch;
