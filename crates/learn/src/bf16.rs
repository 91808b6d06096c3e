//! Matrix products with bfloat16 inputs and float32 accumulation, the opt-in fast
//! path of the conv layers ([`Precision::Bf16`]).
//!
//! `C (m×n) [+]= round(A) · round(B)`, where `round` keeps the 8 leading bits of
//! the significand (round to nearest even): every product of two bf16 numbers is
//! exact in f32, so the only differences from the f32 path are the input
//! roundings (relative 2⁻⁹) and the order of the f32 sums.
//!
//! On CPUs with Intel AMX (Sapphire Rapids and later, Linux) the product runs on
//! the tile unit (`TDPBF16PS`: a 16×16 f32 block += 16×32 · 32×16 bf16 per
//! instruction, many times the f32 FMA rate of the same core). Elsewhere it is the f32
//! GEMM on the rounded inputs, the same sum in another order.

use crate::gemm::matmul;
use rayon::prelude::*;

/// Which arithmetic the conv layers use.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// float32 throughout: the same numbers as Open3D's op to f32 rounding.
    #[default]
    F32,
    /// Conv GEMM inputs rounded to bfloat16, sums in float32 (AMX where present).
    Bf16,
}

impl Precision {
    /// bf16 where the CPU has the AMX tile unit, else f32 (on other CPUs bf16
    /// only adds the rounding).
    pub fn fastest() -> Precision {
        if uses_amx() {
            Precision::Bf16
        } else {
            Precision::F32
        }
    }

    /// `"f32"` or `"bf16"`.
    pub fn name(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::Bf16 => "bf16",
        }
    }
}

impl std::str::FromStr for Precision {
    type Err = crate::error::LearnError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "f32" => Ok(Precision::F32),
            "bf16" => Ok(Precision::Bf16),
            _ => Err(crate::error::LearnError::Precision(s.to_owned())),
        }
    }
}

/// `x` rounded to bfloat16 (nearest, ties to even), as its 16 bits. NaN stays NaN.
#[inline(always)]
pub fn to_bf16(x: f32) -> u16 {
    // Branch-free so that the conversion loops vectorise.
    let b = x.to_bits();
    let rounded = b.wrapping_add(0x7FFF + ((b >> 16) & 1)) >> 16;
    let quiet_nan = (b >> 16) | 0x40;
    (if b & 0x7FFF_FFFF > 0x7F80_0000 {
        quiet_nan
    } else {
        rounded
    }) as u16
}

/// The f32 value of a bfloat16.
#[inline(always)]
pub fn from_bf16(h: u16) -> f32 {
    f32::from_bits((h as u32) << 16)
}

/// Rows, columns and K are padded to whole AMX tiles: 32 × 32 blocks of C,
/// K in steps of 32 bf16 (one 64-byte tile row).
const BLOCK: usize = 32;

/// The right-hand matrix B (k × n, row-major f32), rounded and laid out once for
/// many products: AMX's pair-interleaved layout `[k/2][n][2]` where the tile
/// unit is used, the rounded values as f32 otherwise.
#[derive(Clone, Debug, Default)]
pub struct PackedB {
    k: usize,
    n: usize,
    n_pad: usize,
    /// AMX: `k_pad/2 × n_pad × 2` bf16. Fallback: empty.
    pairs: Vec<u16>,
    /// Fallback: `k × n` rounded f32. AMX: empty.
    rounded: Vec<f32>,
}

impl PackedB {
    /// Packs `b` (k × n, row-major) for the products this machine runs.
    pub fn new(b: &[f32], k: usize, n: usize) -> PackedB {
        let mut p = PackedB::default();
        p.pack(b, k, n);
        p
    }

    /// Packs `b` (k × n) in place of what this held, reusing its memory (a
    /// product per tile packs a fresh B each time).
    pub fn pack(&mut self, b: &[f32], k: usize, n: usize) {
        self.pack_for_backend(b, k, n, amx::available());
    }

    fn pack_for_backend(&mut self, b: &[f32], k: usize, n: usize, tiles: bool) {
        assert_eq!(b.len(), k * n, "B must be k × n");
        let (k_pad, n_pad) = (k.next_multiple_of(BLOCK), n.next_multiple_of(BLOCK));
        (self.k, self.n, self.n_pad) = (k, n, n_pad);
        if tiles {
            // Row pair (2p, 2p+1) becomes one row of n_pad u16 pairs, the even
            // row's value first; one pass per pair of rows so that the loop
            // vectorises, rows in parallel (the packing is redone for every conv
            // call). Only the padding past n is zeroed; the rest is overwritten.
            self.rounded.clear();
            self.pairs.resize(k_pad * n_pad, 0);
            self.pairs
                .par_chunks_mut(2 * n_pad)
                .enumerate()
                .for_each(|(r, out)| {
                    let (data, pad) = out.split_at_mut(2 * n);
                    pad.fill(0);
                    // Rows 2r and 2r + 1 of B: both, the last of an odd K, or
                    // none (the padding rows past K).
                    let rows = b.get(2 * r * n..).unwrap_or_default();
                    let rows = &rows[..rows.len().min(2 * n)];
                    if rows.is_empty() {
                        data.fill(0);
                    } else {
                        let (even, odd) = rows.split_at(n);
                        pack_row_pair(even, odd, data);
                    }
                });
        } else {
            self.pairs.clear();
            self.rounded.clear();
            self.rounded
                .extend(b.iter().map(|x| from_bf16(to_bf16(*x))));
        }
    }
}

dispatch!(pack_row_pair(even: &[f32], odd: &[f32], out: &mut [u16]) => pack_row_pair_body);

/// `out[2j] = bf16(even[j])`, `out[2j + 1] = bf16(odd[j])` (0 past the end of
/// `odd`, the last row of an odd K).
#[inline(always)]
fn pack_row_pair_body(even: &[f32], odd: &[f32], out: &mut [u16]) {
    let out = out.chunks_exact_mut(2);
    if odd.is_empty() {
        for (pair, x) in out.zip(even) {
            pair[0] = to_bf16(*x);
            pair[1] = 0;
        }
    } else {
        for ((pair, x), y) in out.zip(even).zip(odd) {
            pair[0] = to_bf16(*x);
            pair[1] = to_bf16(*y);
        }
    }
}

/// Rows and K of a rounded left-hand matrix as [`matmul_bf16_rounded`] takes it:
/// `m` rows padded to whole tiles, each row `k` values padded to whole tiles.
pub fn padded(m: usize, k: usize) -> (usize, usize) {
    (m.next_multiple_of(BLOCK), k.next_multiple_of(BLOCK))
}

/// Per-thread buffers for the products, reused across calls.
#[derive(Debug, Default)]
pub struct Scratch {
    a: Vec<u16>,
    c: Vec<f32>,
    unpacked: Vec<f32>,
}

/// `C (m×n, row-major) [+]= round(A (m×k, row-major)) · round(B)`.
pub fn matmul_bf16(
    m: usize,
    a: &[f32],
    b: &PackedB,
    c: &mut [f32],
    accumulate: bool,
    scratch: &mut Scratch,
) {
    let k = b.k;
    assert_eq!(a.len(), m * k, "A must be m × k");
    let (m_pad, k_pad) = padded(m, k);
    let mut rounded = std::mem::take(&mut scratch.a);
    rounded.resize(rounded.len().max(m_pad * k_pad), 0);
    for (r, dst) in rounded[..m_pad * k_pad].chunks_exact_mut(k_pad).enumerate() {
        if r < m {
            for (d, x) in dst.iter_mut().zip(&a[r * k..(r + 1) * k]) {
                *d = to_bf16(*x);
            }
            dst[k..].fill(0);
        } else {
            dst.fill(0);
        }
    }
    matmul_bf16_rounded(m, &rounded[..m_pad * k_pad], b, c, accumulate, scratch);
    scratch.a = rounded;
}

/// `C (m×n) [+]= A · round(B)` for A already rounded to bf16 and laid out as
/// [`padded`] says (padding zero), e.g. by a kernel that writes its sums
/// straight into bf16.
pub fn matmul_bf16_rounded(
    m: usize,
    a: &[u16],
    b: &PackedB,
    c: &mut [f32],
    accumulate: bool,
    scratch: &mut Scratch,
) {
    let (k, n) = (b.k, b.n);
    let (m_pad, k_pad) = padded(m, k);
    assert_eq!(a.len(), m_pad * k_pad, "A must be padded to whole tiles");
    assert_eq!(c.len(), m * n, "C must be m × n");
    if m == 0 {
        return;
    }
    if b.pairs.is_empty() {
        scratch.unpacked.clear();
        for row in a.chunks_exact(k_pad).take(m) {
            scratch
                .unpacked
                .extend(row[..k].iter().map(|h| from_bf16(*h)));
        }
        matmul(m, n, k, &scratch.unpacked, &b.rounded, c, accumulate);
        return;
    }
    let n_pad = b.n_pad;
    // The product overwrites every element of its C, so the buffer only grows.
    scratch.c.resize(scratch.c.len().max(m_pad * n_pad), 0.0);
    amx::product(a, &b.pairs, &mut scratch.c, m_pad, k_pad, n_pad);
    for (dst, src) in c.chunks_exact_mut(n).zip(scratch.c.chunks_exact(n_pad)) {
        if accumulate {
            for (d, x) in dst.iter_mut().zip(src) {
                *d += x;
            }
        } else {
            dst.copy_from_slice(&src[..n]);
        }
    }
}

/// The AMX tile kernel and its run-time detection.
mod amx {
    #[cfg(all(target_arch = "x86_64", target_os = "linux"))]
    use std::sync::OnceLock;

    /// Whether the tile unit can be used: the CPU reports AMX-TILE and AMX-BF16,
    /// Linux grants this process the tile data state, and `MICELLE_NO_AMX` is
    /// unset (it forces the portable path, for tests and comparisons).
    pub fn available() -> bool {
        #[cfg(all(target_arch = "x86_64", target_os = "linux"))]
        {
            static AVAILABLE: OnceLock<bool> = OnceLock::new();
            *AVAILABLE.get_or_init(|| {
                if std::env::var_os("MICELLE_NO_AMX").is_some() {
                    return false;
                }
                if std::arch::x86_64::__cpuid(0).eax < 7 {
                    return false;
                }
                let leaf7 = std::arch::x86_64::__cpuid_count(7, 0);
                let (amx_bf16, amx_tile) = (leaf7.edx & (1 << 22) != 0, leaf7.edx & (1 << 24) != 0);
                if !(amx_bf16 && amx_tile) {
                    return false;
                }
                const ARCH_REQ_XCOMP_PERM: libc::c_long = 0x1023;
                const XFEATURE_XTILEDATA: libc::c_long = 18;
                // SAFETY: arch_prctl(ARCH_REQ_XCOMP_PERM) only asks the kernel to
                // enable a state component for this process; it touches no memory.
                let status = unsafe {
                    libc::syscall(
                        libc::SYS_arch_prctl,
                        ARCH_REQ_XCOMP_PERM,
                        XFEATURE_XTILEDATA,
                    )
                };
                status == 0
            })
        }
        #[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
        {
            false
        }
    }

    /// `c (m×n f32) += a (m×k bf16) · b`, b in pair layout `[k/2][n][2]`; m, n, k
    /// multiples of 32. Each 32 × 32 block of C lives in tiles 0–3 for the whole K
    /// loop; tiles 4–5 hold two 16-row slices of A, 6–7 two 16-column slices of B.
    #[cfg(all(target_arch = "x86_64", target_os = "linux"))]
    pub fn product(a: &[u16], b: &[u16], c: &mut [f32], m: usize, k: usize, n: usize) {
        use std::arch::asm;
        assert!(available(), "AMX product called without AMX");
        assert!(m.is_multiple_of(32) && n.is_multiple_of(32) && k.is_multiple_of(32));
        assert!(a.len() >= m * k && b.len() >= k * n && c.len() >= m * n);
        /// The 64-byte tile configuration (palette 1): eight tiles of 16 rows ×
        /// 64 bytes.
        #[repr(C, align(64))]
        struct TileConfig {
            palette: u8,
            start_row: u8,
            reserved: [u8; 14],
            colsb: [u16; 16],
            rows: [u8; 16],
        }
        let mut cfg = TileConfig {
            palette: 1,
            start_row: 0,
            reserved: [0; 14],
            colsb: [0; 16],
            rows: [0; 16],
        };
        for t in 0..8 {
            cfg.colsb[t] = 64;
            cfg.rows[t] = 16;
        }
        let (a_stride, b_stride, c_stride) = (k * 2, n * 4, n * 4);
        // SAFETY: `available()` proved the CPU has AMX and the kernel granted the
        // tile state. Every tile load reads 16 rows of 64 bytes at the given
        // stride: A rows r..r+32, bytes of K chunk kc..kc+32 (k % 32 == 0 and
        // r + 32 ≤ m); B pair rows kc/2..kc/2+16, columns j..j+32 (n % 32 == 0);
        // every store writes C rows r..r+32, columns j..j+32 — all inside the
        // slices by the asserts above. The compiler never allocates tile
        // registers, so their state between the asm blocks is ours alone.
        unsafe {
            asm!("ldtilecfg [{}]", in(reg) &cfg, options(nostack, readonly));
            for r in (0..m).step_by(32) {
                for j in (0..n).step_by(32) {
                    asm!(
                        "tilezero tmm0",
                        "tilezero tmm1",
                        "tilezero tmm2",
                        "tilezero tmm3",
                        options(nostack, nomem)
                    );
                    for kc in (0..k).step_by(32) {
                        let a0 = a.as_ptr().add(r * k + kc);
                        let a1 = a0.add(16 * k);
                        let b0 = b.as_ptr().add((kc / 2) * n * 2 + j * 2);
                        let b1 = b0.add(32);
                        asm!(
                            "tileloadd tmm4, [{a0} + {sa}]",
                            "tileloadd tmm5, [{a1} + {sa}]",
                            "tileloadd tmm6, [{b0} + {sb}]",
                            "tileloadd tmm7, [{b1} + {sb}]",
                            "tdpbf16ps tmm0, tmm4, tmm6",
                            "tdpbf16ps tmm1, tmm4, tmm7",
                            "tdpbf16ps tmm2, tmm5, tmm6",
                            "tdpbf16ps tmm3, tmm5, tmm7",
                            a0 = in(reg) a0,
                            a1 = in(reg) a1,
                            b0 = in(reg) b0,
                            b1 = in(reg) b1,
                            sa = in(reg) a_stride,
                            sb = in(reg) b_stride,
                            options(nostack, readonly)
                        );
                    }
                    let c0 = c.as_mut_ptr().add(r * n + j);
                    let c1 = c0.add(16);
                    let c2 = c0.add(16 * n);
                    let c3 = c2.add(16);
                    asm!(
                        "tilestored [{c0} + {sc}], tmm0",
                        "tilestored [{c1} + {sc}], tmm1",
                        "tilestored [{c2} + {sc}], tmm2",
                        "tilestored [{c3} + {sc}], tmm3",
                        c0 = in(reg) c0,
                        c1 = in(reg) c1,
                        c2 = in(reg) c2,
                        c3 = in(reg) c3,
                        sc = in(reg) c_stride,
                        options(nostack)
                    );
                }
            }
            asm!("tilerelease", options(nostack, nomem));
        }
    }

    #[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
    pub fn product(_: &[u16], _: &[u16], _: &mut [f32], _: usize, _: usize, _: usize) {
        unreachable!("AMX is only detected on x86-64 Linux")
    }
}

/// Whether [`matmul_bf16`] runs on the AMX tile unit on this machine.
pub fn uses_amx() -> bool {
    amx::available()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rounding_is_nearest_even_and_keeps_nan() {
        assert_eq!(to_bf16(1.0), 0x3F80);
        // 1 + 2⁻⁸ lies halfway between 1 and 1 + 2⁻⁷: ties to the even 1.0.
        assert_eq!(to_bf16(1.0 + 1.0 / 256.0), 0x3F80);
        assert_eq!(to_bf16(1.0 + 3.0 / 256.0), 0x3F82);
        assert_eq!(to_bf16(-2.5), 0xC020);
        assert!(from_bf16(to_bf16(f32::NAN)).is_nan());
        assert!(from_bf16(to_bf16(f32::from_bits(0x7F80_0001))).is_nan());
        assert_eq!(from_bf16(to_bf16(f32::INFINITY)), f32::INFINITY);
    }

    #[test]
    fn product_equals_the_f32_sum_of_rounded_inputs() {
        // Odd sizes exercise the padding of m, n and k; both back ends where the
        // machine has the tile unit. One B repacked for every size: what a
        // larger B left behind must not leak into a smaller one's padding.
        let backends: &[bool] = if uses_amx() { &[true, false] } else { &[false] };
        let mut packed = PackedB::default();
        for (&tiles, (m, k, n)) in backends
            .iter()
            .flat_map(|t| [(32, 64, 64), (5, 192, 32), (37, 70, 21)].map(|s| (t, s)))
        {
            let a = crate::cconv::op::tests::data(m * k, 1);
            let b = crate::cconv::op::tests::data(k * n, 2);
            packed.pack_for_backend(&b, k, n, tiles);
            let mut c = vec![0.5; m * n];
            matmul_bf16(m, &a, &packed, &mut c, true, &mut Scratch::default());
            for i in 0..m {
                for j in 0..n {
                    let want: f64 = 0.5
                        + (0..k)
                            .map(|l| {
                                from_bf16(to_bf16(a[i * k + l])) as f64
                                    * from_bf16(to_bf16(b[l * n + j])) as f64
                            })
                            .sum::<f64>();
                    approx::assert_abs_diff_eq!(c[i * n + j] as f64, want, epsilon = 1e-4);
                }
            }
        }
    }
}
