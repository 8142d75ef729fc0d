//! The bf16 layout, at the bottom of the bf16 products: how an f32 is rounded to bfloat16 and
//! the width of a packed panel ([`crate::net::gemm::PackedBf16`]). The AVX512-BF16 kernel
//! ([`avx512bf16`]) and the AMX tiles ([`amx`]) sit beside it (x86-64 only); both, and `gemm`
//! above them, import this file, and it imports neither.

#[cfg(target_arch = "x86_64")]
pub(crate) mod amx;
#[cfg(target_arch = "x86_64")]
pub(crate) mod avx512bf16;

/// Columns of a packed panel.
pub(crate) const PANEL: usize = 32;

/// The bfloat16 bits of `x`, rounded to nearest even (NaN kept quiet), as `vcvtne2ps2bf16` does.
pub(crate) fn bf16_bits(x: f32) -> u16 {
    let bits = x.to_bits();
    if x.is_nan() {
        return ((bits >> 16) | 0x40) as u16;
    }
    let round = 0x7fff + ((bits >> 16) & 1);
    (bits.wrapping_add(round) >> 16) as u16
}

/// `x` rounded to the nearest bfloat16, as an f32.
#[cfg(test)]
pub(crate) fn round_bf16(x: f32) -> f32 {
    f32::from_bits((bf16_bits(x) as u32) << 16)
}
