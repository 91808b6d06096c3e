//! Single-precision matrix products on row-major slices, through the `gemm`
//! crate (AVX-512/AVX2/NEON chosen at run time).

/// `C (m×n) = [C +] op(A) (m×k) · op(B) (k×n)` where each matrix is given by its
/// slice and (row stride, column stride) in elements, so transposes are stride
/// swaps. `accumulate` adds to C instead of overwriting it. Runs on the calling
/// thread: callers parallelise over tiles.
#[allow(clippy::too_many_arguments)]
pub fn sgemm(
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    a_rs: usize,
    a_cs: usize,
    b: &[f32],
    b_rs: usize,
    b_cs: usize,
    c: &mut [f32],
    c_rs: usize,
    c_cs: usize,
    accumulate: bool,
) {
    if m == 0 || n == 0 {
        return;
    }
    let last = |rows: usize, cols: usize, rs: usize, cs: usize| (rows - 1) * rs + (cols - 1) * cs;
    assert!(
        c.len() > last(m, n, c_rs, c_cs),
        "C is too small for {m}×{n}"
    );
    if k == 0 {
        if !accumulate {
            for r in 0..m {
                for col in 0..n {
                    c[r * c_rs + col * c_cs] = 0.0;
                }
            }
        }
        return;
    }
    assert!(
        a.len() > last(m, k, a_rs, a_cs),
        "A is too small for {m}×{k}"
    );
    assert!(
        b.len() > last(k, n, b_rs, b_cs),
        "B is too small for {k}×{n}"
    );
    // SAFETY: the asserts above prove that every element the product reads
    // (A: m×k, B: k×n) and writes (C: m×n) at the given strides lies inside its
    // slice; C is borrowed mutably and cannot alias A or B.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c.as_mut_ptr(),
            c_cs as isize,
            c_rs as isize,
            accumulate,
            a.as_ptr(),
            a_cs as isize,
            a_rs as isize,
            b.as_ptr(),
            b_cs as isize,
            b_rs as isize,
            if accumulate { 1.0 } else { 0.0 },
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// `C = A · B` for row-major contiguous A (m×k), B (k×n), C (m×n).
pub fn matmul(m: usize, n: usize, k: usize, a: &[f32], b: &[f32], c: &mut [f32], accumulate: bool) {
    sgemm(m, n, k, a, k, 1, b, n, 1, c, n, 1, accumulate);
}

/// Columns of B per panel: two AVX2 vectors, the width of the microkernel.
const NR: usize = 16;
/// Rows of C per microkernel call: 6 × 2 accumulators leave 4 of the 16 vector
/// registers for B and the broadcast.
const MR: usize = 6;
/// Depth of one pass over a panel: 512 × 16 floats of B (32 KB) stay in L1/L2
/// across the row groups of a conv tile.
const KC: usize = 512;

/// B (k × n) for [`matmul_panels`], in panels of [`NR`] columns, each k × NR
/// and contiguous: packed once per conv call (a kernel is the same for every
/// tile). The `gemm` crate packs its right-hand side again in every call, which
/// costs a conv tile of 32 rows against a 6144 × 64 kernel a fifth of its rate
/// (docs/training/speed.md).
pub struct PackedPanels {
    k: usize,
    n: usize,
    data: crate::pool::Pooled<f32>,
}

/// Whether this CPU runs the panel microkernel: AVX2 and FMA, and no AVX-512
/// (whose wider kernels in the `gemm` crate it was not measured against).
fn panel_kernel() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("fma")
            && !std::arch::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

impl PackedPanels {
    /// Whether a B of n columns is packed here ([`PackedPanels::new`] is Some).
    pub fn runs_here(n: usize) -> bool {
        panel_kernel() && n.is_multiple_of(NR)
    }

    /// B given row-major (k × n, `b[kk * n + j]`), or transposed (n × k,
    /// `b[j * k + kk]`) when `transposed`; None where the microkernel does not
    /// run (then the callers' `sgemm` forms are the fast ones) or n is not a
    /// multiple of [`NR`].
    pub fn new(b: &[f32], k: usize, n: usize, transposed: bool) -> Option<PackedPanels> {
        if !Self::runs_here(n) {
            return None;
        }
        assert!(b.len() >= k * n, "B is too small for {k}×{n}");
        let mut data = crate::pool::F32.matrix(k, n, false);
        for (p, panel) in data.chunks_exact_mut(k * NR).enumerate() {
            for (kk, row) in panel.chunks_exact_mut(NR).enumerate() {
                for (jj, x) in row.iter_mut().enumerate() {
                    let j = p * NR + jj;
                    *x = if transposed {
                        b[j * k + kk]
                    } else {
                        b[kk * n + j]
                    };
                }
            }
        }
        Some(PackedPanels { k, n, data })
    }

    /// The packed B as [`matmul_panels`] reads it.
    pub fn view(&self) -> Panels<'_> {
        Panels {
            data: &self.data,
            k: self.k,
            n: self.n,
            panel_stride: self.k * NR,
            row_stride: NR,
        }
    }
}

/// B (k × n) as [`matmul_panels`] reads it: element (kk, j) at
/// `data[(j / NR) · panel_stride + kk · row_stride + j % NR]` — packed
/// ([`PackedPanels::view`]) or a row-major matrix in place
/// ([`Panels::in_place`]), and their blocks of rows and of whole panels.
#[derive(Clone, Copy)]
pub struct Panels<'a> {
    data: &'a [f32],
    k: usize,
    n: usize,
    panel_stride: usize,
    row_stride: usize,
}

impl<'a> Panels<'a> {
    /// Row-major B (k × n, rows `ldb` apart) read where it is: the small
    /// right-hand sides used once (a cell's upstream gradients), not worth a
    /// copy. None where [`PackedPanels::new`] would be.
    pub fn in_place(b: &'a [f32], k: usize, n: usize, ldb: usize) -> Option<Panels<'a>> {
        if !PackedPanels::runs_here(n) {
            return None;
        }
        assert!(
            k == 0 || b.len() >= (k - 1) * ldb + n,
            "B is too small for {k}×{n}"
        );
        Some(Panels {
            data: b,
            k,
            n,
            panel_stride: NR,
            row_stride: ldb,
        })
    }

    /// Rows `r` of B.
    pub fn rows(self, r: std::ops::Range<usize>) -> Panels<'a> {
        assert!(
            r.start <= r.end && r.end <= self.k,
            "rows {r:?} of {}",
            self.k
        );
        Panels {
            data: &self.data[r.start * self.row_stride..],
            k: r.len(),
            ..self
        }
    }

    /// Columns `r` of B, whole panels.
    pub fn columns(self, r: std::ops::Range<usize>) -> Panels<'a> {
        assert!(
            r.start <= r.end
                && r.end <= self.n
                && r.start.is_multiple_of(NR)
                && r.end.is_multiple_of(NR),
            "columns {r:?} of {} are not whole panels",
            self.n
        );
        Panels {
            data: &self.data[r.start / NR * self.panel_stride..],
            n: r.len(),
            ..self
        }
    }
}

/// `C (m × n) [+]= A (m × k) · B` for A at (row stride, column stride) and C
/// row-major with row stride `ldc`: a conv's three products (Y = cols · K,
/// dK = colsᵀ · G, H = G · Kᵀ), whole or cell by cell. Runs on the calling
/// thread. Each element is one FMA chain per pass of [`KC`] added to C: the
/// same sums on every CPU that runs it, not bit for bit [`sgemm`]'s.
#[allow(clippy::too_many_arguments)]
pub fn matmul_panels(
    m: usize,
    a: &[f32],
    a_rs: usize,
    a_cs: usize,
    b: Panels<'_>,
    c: &mut [f32],
    ldc: usize,
    accumulate: bool,
) {
    let (k, n) = (b.k, b.n);
    if m == 0 {
        return;
    }
    assert!(c.len() >= (m - 1) * ldc + n, "C is too small for {m}×{n}");
    if k == 0 {
        if !accumulate {
            for row in c.chunks_mut(ldc).take(m) {
                row[..n].fill(0.0);
            }
        }
        return;
    }
    assert!(
        a.len() > (m - 1) * a_rs + (k - 1) * a_cs,
        "A is too small for {m}×{k}"
    );
    #[cfg(target_arch = "x86_64")]
    // SAFETY: Panels exist only where `panel_kernel` found AVX2 and FMA, the
    // features `panels_avx2` is compiled for.
    unsafe {
        panels_avx2(m, a, a_rs, a_cs, b, c, ldc, accumulate)
    }
}

/// The passes of [`matmul_panels`]: the larger operand streams through once
/// per pass, the smaller stays cached. Panels outer (one panel of B against
/// every row group of A) for the forward's and H's products, whose B is the
/// larger; row groups outer for dK's, whose A (the columns tile, transposed)
/// is.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
fn panels_avx2(
    m: usize,
    a: &[f32],
    a_rs: usize,
    a_cs: usize,
    b: Panels<'_>,
    c: &mut [f32],
    ldc: usize,
    accumulate: bool,
) {
    let (k, n) = (b.k, b.n);
    let groups = m.div_ceil(MR);
    let panels = n / NR;
    for k0 in (0..k).step_by(KC) {
        let kc = KC.min(k - k0);
        // The first pass stores its sums over C unless C is added to.
        let add = accumulate || k0 > 0;
        for t in 0..groups * panels {
            let (g, p) = if m > n {
                (t / panels, t % panels)
            } else {
                (t % groups, t / groups)
            };
            let r0 = g * MR;
            let bp = &b.data[p * b.panel_stride + k0 * b.row_stride..];
            let (a, c) = (&a[r0 * a_rs + k0 * a_cs..], &mut c[r0 * ldc + p * NR..]);
            match MR.min(m - r0) {
                6 => micro::<6>(a, a_rs, a_cs, kc, bp, b.row_stride, c, ldc, add),
                5 => micro::<5>(a, a_rs, a_cs, kc, bp, b.row_stride, c, ldc, add),
                4 => micro::<4>(a, a_rs, a_cs, kc, bp, b.row_stride, c, ldc, add),
                3 => micro::<3>(a, a_rs, a_cs, kc, bp, b.row_stride, c, ldc, add),
                2 => micro::<2>(a, a_rs, a_cs, kc, bp, b.row_stride, c, ldc, add),
                _ => micro::<1>(a, a_rs, a_cs, kc, bp, b.row_stride, c, ldc, add),
            }
        }
    }
}

/// `C[R × NR] (+)= A[R × kc] · B_panel[kc × NR]` (B's rows `b_rs` apart; added
/// to C when `add`): R × 2 accumulators, per depth step two loads of B and R
/// broadcasts of A.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
fn micro<const R: usize>(
    a: &[f32],
    a_rs: usize,
    a_cs: usize,
    kc: usize,
    bp: &[f32],
    b_rs: usize,
    c: &mut [f32],
    ldc: usize,
    add: bool,
) {
    use std::arch::x86_64::*;
    assert!(kc > 0 && a.len() > (R - 1) * a_rs + (kc - 1) * a_cs);
    assert!(bp.len() >= (kc - 1) * b_rs + NR && c.len() >= (R - 1) * ldc + NR);
    // SAFETY: the asserts bound every address read (A's R rows over kc steps,
    // kc rows of NR in B) and written (R rows of NR in C); AVX2 and FMA are enabled
    // on this function and its callers only run where the CPU has them.
    unsafe {
        let mut acc = [[_mm256_setzero_ps(); 2]; R];
        let (ap, b) = (a.as_ptr(), bp.as_ptr());
        for kk in 0..kc {
            let b0 = _mm256_loadu_ps(b.add(kk * b_rs));
            let b1 = _mm256_loadu_ps(b.add(kk * b_rs + 8));
            for (r, acc) in acc.iter_mut().enumerate() {
                let x = _mm256_broadcast_ss(&*ap.add(r * a_rs + kk * a_cs));
                acc[0] = _mm256_fmadd_ps(x, b0, acc[0]);
                acc[1] = _mm256_fmadd_ps(x, b1, acc[1]);
            }
        }
        let cp = c.as_mut_ptr();
        for (r, acc) in acc.iter().enumerate() {
            let o = cp.add(r * ldc);
            if add {
                _mm256_storeu_ps(o, _mm256_add_ps(_mm256_loadu_ps(o), acc[0]));
                _mm256_storeu_ps(o.add(8), _mm256_add_ps(_mm256_loadu_ps(o.add(8)), acc[1]));
            } else {
                _mm256_storeu_ps(o, acc[0]);
                _mm256_storeu_ps(o.add(8), acc[1]);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive(m: usize, n: usize, k: usize, a: &[f32], b: &[f32]) -> Vec<f32> {
        let mut c = vec![0.0; m * n];
        for i in 0..m {
            for j in 0..n {
                c[i * n + j] = (0..k).map(|l| a[i * k + l] * b[l * n + j]).sum();
            }
        }
        c
    }

    /// A (m × k) and B (k × n), entries in [-1, 1].
    fn operands(m: usize, n: usize, k: usize) -> (Vec<f32>, Vec<f32>) {
        let a = (0..m * k)
            .map(|i| ((i * 7919) % 101) as f32 / 50.0 - 1.0)
            .collect();
        let b = (0..k * n)
            .map(|i| ((i * 104729) % 97) as f32 / 48.0 - 1.0)
            .collect();
        (a, b)
    }

    #[test]
    fn products_and_transposes_match_the_naive_loop() {
        let (m, n, k) = (37, 21, 64);
        let (a, b) = operands(m, n, k);
        let want = naive(m, n, k, &a, &b);
        let mut c = vec![0.0; m * n];
        matmul(m, n, k, &a, &b, &mut c, false);
        for (x, y) in c.iter().zip(&want) {
            approx::assert_abs_diff_eq!(x, y, epsilon = 1e-4);
        }
        // Aᵀ stored as k×m, used through strides.
        let at: Vec<f32> = (0..k * m).map(|i| a[(i % m) * k + i / m]).collect();
        let mut c2 = vec![1.0; m * n];
        sgemm(m, n, k, &at, 1, m, &b, n, 1, &mut c2, n, 1, true);
        for (x, y) in c2.iter().zip(&want) {
            approx::assert_abs_diff_eq!(*x, y + 1.0, epsilon = 1e-4);
        }
    }

    #[test]
    fn panel_products_match_the_naive_loop() {
        // Rows that leave a partial group of 6, a depth of three passes, two
        // panels; A row-major and transposed, B row-major and transposed,
        // overwriting and accumulating.
        let (m, n, k) = (37, 32, 1100);
        let (a, b) = operands(m, n, k);
        let want = naive(m, n, k, &a, &b);
        let (Some(bp), Some(bt)) = (
            PackedPanels::new(&b, k, n, false),
            PackedPanels::new(
                &(0..k * n)
                    .map(|i| b[(i % k) * n + i / k])
                    .collect::<Vec<_>>(),
                k,
                n,
                true,
            ),
        ) else {
            // Only CPUs with AVX2 and without AVX-512 run the microkernel.
            assert!(!PackedPanels::runs_here(n));
            return;
        };
        assert!(PackedPanels::new(&b, k, n - 1, false).is_none());
        let at: Vec<f32> = (0..k * m).map(|i| a[(i % m) * k + i / m]).collect();
        for (bp, (a, rs, cs), accumulate) in [
            (&bp, (&a, k, 1), false),
            (&bt, (&a, k, 1), true),
            (&bp, (&at, 1, m), true),
        ] {
            let mut c = vec![1.0; m * n];
            matmul_panels(m, a, rs, cs, bp.view(), &mut c, n, accumulate);
            let base = if accumulate { 1.0 } else { 0.0 };
            for (x, y) in c.iter().zip(&want) {
                approx::assert_abs_diff_eq!(*x, y + base, epsilon = 1e-3);
            }
        }
    }
}
