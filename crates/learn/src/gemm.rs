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

    #[test]
    fn products_and_transposes_match_the_naive_loop() {
        let (m, n, k) = (37, 21, 64);
        let a: Vec<f32> = (0..m * k)
            .map(|i| ((i * 7919) % 101) as f32 / 50.0 - 1.0)
            .collect();
        let b: Vec<f32> = (0..k * n)
            .map(|i| ((i * 104729) % 97) as f32 / 48.0 - 1.0)
            .collect();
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
}
