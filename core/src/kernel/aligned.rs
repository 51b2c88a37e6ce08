//! A zero-initialised f32 buffer that starts on a cache line.
//!
//! Every row the kernel keeps is a whole number of 16-float vectors, so with the buffer's start
//! on a 64-byte boundary no AVX-512 load or store is split across two cache lines (a `Vec<f32>`
//! is only guaranteed 4-byte alignment, and the allocator's 16 bytes make most of them split).

use std::ops::{Deref, DerefMut};

use bytemuck::{Pod, Zeroable};

/// One cache line of floats.
#[derive(Clone, Copy, Debug, Pod, Zeroable)]
#[repr(C, align(64))]
struct Line([f32; 16]);

/// `len` floats on whole cache lines, used as a `[f32]`.
#[derive(Clone, Debug, Default)]
pub struct AlignedBuf {
    lines: Vec<Line>,
    len: usize,
}

impl AlignedBuf {
    /// `len` zeros.
    pub fn zeroed(len: usize) -> Self {
        Self {
            lines: vec![Line([0.0; 16]); len.div_ceil(16)],
            len,
        }
    }
}

impl Deref for AlignedBuf {
    type Target = [f32];
    fn deref(&self) -> &[f32] {
        &bytemuck::cast_slice(&self.lines)[..self.len]
    }
}

impl DerefMut for AlignedBuf {
    fn deref_mut(&mut self) -> &mut [f32] {
        &mut bytemuck::cast_slice_mut(&mut self.lines)[..self.len]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn starts_on_a_cache_line_and_holds_exactly_len_zeros() {
        for len in [0, 1, 15, 16, 17, 1000] {
            let mut buf = AlignedBuf::zeroed(len);
            assert_eq!(buf.len(), len);
            assert!(buf.iter().all(|&v| v == 0.0));
            assert_eq!(buf.as_ptr() as usize % 64, 0);
            if len > 0 {
                buf[len - 1] = 2.0;
                assert_eq!(buf.clone()[len - 1], 2.0);
            }
        }
    }
}
