//! Buffers kept for reuse between the steps of a run: a fresh buffer of a few
//! megabytes costs page faults and the kernel's zeroing of every page (mimalloc
//! hands large frees back to the system), and a training iteration makes
//! hundreds of them — the conv backward's tiles and partial gradients, and each
//! conv geometry's entries. Shared by all threads: a buffer made on one thread
//! is often finished with on another. A buffer is taken as a [`Pooled`], which
//! knows its shape and goes back to its pool when dropped.

use std::ops::{Deref, DerefMut};
use std::sync::Mutex;

/// A pool of `Vec<T>` buffers, at most `kept` of them and `max_bytes` in all.
pub(crate) struct BufferPool<T> {
    buffers: Mutex<Vec<Vec<T>>>,
    kept: usize,
    max_bytes: usize,
}

/// The f32 buffers: conv backward tiles and gradients, geometry coefficients.
pub(crate) static F32: BufferPool<f32> = BufferPool::new(48, 512 << 20);

/// The u32 buffers: geometry entries and cell offsets.
pub(crate) static U32: BufferPool<u32> = BufferPool::new(32, 256 << 20);

/// A pool's buffer of `rows × cols` elements (row-major), given back to its
/// pool when dropped; it reads and writes as a slice.
pub struct Pooled<T: Copy + Default + 'static> {
    data: Vec<T>,
    cols: usize,
    pool: &'static BufferPool<T>,
}

impl<T: Copy + Default> Pooled<T> {
    /// Rows (the length over `cols`).
    pub fn rows(&self) -> usize {
        self.data.len() / self.cols.max(1)
    }

    /// The buffer as a plain vector, no longer returned to the pool by itself
    /// (a result handed out of the library).
    pub fn into_vec(mut self) -> Vec<T> {
        std::mem::take(&mut self.data)
    }

    /// Keeps the first `rows` rows.
    pub fn truncate_rows(&mut self, rows: usize) {
        self.data.truncate(rows * self.cols);
    }
}

impl<T: Copy + Default> Deref for Pooled<T> {
    type Target = [T];
    fn deref(&self) -> &[T] {
        &self.data
    }
}

impl<T: Copy + Default> DerefMut for Pooled<T> {
    fn deref_mut(&mut self) -> &mut [T] {
        &mut self.data
    }
}

impl<T: Copy + Default> Drop for Pooled<T> {
    fn drop(&mut self) {
        self.pool.give_back([std::mem::take(&mut self.data)]);
    }
}

impl<T: Copy + Default> Clone for Pooled<T> {
    fn clone(&self) -> Self {
        let mut data = self.pool.take(self.data.len(), false);
        data.copy_from_slice(&self.data);
        Pooled {
            data,
            cols: self.cols,
            pool: self.pool,
        }
    }
}

impl Default for Pooled<f32> {
    fn default() -> Self {
        F32.buffer(0, false)
    }
}

impl Default for Pooled<u32> {
    fn default() -> Self {
        U32.buffer(0, false)
    }
}

impl<T: Copy + Default + std::fmt::Debug> std::fmt::Debug for Pooled<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Pooled({} × {})", self.rows(), self.cols)
    }
}

impl<T: Copy + Default> BufferPool<T> {
    /// A [`Pooled`] buffer of `rows × cols` elements, zeroed when asked (else
    /// its contents are unspecified): see [`BufferPool::take`].
    pub(crate) fn matrix(&'static self, rows: usize, cols: usize, zeroed: bool) -> Pooled<T> {
        self.adopt(self.take(rows * cols, zeroed), cols)
    }

    /// `data` (rows of `cols` elements), given back to this pool when the
    /// [`Pooled`] drops: a buffer that came out of a function as a vector.
    pub(crate) fn adopt(&'static self, data: Vec<T>, cols: usize) -> Pooled<T> {
        Pooled {
            data,
            cols,
            pool: self,
        }
    }

    /// A [`Pooled`] buffer of `len` elements (a column: `len × 1`).
    pub(crate) fn buffer(&'static self, len: usize, zeroed: bool) -> Pooled<T> {
        self.matrix(len, 1, zeroed)
    }

    const fn new(kept: usize, max_bytes: usize) -> BufferPool<T> {
        BufferPool {
            buffers: Mutex::new(Vec::new()),
            kept,
            max_bytes,
        }
    }

    /// A buffer of `len` elements, its contents `T::default()` when `zeroed`,
    /// unspecified otherwise. The smallest kept buffer that holds `len` is
    /// taken (else the largest, grown): the buffers of one pass differ by 20× in
    /// size, and a small one handed to a large request would allocate the
    /// fresh pages the pool is there to avoid.
    pub(crate) fn take(&self, len: usize, zeroed: bool) -> Vec<T> {
        if len == 0 {
            // An empty slot (a net without a bundle's output) keeps no buffer from others.
            return Vec::new();
        }
        let reused = self.buffers.lock().ok().and_then(|mut p| {
            let best = (0..p.len())
                .filter(|&i| p[i].capacity() >= len)
                .min_by_key(|&i| p[i].capacity())
                .or_else(|| (0..p.len()).max_by_key(|&i| p[i].capacity()))?;
            Some(p.swap_remove(best))
        });
        let Some(mut v) = reused else {
            // Fresh pages come zeroed from the allocator: no second pass over them.
            return vec![T::default(); len];
        };
        if zeroed {
            v.clear();
        }
        v.resize(len, T::default());
        v
    }

    /// Keeps `bufs` for reuse, as many as the pool's bounds allow.
    pub(crate) fn give_back(&self, bufs: impl IntoIterator<Item = Vec<T>>) {
        let Ok(mut p) = self.buffers.lock() else {
            return;
        };
        let size = size_of::<T>();
        let mut bytes: usize = p.iter().map(|b| b.capacity() * size).sum();
        for b in bufs {
            let more = b.capacity() * size;
            if p.len() < self.kept && more > 0 && bytes + more <= self.max_bytes {
                bytes += more;
                p.push(b);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_best_fitting_buffer_comes_back_zeroed_when_asked() {
        let pool: BufferPool<f32> = BufferPool::new(3, 1 << 20);
        let mut small = pool.take(10, false);
        small.fill(7.0);
        let big = pool.take(1000, false);
        pool.give_back([small, big]);
        // The 10-element buffer fits 8; its old contents are gone when zeroed.
        let v = pool.take(8, true);
        assert!(v.capacity() < 1000 && v.iter().all(|&x| x == 0.0));
        let w = pool.take(500, false);
        assert!(w.capacity() >= 1000 && w.len() == 500);
        // Past its byte bound the pool keeps nothing more.
        pool.give_back([vec![0f32; 1 << 19]]);
        assert!(pool.buffers.lock().unwrap().is_empty());
    }
}
