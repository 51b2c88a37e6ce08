//! The vector instruction sets the kernel runs on, chosen once at run time.
//!
//! The committed build targets baseline x86-64 (so every machine runs the same binary), which
//! gives the compiler only SSE2. The kernel's loops are therefore written once, generically over
//! [`Simd`], and instantiated inside functions compiled with `#[target_feature]` for AVX-512 and
//! for AVX2 + FMA; [`Isa::detect`] picks the best one the CPU has. A value of a `Simd` type is a
//! proof token: it is only constructed after the matching runtime check, which is what makes the
//! intrinsics inside its methods sound to call.

/// The instruction set a kernel call runs with.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Isa {
    /// AVX-512F and DQ: 16 f32 lanes, 32 registers.
    Avx512,
    /// AVX2 with FMA: 8 f32 lanes, 16 registers.
    Avx2,
    /// Plain Rust over 8-lane arrays (SSE2 after auto-vectorisation); any CPU.
    Portable,
}

/// The environment variable that pins a lower instruction set than the CPU's best
/// (`avx2` or `portable`), so a run reproduces the floating-point results of another machine.
pub const ISA_VARIABLE: &str = "QBATCH_ISA";

impl Isa {
    /// The instruction set the kernel runs on: the one named by [`ISA_VARIABLE`] when this CPU
    /// supports it, otherwise the best this CPU supports.
    pub fn detect() -> Self {
        let pinned = std::env::var(ISA_VARIABLE).ok();
        pinned
            .as_deref()
            .and_then(Isa::from_name)
            .filter(|isa| isa.is_supported())
            .unwrap_or_else(Isa::cpu_best)
    }

    /// The instruction set of this name (`avx512`, `avx2`, `portable`).
    pub fn from_name(name: &str) -> Option<Self> {
        match name.trim() {
            "avx512" => Some(Isa::Avx512),
            "avx2" | "avx2+fma" => Some(Isa::Avx2),
            "portable" => Some(Isa::Portable),
            _ => None,
        }
    }

    /// The best instruction set this CPU supports.
    fn cpu_best() -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f")
                && std::arch::is_x86_feature_detected!("avx512dq")
            {
                return Isa::Avx512;
            }
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                return Isa::Avx2;
            }
        }
        Isa::Portable
    }

    /// Whether this CPU can run `self`.
    pub fn is_supported(self) -> bool {
        match self {
            Isa::Portable => true,
            Isa::Avx2 => matches!(Isa::cpu_best(), Isa::Avx2 | Isa::Avx512),
            Isa::Avx512 => Isa::cpu_best() == Isa::Avx512,
        }
    }

    /// Every instruction set this CPU can run, best first.
    pub fn supported() -> Vec<Isa> {
        [Isa::Avx512, Isa::Avx2, Isa::Portable]
            .into_iter()
            .filter(|isa| isa.is_supported())
            .collect()
    }

    /// The name used in benchmark reports.
    pub fn name(self) -> &'static str {
        match self {
            Isa::Avx512 => "avx512",
            Isa::Avx2 => "avx2+fma",
            Isa::Portable => "portable",
        }
    }
}

/// One f32 vector type and its operations. All methods are `#[inline(always)]` so they fold
/// into the `#[target_feature]` function that instantiates the generic kernel.
pub trait Simd: Copy + Send + Sync {
    /// f32 lanes per vector.
    const LANES: usize;
    /// The vector.
    type V: Copy;
    /// Every lane `x`.
    fn splat(self, x: f32) -> Self::V;
    /// The first `LANES` values of `s` (panics when shorter).
    fn load(self, s: &[f32]) -> Self::V;
    /// Writes the vector to the first `LANES` values of `s` (panics when shorter).
    fn store(self, s: &mut [f32], v: Self::V);
    /// `LANES` values from `p`, unchecked: for the innermost loops, whose extents are checked
    /// once up front.
    ///
    /// # Safety
    /// `p .. p + LANES` must be valid for reads.
    unsafe fn load_ptr(self, p: *const f32) -> Self::V;
    /// Writes the vector to `p .. p + LANES`, unchecked.
    ///
    /// # Safety
    /// `p .. p + LANES` must be valid for writes.
    unsafe fn store_ptr(self, p: *mut f32, v: Self::V);
    /// `a + b`.
    fn add(self, a: Self::V, b: Self::V) -> Self::V;
    /// `a − b`.
    fn sub(self, a: Self::V, b: Self::V) -> Self::V;
    /// `a · b`.
    fn mul(self, a: Self::V, b: Self::V) -> Self::V;
    /// `a · b + c`, fused where the hardware has it.
    fn fma(self, a: Self::V, b: Self::V, c: Self::V) -> Self::V;
    /// Lane-wise minimum.
    fn min(self, a: Self::V, b: Self::V) -> Self::V;
    /// Lane-wise maximum.
    fn max(self, a: Self::V, b: Self::V) -> Self::V;
    /// 1 in every lane where `a > 0`, 0 elsewhere (the rectifier's derivative).
    fn positive(self, a: Self::V) -> Self::V;
    /// `x` with its magnitude limited to `limit` (≥ 0) and its sign kept.
    fn clamp_magnitude(self, x: Self::V, limit: f32) -> Self::V {
        self.min(self.max(x, self.splat(-limit)), self.splat(limit))
    }
    /// `a / b`, to about one f32 ulp (hardware estimate plus a Newton step where available).
    fn div(self, a: Self::V, b: Self::V) -> Self::V;
    /// The sum of the lanes.
    fn reduce_sum(self, a: Self::V) -> f32;
    /// The minimum of the lanes.
    fn reduce_min(self, a: Self::V) -> f32;
}

/// The portable fallback: 8-lane arrays the compiler vectorises with whatever it has.
#[derive(Clone, Copy, Debug)]
pub struct Portable;

impl Simd for Portable {
    const LANES: usize = 8;
    type V = [f32; 8];
    #[inline(always)]
    fn splat(self, x: f32) -> Self::V {
        [x; 8]
    }
    #[inline(always)]
    fn load(self, s: &[f32]) -> Self::V {
        s[..8].try_into().unwrap()
    }
    #[inline(always)]
    fn store(self, s: &mut [f32], v: Self::V) {
        s[..8].copy_from_slice(&v);
    }
    #[inline(always)]
    unsafe fn load_ptr(self, p: *const f32) -> Self::V {
        // SAFETY: the caller guarantees 8 readable values at `p`.
        unsafe { std::ptr::read_unaligned(p as *const [f32; 8]) }
    }
    #[inline(always)]
    unsafe fn store_ptr(self, p: *mut f32, v: Self::V) {
        // SAFETY: the caller guarantees 8 writable values at `p`.
        unsafe { std::ptr::write_unaligned(p as *mut [f32; 8], v) }
    }
    #[inline(always)]
    fn add(self, mut a: Self::V, b: Self::V) -> Self::V {
        for k in 0..8 {
            a[k] += b[k];
        }
        a
    }
    #[inline(always)]
    fn sub(self, mut a: Self::V, b: Self::V) -> Self::V {
        for k in 0..8 {
            a[k] -= b[k];
        }
        a
    }
    #[inline(always)]
    fn mul(self, mut a: Self::V, b: Self::V) -> Self::V {
        for k in 0..8 {
            a[k] *= b[k];
        }
        a
    }
    #[inline(always)]
    fn fma(self, a: Self::V, b: Self::V, c: Self::V) -> Self::V {
        // Unfused: without the FMA feature `mul_add` is a slow library call.
        let mut r = c;
        for k in 0..8 {
            r[k] += a[k] * b[k];
        }
        r
    }
    #[inline(always)]
    fn min(self, mut a: Self::V, b: Self::V) -> Self::V {
        for k in 0..8 {
            a[k] = if b[k] < a[k] { b[k] } else { a[k] };
        }
        a
    }
    #[inline(always)]
    fn max(self, mut a: Self::V, b: Self::V) -> Self::V {
        for k in 0..8 {
            a[k] = if b[k] > a[k] { b[k] } else { a[k] };
        }
        a
    }
    #[inline(always)]
    fn positive(self, mut a: Self::V) -> Self::V {
        for x in &mut a {
            *x = f32::from(*x > 0.0);
        }
        a
    }
    #[inline(always)]
    fn div(self, mut a: Self::V, b: Self::V) -> Self::V {
        for k in 0..8 {
            a[k] /= b[k];
        }
        a
    }
    #[inline(always)]
    fn reduce_sum(self, a: Self::V) -> f32 {
        a.iter().sum()
    }
    #[inline(always)]
    fn reduce_min(self, a: Self::V) -> f32 {
        a.iter().copied().fold(f32::INFINITY, f32::min)
    }
}

#[cfg(target_arch = "x86_64")]
pub use x86::{Avx2, Avx512};

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::Simd;
    use std::arch::x86_64::*;

    /// AVX2 + FMA, 8 lanes. Construct only through [`Avx2::new`].
    #[derive(Clone, Copy, Debug)]
    pub struct Avx2(());

    impl Avx2 {
        /// The token, when the CPU has AVX2 and FMA.
        pub fn new() -> Option<Self> {
            (is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma"))
                .then_some(Avx2(()))
        }
    }

    // SAFETY (every `unsafe` block below): an `Avx2` value exists only after `Avx2::new` saw
    // AVX2 and FMA on this CPU; loads and stores go through slices whose length is checked.
    impl Simd for Avx2 {
        const LANES: usize = 8;
        type V = __m256;
        #[inline(always)]
        fn splat(self, x: f32) -> __m256 {
            unsafe { _mm256_set1_ps(x) }
        }
        #[inline(always)]
        fn load(self, s: &[f32]) -> __m256 {
            let s = &s[..8];
            unsafe { _mm256_loadu_ps(s.as_ptr()) }
        }
        #[inline(always)]
        fn store(self, s: &mut [f32], v: __m256) {
            let s = &mut s[..8];
            unsafe { _mm256_storeu_ps(s.as_mut_ptr(), v) }
        }
        #[inline(always)]
        unsafe fn load_ptr(self, p: *const f32) -> __m256 {
            // SAFETY: the caller guarantees 8 readable values at `p`.
            unsafe { _mm256_loadu_ps(p) }
        }
        #[inline(always)]
        unsafe fn store_ptr(self, p: *mut f32, v: __m256) {
            // SAFETY: the caller guarantees 8 writable values at `p`.
            unsafe { _mm256_storeu_ps(p, v) }
        }
        #[inline(always)]
        fn add(self, a: __m256, b: __m256) -> __m256 {
            unsafe { _mm256_add_ps(a, b) }
        }
        #[inline(always)]
        fn sub(self, a: __m256, b: __m256) -> __m256 {
            unsafe { _mm256_sub_ps(a, b) }
        }
        #[inline(always)]
        fn mul(self, a: __m256, b: __m256) -> __m256 {
            unsafe { _mm256_mul_ps(a, b) }
        }
        #[inline(always)]
        fn fma(self, a: __m256, b: __m256, c: __m256) -> __m256 {
            unsafe { _mm256_fmadd_ps(a, b, c) }
        }
        #[inline(always)]
        fn min(self, a: __m256, b: __m256) -> __m256 {
            unsafe { _mm256_min_ps(a, b) }
        }
        #[inline(always)]
        fn max(self, a: __m256, b: __m256) -> __m256 {
            unsafe { _mm256_max_ps(a, b) }
        }
        #[inline(always)]
        fn positive(self, a: __m256) -> __m256 {
            unsafe {
                let mask = _mm256_cmp_ps::<_CMP_GT_OQ>(a, _mm256_setzero_ps());
                _mm256_and_ps(mask, _mm256_set1_ps(1.0))
            }
        }
        #[inline(always)]
        fn div(self, a: __m256, b: __m256) -> __m256 {
            // 12-bit estimate, one Newton step (r' = r·(2 − b·r)): about 23 bits.
            unsafe {
                let r = _mm256_rcp_ps(b);
                let r = _mm256_mul_ps(r, _mm256_fnmadd_ps(b, r, _mm256_set1_ps(2.0)));
                _mm256_mul_ps(a, r)
            }
        }
        #[inline(always)]
        fn reduce_sum(self, a: __m256) -> f32 {
            unsafe {
                let s = _mm_add_ps(_mm256_castps256_ps128(a), _mm256_extractf128_ps(a, 1));
                let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
                let s = _mm_add_ss(s, _mm_shuffle_ps(s, s, 1));
                _mm_cvtss_f32(s)
            }
        }
        #[inline(always)]
        fn reduce_min(self, a: __m256) -> f32 {
            unsafe {
                let s = _mm_min_ps(_mm256_castps256_ps128(a), _mm256_extractf128_ps(a, 1));
                let s = _mm_min_ps(s, _mm_movehl_ps(s, s));
                let s = _mm_min_ss(s, _mm_shuffle_ps(s, s, 1));
                _mm_cvtss_f32(s)
            }
        }
    }

    /// AVX-512F and DQ, 16 lanes. Construct only through [`Avx512::new`].
    #[derive(Clone, Copy, Debug)]
    pub struct Avx512(());

    impl Avx512 {
        /// The token, when the CPU has AVX-512F and AVX-512DQ.
        pub fn new() -> Option<Self> {
            (is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("avx512dq"))
                .then_some(Avx512(()))
        }
    }

    // SAFETY (every `unsafe` block below): an `Avx512` value exists only after `Avx512::new`
    // saw AVX-512F and DQ on this CPU; loads and stores go through slices whose length is
    // checked.
    impl Simd for Avx512 {
        const LANES: usize = 16;
        type V = __m512;
        #[inline(always)]
        fn splat(self, x: f32) -> __m512 {
            unsafe { _mm512_set1_ps(x) }
        }
        #[inline(always)]
        fn load(self, s: &[f32]) -> __m512 {
            let s = &s[..16];
            unsafe { _mm512_loadu_ps(s.as_ptr()) }
        }
        #[inline(always)]
        fn store(self, s: &mut [f32], v: __m512) {
            let s = &mut s[..16];
            unsafe { _mm512_storeu_ps(s.as_mut_ptr(), v) }
        }
        #[inline(always)]
        unsafe fn load_ptr(self, p: *const f32) -> __m512 {
            // SAFETY: the caller guarantees 16 readable values at `p`.
            unsafe { _mm512_loadu_ps(p) }
        }
        #[inline(always)]
        unsafe fn store_ptr(self, p: *mut f32, v: __m512) {
            // SAFETY: the caller guarantees 16 writable values at `p`.
            unsafe { _mm512_storeu_ps(p, v) }
        }
        #[inline(always)]
        fn add(self, a: __m512, b: __m512) -> __m512 {
            unsafe { _mm512_add_ps(a, b) }
        }
        #[inline(always)]
        fn sub(self, a: __m512, b: __m512) -> __m512 {
            unsafe { _mm512_sub_ps(a, b) }
        }
        #[inline(always)]
        fn mul(self, a: __m512, b: __m512) -> __m512 {
            unsafe { _mm512_mul_ps(a, b) }
        }
        #[inline(always)]
        fn fma(self, a: __m512, b: __m512, c: __m512) -> __m512 {
            unsafe { _mm512_fmadd_ps(a, b, c) }
        }
        #[inline(always)]
        fn min(self, a: __m512, b: __m512) -> __m512 {
            unsafe { _mm512_min_ps(a, b) }
        }
        #[inline(always)]
        fn max(self, a: __m512, b: __m512) -> __m512 {
            unsafe { _mm512_max_ps(a, b) }
        }
        #[inline(always)]
        fn positive(self, a: __m512) -> __m512 {
            unsafe {
                let mask = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(a, _mm512_setzero_ps());
                _mm512_maskz_mov_ps(mask, _mm512_set1_ps(1.0))
            }
        }
        #[inline(always)]
        fn clamp_magnitude(self, x: __m512, limit: f32) -> __m512 {
            // VRANGEPS, imm 0b00_10: the smaller magnitude of the two, with the sign of `x`.
            unsafe { _mm512_range_ps::<0b0010>(x, _mm512_set1_ps(limit)) }
        }
        #[inline(always)]
        fn div(self, a: __m512, b: __m512) -> __m512 {
            // 14-bit estimate, one Newton step: about 28 bits, so rounding-level accuracy.
            unsafe {
                let r = _mm512_rcp14_ps(b);
                let r = _mm512_mul_ps(r, _mm512_fnmadd_ps(b, r, _mm512_set1_ps(2.0)));
                _mm512_mul_ps(a, r)
            }
        }
        #[inline(always)]
        fn reduce_sum(self, a: __m512) -> f32 {
            unsafe { _mm512_reduce_add_ps(a) }
        }
        #[inline(always)]
        fn reduce_min(self, a: __m512) -> f32 {
            unsafe { _mm512_reduce_min_ps(a) }
        }
    }
}

/// Vector tanh: the same rational fit as [`crate::kernel::fast_tanh`].
#[inline(always)]
pub fn tanh<S: Simd>(s: S, x: S::V) -> S::V {
    use super::tanh_coefficients::*;
    let x = s.clamp_magnitude(x, CLAMP);
    let x2 = s.mul(x, x);
    let p = s.fma(x2, s.splat(P4), s.splat(P3));
    let p = s.fma(x2, p, s.splat(P2));
    let p = s.fma(x2, p, s.splat(P1));
    let p = s.fma(x2, p, s.splat(P0));
    let p = s.mul(x, p);
    let q = s.fma(x2, s.splat(Q3), s.splat(Q2));
    let q = s.fma(x2, q, s.splat(Q1));
    let q = s.fma(x2, q, s.splat(1.0));
    s.div(p, q)
}

/// Vector logistic sigmoid as `½ + ½·tanh(x/2)`, which needs no exponential and cannot produce
/// denormals when it saturates.
#[inline(always)]
pub fn sigmoid<S: Simd>(s: S, x: S::V) -> S::V {
    let half = s.splat(0.5);
    s.fma(half, tanh(s, s.mul(half, x)), half)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernel::fast_tanh;

    /// The vector tanh of every instruction set against `f64::tanh`, inside and beyond the clamp,
    /// of both signs: within the rational fit's bound, as the scalar [`fast_tanh`] is.
    fn check<S: Simd>(s: S) {
        let mut x = vec![0.0f32; 4096];
        for (i, v) in x.iter_mut().enumerate() {
            *v = (i as f32 - 2048.0) * 0.01;
        }
        let mut y = vec![0.0f32; S::LANES];
        for chunk in x.chunks_exact(S::LANES) {
            s.store(&mut y, tanh(s, s.load(chunk)));
            for (&xi, &yi) in chunk.iter().zip(&y) {
                let exact = f64::from(xi).tanh();
                assert!((f64::from(yi) - exact).abs() <= 6e-7, "tanh({xi}) = {yi}");
                assert!((f64::from(fast_tanh(xi)) - exact).abs() <= 6e-7);
                assert!(
                    yi.abs() <= 1.0 && (yi >= 0.0) == (xi >= 0.0),
                    "tanh({xi}) = {yi}"
                );
            }
        }
    }

    #[test]
    fn vector_tanh_is_within_the_fits_bound_on_every_instruction_set() {
        check(Portable);
        #[cfg(target_arch = "x86_64")]
        {
            if let Some(s) = Avx2::new() {
                // SAFETY: the token proves the CPU has AVX2 and FMA.
                unsafe { check_avx2(s) };
            }
            if let Some(s) = Avx512::new() {
                // SAFETY: the token proves the CPU has AVX-512F and DQ.
                unsafe { check_avx512(s) };
            }
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    fn check_avx2(s: Avx2) {
        check(s);
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx512dq,avx2,fma")]
    fn check_avx512(s: Avx512) {
        check(s);
    }
}
