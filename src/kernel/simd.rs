//! Vector back-ends for the AO kernel: one portable scalar back-end and, on x86-64, AVX2+FMA
//! (8 lanes) and AVX-512F (16 lanes). The kernel is written once, generically over the
//! crate-private `Lanes` trait; each vector back-end is instantiated inside a
//! `#[target_feature]` function (`pub(crate) unsafe fn`), called only for a [`Backend`] the CPU
//! supports. The public API is [`Backend`] alone: the caller chooses it once, at run time
//! (the CLI through [`Backend::detect`], which honours `TERRAIN_AO_SIMD=scalar|avx2|avx512`),
//! and passes it to the kernel, which checks it ([`crate::AoKernel::with_backend`]).
//!
//! The back-ends and their operations stay private to the crate because their methods are
//! safe to call yet execute AVX2 or AVX-512 instructions: from public safe code that would be
//! an illegal instruction on a CPU without them. Inside the crate, the rule is that a vector
//! back-end's methods run only inside those `#[target_feature]` functions.
//!
//! Within one back-end every lane runs the same operations in the same order, so a cell's
//! result does not depend on which lane or strip computed it: that is what makes block layouts
//! seamless. Back-ends differ from each other by float rounding (the vector back-ends use a
//! refined hardware reciprocal square root), well inside the contract's tolerance.

/// A set of `f32` lanes and the handful of operations the AO kernel needs.
///
/// Implementations are zero-sized markers; all methods are `#[inline(always)]` so that they
/// compile with the target features of the function they are inlined into. Crate-private:
/// the vector implementations may only run inside a function compiled for their features,
/// after the CPU was checked (see the module doc).
pub(crate) trait Lanes: Copy + 'static {
    /// Number of `f32` lanes.
    const LANES: usize;
    /// The vector type.
    type V: Copy;

    /// Loads `LANES` consecutive values.
    ///
    /// # Safety
    /// `p..p + LANES` must be readable, and the CPU must support the back-end's features.
    unsafe fn load(p: *const f32) -> Self::V;
    /// Stores `LANES` consecutive values.
    ///
    /// # Safety
    /// `p..p + LANES` must be writable, and the CPU must support the back-end's features.
    unsafe fn store(p: *mut f32, v: Self::V);
    /// All lanes set to `x`.
    fn splat(x: f32) -> Self::V;
    /// `a + b`.
    fn add(a: Self::V, b: Self::V) -> Self::V;
    /// `a - b`.
    fn sub(a: Self::V, b: Self::V) -> Self::V;
    /// `a * b`.
    fn mul(a: Self::V, b: Self::V) -> Self::V;
    /// `a * b + c` (fused where the back-end has FMA).
    fn mul_add(a: Self::V, b: Self::V, c: Self::V) -> Self::V;
    /// `a / b`.
    fn div(a: Self::V, b: Self::V) -> Self::V;
    /// `sqrt(a)`.
    fn sqrt(a: Self::V) -> Self::V;
    /// `min(a, b)` for non-NaN inputs.
    fn min(a: Self::V, b: Self::V) -> Self::V;
    /// `max(a, b)`; returns `b` where `a` is NaN.
    fn max(a: Self::V, b: Self::V) -> Self::V;
    /// Whether `a > b` in any lane (false for NaN lanes).
    fn any_gt(a: Self::V, b: Self::V) -> bool;
    /// `2 dz / sqrt(h)` for `h > 0`: twice the sine of a sample (`h = dz^2 + d^2`). The
    /// doubled sine saves one multiply in the refinement of the reciprocal square root; the
    /// kernel tracks doubled horizons and halves its weights instead, which is exact.
    fn sine2(dz: Self::V, h: Self::V) -> Self::V;
    /// `Lanes::sine2` from the CPU's reciprocal-square-root estimate alone, without the
    /// Newton step: relative error at most [`APPROX_SINE_REL_ERR`] (exact on the scalar
    /// back-end). For the fast presets only.
    fn sine2_approx(dz: Self::V, h: Self::V) -> Self::V;
    /// The horizon update of the contract (rule 5): in every lane where `sin > s` (false when
    /// `sin` is NaN), `acc += (sin - s) * factor` and `s = sin`. Computed branch-free as
    /// `s' = max(sin, s)` (NaN picks `s`), `acc += (s' - s) * factor` (adds exactly 0 where
    /// the horizon did not rise), `s = s'`.
    fn horizon_step(s: &mut Self::V, acc: &mut Self::V, sin: Self::V, factor: Self::V);
}

/// Bound on the relative error of the back-ends' approximate sines (`sine2_approx`): AVX2's
/// `rsqrt` estimate is within 1.5 x 2^-12 (3.7e-4), AVX-512's `rsqrt14` within 2^-14, plus a
/// rounding or two.
pub const APPROX_SINE_REL_ERR: f32 = 4e-4;

/// Which back-end runs the kernel.
///
/// The choice is the only public handle on the vector code: the back-ends themselves and
/// their operations are private to the crate, and a kernel given a back-end this CPU lacks
/// runs the scalar one ([`crate::AoKernel::with_backend`]).
///
/// ```
/// use terrain_ao::kernel::simd::Backend;
///
/// // Scalar always runs; `detect` never picks a back-end the CPU lacks.
/// assert!(Backend::Scalar.is_supported());
/// assert!(Backend::detect().is_supported());
/// assert!(Backend::available().contains(&Backend::best()));
/// ```
///
/// Safe code cannot reach the vector back-ends, so it cannot run an instruction set the CPU
/// lacks:
///
/// ```compile_fail
/// use terrain_ao::kernel::simd::Avx512;
/// ```
///
/// ```compile_fail
/// use terrain_ao::kernel::simd::Avx2;
/// ```
///
/// ```compile_fail
/// use terrain_ao::kernel::simd::Lanes;
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum Backend {
    /// Portable scalar code (one lane).
    Scalar,
    /// AVX2 + FMA, 8 lanes (x86-64 only).
    Avx2,
    /// AVX-512F, 16 lanes (x86-64 only).
    Avx512,
}

impl Backend {
    /// Every back-end, scalar first.
    pub const ALL: [Backend; 3] = [Backend::Scalar, Backend::Avx2, Backend::Avx512];

    /// The best back-end this CPU supports, unless `TERRAIN_AO_SIMD` names another one that
    /// it supports. For the program's entry point, which reads it once and passes it on; the
    /// kernel's constructors do not read the environment.
    pub fn detect() -> Backend {
        let forced = std::env::var("TERRAIN_AO_SIMD").ok();
        let forced = forced.as_deref().map(str::to_ascii_lowercase);
        Self::ALL
            .into_iter()
            .find(|b| Some(b.name()) == forced.as_deref() && b.is_supported())
            .unwrap_or_else(Self::best)
    }

    /// The back-end's name, as `TERRAIN_AO_SIMD` spells it.
    pub fn name(self) -> &'static str {
        match self {
            Backend::Scalar => "scalar",
            Backend::Avx2 => "avx2",
            Backend::Avx512 => "avx512",
        }
    }

    /// The best back-end this CPU supports.
    pub fn best() -> Backend {
        if Backend::Avx512.is_supported() {
            Backend::Avx512
        } else if Backend::Avx2.is_supported() {
            Backend::Avx2
        } else {
            Backend::Scalar
        }
    }

    /// Whether this CPU can run the back-end.
    pub fn is_supported(self) -> bool {
        match self {
            Backend::Scalar => true,
            #[cfg(target_arch = "x86_64")]
            Backend::Avx2 => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
            }
            #[cfg(target_arch = "x86_64")]
            Backend::Avx512 => std::arch::is_x86_feature_detected!("avx512f"),
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }

    /// Every back-end this CPU supports, scalar first.
    pub fn available() -> Vec<Backend> {
        Self::ALL.into_iter().filter(|b| b.is_supported()).collect()
    }

    /// Every back-end this CPU lacks (what a test matrix cannot run here).
    pub fn lacking() -> Vec<Backend> {
        Self::ALL
            .into_iter()
            .filter(|b| !b.is_supported())
            .collect()
    }

    /// Lanes per vector.
    pub fn lanes(self) -> usize {
        match self {
            Backend::Scalar => 1,
            Backend::Avx2 => 8,
            Backend::Avx512 => 16,
        }
    }
}

/// The portable back-end: one `f32` per "vector", plain IEEE operations.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Scalar;

impl Lanes for Scalar {
    const LANES: usize = 1;
    type V = f32;

    #[inline(always)]
    unsafe fn load(p: *const f32) -> f32 {
        // SAFETY: the caller guarantees `p` is readable.
        unsafe { *p }
    }
    #[inline(always)]
    unsafe fn store(p: *mut f32, v: f32) {
        // SAFETY: the caller guarantees `p` is writable.
        unsafe { *p = v }
    }
    #[inline(always)]
    fn splat(x: f32) -> f32 {
        x
    }
    #[inline(always)]
    fn add(a: f32, b: f32) -> f32 {
        a + b
    }
    #[inline(always)]
    fn sub(a: f32, b: f32) -> f32 {
        a - b
    }
    #[inline(always)]
    fn mul(a: f32, b: f32) -> f32 {
        a * b
    }
    #[inline(always)]
    fn mul_add(a: f32, b: f32, c: f32) -> f32 {
        // Not fused: `f32::mul_add` is a slow library call on CPUs without FMA.
        a * b + c
    }
    #[inline(always)]
    fn div(a: f32, b: f32) -> f32 {
        a / b
    }
    #[inline(always)]
    fn sqrt(a: f32) -> f32 {
        a.sqrt()
    }
    #[inline(always)]
    fn min(a: f32, b: f32) -> f32 {
        if a < b {
            a
        } else {
            b
        }
    }
    #[inline(always)]
    fn max(a: f32, b: f32) -> f32 {
        if a > b {
            a
        } else {
            b
        }
    }
    #[inline(always)]
    fn any_gt(a: f32, b: f32) -> bool {
        a > b
    }
    #[inline(always)]
    fn sine2(dz: f32, h: f32) -> f32 {
        2.0 * (dz / h.sqrt())
    }
    #[inline(always)]
    fn sine2_approx(dz: f32, h: f32) -> f32 {
        Self::sine2(dz, h)
    }
    #[inline(always)]
    fn horizon_step(s: &mut f32, acc: &mut f32, sin: f32, factor: f32) {
        let ns = if sin > *s { sin } else { *s };
        *acc += (ns - *s) * factor;
        *s = ns;
    }
}

#[cfg(target_arch = "x86_64")]
pub(crate) use x86::{Avx2, Avx512};

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::Lanes;
    use std::arch::x86_64::*;

    /// AVX2 + FMA back-end, 8 lanes.
    #[derive(Debug, Clone, Copy)]
    pub(crate) struct Avx2;

    // SAFETY (for every `unsafe` block in this impl): the intrinsics need AVX2 and FMA; a value
    // of this back-end is only ever used inside functions compiled with
    // `#[target_feature(enable = "avx2,fma")]`, which are only called after
    // `Backend::Avx2.is_supported()` returned true.
    impl Lanes for Avx2 {
        const LANES: usize = 8;
        type V = __m256;

        #[inline(always)]
        unsafe fn load(p: *const f32) -> __m256 {
            // SAFETY: the caller guarantees 8 readable floats at `p`.
            unsafe { _mm256_loadu_ps(p) }
        }
        #[inline(always)]
        unsafe fn store(p: *mut f32, v: __m256) {
            // SAFETY: the caller guarantees 8 writable floats at `p`.
            unsafe { _mm256_storeu_ps(p, v) }
        }
        #[inline(always)]
        fn splat(x: f32) -> __m256 {
            // SAFETY: see the impl comment.
            unsafe { _mm256_set1_ps(x) }
        }
        #[inline(always)]
        fn add(a: __m256, b: __m256) -> __m256 {
            // SAFETY: see the impl comment.
            unsafe { _mm256_add_ps(a, b) }
        }
        #[inline(always)]
        fn sub(a: __m256, b: __m256) -> __m256 {
            // SAFETY: see the impl comment.
            unsafe { _mm256_sub_ps(a, b) }
        }
        #[inline(always)]
        fn mul(a: __m256, b: __m256) -> __m256 {
            // SAFETY: see the impl comment.
            unsafe { _mm256_mul_ps(a, b) }
        }
        #[inline(always)]
        fn mul_add(a: __m256, b: __m256, c: __m256) -> __m256 {
            // SAFETY: see the impl comment.
            unsafe { _mm256_fmadd_ps(a, b, c) }
        }
        #[inline(always)]
        fn div(a: __m256, b: __m256) -> __m256 {
            // SAFETY: see the impl comment.
            unsafe { _mm256_div_ps(a, b) }
        }
        #[inline(always)]
        fn sqrt(a: __m256) -> __m256 {
            // SAFETY: see the impl comment.
            unsafe { _mm256_sqrt_ps(a) }
        }
        #[inline(always)]
        fn min(a: __m256, b: __m256) -> __m256 {
            // SAFETY: see the impl comment.
            unsafe { _mm256_min_ps(a, b) }
        }
        #[inline(always)]
        fn max(a: __m256, b: __m256) -> __m256 {
            // SAFETY: see the impl comment.
            unsafe { _mm256_max_ps(a, b) }
        }
        #[inline(always)]
        fn any_gt(a: __m256, b: __m256) -> bool {
            // SAFETY: see the impl comment.
            unsafe { _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_GT_OQ>(a, b)) != 0 }
        }
        #[inline(always)]
        fn sine2(dz: __m256, h: __m256) -> __m256 {
            // SAFETY: see the impl comment.
            unsafe {
                // y0 = rsqrt estimate; 2 dz / sqrt(h) ~ dz y0 (3 - h y0^2) (one Newton step).
                let y = _mm256_rsqrt_ps(h);
                let e = _mm256_fnmadd_ps(_mm256_mul_ps(h, y), y, _mm256_set1_ps(3.0));
                _mm256_mul_ps(_mm256_mul_ps(dz, y), e)
            }
        }
        #[inline(always)]
        fn sine2_approx(dz: __m256, h: __m256) -> __m256 {
            // SAFETY: see the impl comment.
            unsafe { _mm256_mul_ps(_mm256_add_ps(dz, dz), _mm256_rsqrt_ps(h)) }
        }
        #[inline(always)]
        fn horizon_step(s: &mut __m256, acc: &mut __m256, sin: __m256, factor: __m256) {
            // SAFETY: see the impl comment.
            // `max_ps(sin, s)` returns its second operand, `s`, when `sin` is NaN.
            unsafe {
                let ns = _mm256_max_ps(sin, *s);
                *acc = _mm256_fmadd_ps(_mm256_sub_ps(ns, *s), factor, *acc);
                *s = ns;
            }
        }
    }

    /// AVX-512F back-end, 16 lanes.
    #[derive(Debug, Clone, Copy)]
    pub(crate) struct Avx512;

    // SAFETY (for every `unsafe` block in this impl): the intrinsics need AVX-512F; a value of
    // this back-end is only ever used inside functions compiled with
    // `#[target_feature(enable = "avx512f")]`, which are only called after
    // `Backend::Avx512.is_supported()` returned true.
    impl Lanes for Avx512 {
        const LANES: usize = 16;
        type V = __m512;

        #[inline(always)]
        unsafe fn load(p: *const f32) -> __m512 {
            // SAFETY: the caller guarantees 16 readable floats at `p`.
            unsafe { _mm512_loadu_ps(p) }
        }
        #[inline(always)]
        unsafe fn store(p: *mut f32, v: __m512) {
            // SAFETY: the caller guarantees 16 writable floats at `p`.
            unsafe { _mm512_storeu_ps(p, v) }
        }
        #[inline(always)]
        fn splat(x: f32) -> __m512 {
            // SAFETY: see the impl comment.
            unsafe { _mm512_set1_ps(x) }
        }
        #[inline(always)]
        fn add(a: __m512, b: __m512) -> __m512 {
            // SAFETY: see the impl comment.
            unsafe { _mm512_add_ps(a, b) }
        }
        #[inline(always)]
        fn sub(a: __m512, b: __m512) -> __m512 {
            // SAFETY: see the impl comment.
            unsafe { _mm512_sub_ps(a, b) }
        }
        #[inline(always)]
        fn mul(a: __m512, b: __m512) -> __m512 {
            // SAFETY: see the impl comment.
            unsafe { _mm512_mul_ps(a, b) }
        }
        #[inline(always)]
        fn mul_add(a: __m512, b: __m512, c: __m512) -> __m512 {
            // SAFETY: see the impl comment.
            unsafe { _mm512_fmadd_ps(a, b, c) }
        }
        #[inline(always)]
        fn div(a: __m512, b: __m512) -> __m512 {
            // SAFETY: see the impl comment.
            unsafe { _mm512_div_ps(a, b) }
        }
        #[inline(always)]
        fn sqrt(a: __m512) -> __m512 {
            // SAFETY: see the impl comment.
            unsafe { _mm512_sqrt_ps(a) }
        }
        #[inline(always)]
        fn min(a: __m512, b: __m512) -> __m512 {
            // SAFETY: see the impl comment.
            unsafe { _mm512_min_ps(a, b) }
        }
        #[inline(always)]
        fn max(a: __m512, b: __m512) -> __m512 {
            // SAFETY: see the impl comment.
            unsafe { _mm512_max_ps(a, b) }
        }
        #[inline(always)]
        fn any_gt(a: __m512, b: __m512) -> bool {
            // SAFETY: see the impl comment.
            unsafe { _mm512_cmp_ps_mask::<_CMP_GT_OQ>(a, b) != 0 }
        }
        #[inline(always)]
        fn sine2(dz: __m512, h: __m512) -> __m512 {
            // SAFETY: see the impl comment.
            unsafe {
                // y0 = rsqrt estimate; 2 dz / sqrt(h) ~ dz y0 (3 - h y0^2) (one Newton step).
                let y = _mm512_rsqrt14_ps(h);
                let e = _mm512_fnmadd_ps(_mm512_mul_ps(h, y), y, _mm512_set1_ps(3.0));
                _mm512_mul_ps(_mm512_mul_ps(dz, y), e)
            }
        }
        #[inline(always)]
        fn sine2_approx(dz: __m512, h: __m512) -> __m512 {
            // SAFETY: see the impl comment.
            unsafe { _mm512_mul_ps(_mm512_add_ps(dz, dz), _mm512_rsqrt14_ps(h)) }
        }
        #[inline(always)]
        fn horizon_step(s: &mut __m512, acc: &mut __m512, sin: __m512, factor: __m512) {
            // SAFETY: see the impl comment.
            // `max_ps(sin, s)` returns its second operand, `s`, when `sin` is NaN.
            unsafe {
                let ns = _mm512_max_ps(sin, *s);
                *acc = _mm512_fmadd_ps(_mm512_sub_ps(ns, *s), factor, *acc);
                *s = ns;
            }
        }
    }
}
