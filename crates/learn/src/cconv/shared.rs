//! What the convolution forms share: the weights they read, a row of f32
//! sums, the kernel's axis swaps, and the in-order sum of per-chunk partials
//! that keeps every pass deterministic.

use super::geometry::ConvGeometry;
use crate::pool::F32;

/// A convolution's parameters as the passes read them: the kernel
/// (cells·cin × cout) with its channel counts, and the bias (cout; the
/// backward does not read it).
#[derive(Clone, Copy, Debug)]
pub struct ConvWeights<'a> {
    /// Kernel, cells·cin × cout.
    pub kernel: &'a [f32],
    /// Bias, cout.
    pub bias: &'a [f32],
    /// Input channels.
    pub cin: usize,
    /// Output channels.
    pub cout: usize,
}

impl<'a> ConvWeights<'a> {
    /// Panics unless `feats` (n_in × cin) and the kernel (cells·cin × cout) fit
    /// `geom`.
    pub(super) fn check(&self, geom: &ConvGeometry, feats: &[f32]) {
        let (cin, cout) = (self.cin, self.cout);
        assert_eq!(feats.len(), geom.n_in * cin, "features must be n_in × cin");
        assert_eq!(
            self.kernel.len(),
            geom.cells * cin * cout,
            "kernel must be cells·cin × cout"
        );
    }

    /// The parameters of a conv of `cin` → `cout` channels.
    pub fn new(kernel: &'a [f32], bias: &'a [f32], cin: usize, cout: usize) -> ConvWeights<'a> {
        ConvWeights {
            kernel,
            bias,
            cin,
            cout,
        }
    }
}

/// Chunks a conv backward splits its output rows into, each with its own dK and
/// df: two fill the two cores of the machines this runs on, and the trainer
/// runs two samples side by side besides; more chunks only add df buffers to
/// zero and add up.
pub(super) const CHUNKS: usize = 2;

/// `dst[j][i][..] = src[i][j][..]` for `src` laid out as a × b blocks of `inner`
/// values: a transpose (inner = 1), or the swap of a kernel's cell and channel
/// axes (inner = cout).
pub(crate) fn swap_axes(src: &[f32], a: usize, b: usize, inner: usize, dst: &mut [f32]) {
    assert!(src.len() >= a * b * inner && dst.len() >= a * b * inner);
    if inner == 1 {
        return transpose(&src[..a * b], a, b, &mut dst[..a * b]);
    }
    for i in 0..a {
        for j in 0..b {
            dst[(j * a + i) * inner..][..inner]
                .copy_from_slice(&src[(i * b + j) * inner..][..inner]);
        }
    }
}

/// `dst (b × a) = srcᵀ` for `src` a × b, in square blocks: element by element
/// the writes stride a whole row apart and every one misses the cache (a
/// kernel's transpose was 6 % of a Micelle net training iteration); within a
/// block the rows read and written stay cached.
fn transpose(src: &[f32], a: usize, b: usize, dst: &mut [f32]) {
    const BLOCK: usize = 16;
    for i0 in (0..a).step_by(BLOCK) {
        let i1 = (i0 + BLOCK).min(a);
        for j0 in (0..b).step_by(BLOCK) {
            let j1 = (j0 + BLOCK).min(b);
            for i in i0..i1 {
                let row = &src[i * b + j0..i * b + j1];
                for (j, &v) in (j0..j1).zip(row) {
                    dst[j * a + i] = v;
                }
            }
        }
    }
}

/// The chunks' partial sums added in chunk order (none: `len` zeros); the
/// added buffers go back to the pool.
pub(super) fn sum_in_order(parts: Vec<Vec<f32>>, len: usize) -> Vec<f32> {
    let mut parts = parts.into_iter();
    let Some(mut total) = parts.next() else {
        return vec![0f32; len];
    };
    for p in parts {
        for (x, y) in total.iter_mut().zip(&p) {
            *x += y;
        }
        F32.give_back([p]);
    }
    total
}

/// f32 accumulators for one row of sums: on the stack for the channel counts of
/// the networks, on the heap beyond. (A plain buffer, not a closure: a closure
/// body would not inherit the instruction set of the dispatched kernel.)
pub(crate) struct Accumulator {
    stack: [f32; 128],
    heap: Vec<f32>,
}

impl Accumulator {
    #[inline(always)]
    pub(crate) fn new() -> Accumulator {
        Accumulator {
            stack: [0.0; 128],
            heap: Vec::new(),
        }
    }

    #[inline(always)]
    pub(crate) fn slice(&mut self, len: usize) -> &mut [f32] {
        if len <= self.stack.len() {
            &mut self.stack[..len]
        } else {
            self.heap.resize(len, 0.0);
            &mut self.heap
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_blocked_transpose_is_the_transpose() {
        for (a, b) in [(1, 1), (3, 5), (16, 16), (17, 33), (64, 4096 / 64 + 7)] {
            let src: Vec<f32> = (0..a * b).map(|k| k as f32).collect();
            let mut dst = vec![f32::NAN; a * b];
            swap_axes(&src, a, b, 1, &mut dst);
            for i in 0..a {
                for j in 0..b {
                    assert_eq!(dst[j * a + i], src[i * b + j], "{a} × {b} at {i}, {j}");
                }
            }
        }
    }
}
