//! Packed weights and the matrix-multiply kernels of the engine.
//!
//! A Linear layer `y = x W^T + b` (W stored `[out, in]`) is packed once at load into column
//! panels of `nr` outputs, `nr` being the panel width of the kernel that will run it
//! ([`Kernel::panel_width`]): panel `p` holds `W[p*nr + j][k]` at `[k][j]`, zero-padded past
//! `out`. Every kernel computes every output element as one fused multiply-add chain that starts
//! from the bias and runs over `k = 0, 1, ..., in-1` in order. That order does not depend on the
//! number of rows, on which tile a row falls in, on the panel width or on the instruction set, so
//! the AVX-512, AVX2 + FMA, NEON and portable kernels give the same bits, and the engine's
//! results are independent of batch size and batch composition.

use std::alloc::{alloc_zeroed, dealloc, Layout};

/// Byte budget for the rows of `x` kept hot while all panels stream past them.
const ROW_BLOCK_BYTES: usize = 1 << 20;

/// A zero-initialised, 64-byte aligned buffer of plain values.
pub(crate) struct AlignedVec<T: Copy> {
    ptr: *mut T,
    len: usize,
}

// SAFETY: the buffer is uniquely owned plain data.
unsafe impl<T: Copy + Send> Send for AlignedVec<T> {}
// SAFETY: shared access only reads.
unsafe impl<T: Copy + Sync> Sync for AlignedVec<T> {}

impl<T: Copy> AlignedVec<T> {
    fn layout(len: usize) -> Layout {
        Layout::from_size_align((len * std::mem::size_of::<T>()).max(64), 64)
            .expect("buffer size overflows")
    }

    /// `len` zero values (all-zero bits are a valid value for the types used here); aborts when
    /// the memory cannot be had (for sizes the library chose itself).
    pub(crate) fn zeroed(len: usize) -> Self {
        let layout = Self::layout(len);
        // SAFETY: the layout has a non-zero size.
        let ptr = unsafe { alloc_zeroed(layout) } as *mut T;
        if ptr.is_null() {
            std::alloc::handle_alloc_error(layout);
        }
        AlignedVec { ptr, len }
    }

    /// [`Self::zeroed`] for sizes that come from a model file: an error naming `what` when the
    /// size overflows or the memory cannot be had.
    pub(crate) fn try_zeroed(len: usize, what: &str) -> crate::Result<Self> {
        let layout = len
            .checked_mul(std::mem::size_of::<T>())
            .and_then(|bytes| Layout::from_size_align(bytes.max(64), 64).ok())
            .ok_or_else(|| crate::memory::out_of_memory::<T>(len, what))?;
        // SAFETY: the layout has a non-zero size.
        let ptr = unsafe { alloc_zeroed(layout) } as *mut T;
        if ptr.is_null() {
            return Err(crate::memory::out_of_memory::<T>(len, what));
        }
        Ok(AlignedVec { ptr, len })
    }

    /// The values.
    pub(crate) fn as_slice(&self) -> &[T] {
        // SAFETY: `ptr` holds `len` initialised values.
        unsafe { std::slice::from_raw_parts(self.ptr, self.len) }
    }

    /// The values, mutably.
    pub(crate) fn as_mut_slice(&mut self) -> &mut [T] {
        // SAFETY: `ptr` holds `len` initialised values, uniquely borrowed.
        unsafe { std::slice::from_raw_parts_mut(self.ptr, self.len) }
    }

    /// Number of values.
    pub(crate) fn len(&self) -> usize {
        self.len
    }
}

impl<T: Copy> Drop for AlignedVec<T> {
    fn drop(&mut self) {
        // SAFETY: allocated in `zeroed` with the same layout.
        unsafe { dealloc(self.ptr as *mut u8, Self::layout(self.len)) }
    }
}

/// How packed weights are stored (computation is always f32).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub enum WeightStorage {
    /// 32-bit floats: exactly the file's values.
    #[default]
    F32,
    /// IEEE half precision: half the memory traffic, values rounded to 11 significant bits.
    F16,
    /// bfloat16: half the memory traffic, values rounded to 8 significant bits.
    BF16,
}

/// The matrix-multiply kernel an engine runs, chosen at run time from the CPU's features.
///
/// Every kernel computes the same bits (see the module documentation of [`crate::engine`]); they
/// differ only in speed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Kernel {
    /// x86-64 with AVX-512F: 6 x 64 register tiles of 16-lane vectors.
    Avx512,
    /// x86-64 with AVX2, FMA and F16C: 6 x 16 register tiles of 8-lane vectors.
    Avx2,
    /// AArch64 NEON (f32 and bf16 weights; f16 weights run the portable kernel).
    Neon,
    /// Plain Rust for any target (fused multiply-add through `f32::mul_add`).
    Portable,
}

impl Kernel {
    /// Every kernel, fastest first.
    pub const ALL: [Kernel; 4] = [Kernel::Avx512, Kernel::Avx2, Kernel::Neon, Kernel::Portable];

    /// The fastest kernel this CPU supports.
    pub fn detect() -> Self {
        Self::ALL
            .into_iter()
            .find(|k| k.supported())
            .unwrap_or(Kernel::Portable)
    }

    /// Whether this CPU can run the kernel (the portable one runs everywhere).
    pub fn supported(self) -> bool {
        match self {
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx512 => std::arch::is_x86_feature_detected!("avx512f"),
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx2 => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
                    && std::arch::is_x86_feature_detected!("f16c")
            }
            #[cfg(target_arch = "aarch64")]
            Kernel::Neon => std::arch::is_aarch64_feature_detected!("neon"),
            Kernel::Portable => true,
            #[allow(unreachable_patterns)]
            _ => false,
        }
    }

    /// Outputs per packed weight panel for this kernel.
    pub fn panel_width(self) -> usize {
        match self {
            Kernel::Avx512 => 64,
            Kernel::Avx2 | Kernel::Neon | Kernel::Portable => 16,
        }
    }

    /// A short lowercase name: `avx512`, `avx2`, `neon` or `portable`.
    pub fn name(self) -> &'static str {
        match self {
            Kernel::Avx512 => "avx512",
            Kernel::Avx2 => "avx2",
            Kernel::Neon => "neon",
            Kernel::Portable => "portable",
        }
    }
}

impl std::fmt::Display for Kernel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

enum PanelData {
    F32(AlignedVec<f32>),
    F16(AlignedVec<u16>),
    BF16(AlignedVec<u16>),
}

/// One Linear layer, packed for one kernel.
pub(crate) struct PackedLinear {
    /// Inputs.
    pub k: usize,
    /// Outputs.
    pub n: usize,
    /// The kernel the panels are laid out for.
    kernel: Kernel,
    panels: usize,
    data: PanelData,
    /// Bias, zero-padded to `panels * nr` (always f32).
    bias: AlignedVec<f32>,
}

impl PackedLinear {
    /// Packs `weight` (`[n, k]`, row-major, PyTorch layout) and `bias` (`[n]`) for `kernel`.
    pub(crate) fn pack(
        weight: &[f32],
        bias: &[f32],
        n: usize,
        k: usize,
        storage: WeightStorage,
        kernel: Kernel,
    ) -> Self {
        assert_eq!(weight.len(), n * k, "weight shape");
        assert_eq!(bias.len(), n, "bias shape");
        let nr = kernel.panel_width();
        let panels = n.div_ceil(nr);
        let mut b = AlignedVec::<f32>::zeroed(panels * nr);
        b.as_mut_slice()[..n].copy_from_slice(bias);
        let index = |p: usize, kk: usize, j: usize| (p * k + kk) * nr + j;
        let mut packed = vec![0f32; panels * k * nr];
        for o in 0..n {
            let (p, j) = (o / nr, o % nr);
            for kk in 0..k {
                packed[index(p, kk, j)] = weight[o * k + kk];
            }
        }
        let data = match storage {
            WeightStorage::F32 => {
                let mut v = AlignedVec::<f32>::zeroed(packed.len());
                v.as_mut_slice().copy_from_slice(&packed);
                PanelData::F32(v)
            }
            WeightStorage::F16 => {
                let mut v = AlignedVec::<u16>::zeroed(packed.len());
                for (d, s) in v.as_mut_slice().iter_mut().zip(&packed) {
                    *d = half::f16::from_f32(*s).to_bits();
                }
                PanelData::F16(v)
            }
            WeightStorage::BF16 => {
                let mut v = AlignedVec::<u16>::zeroed(packed.len());
                for (d, s) in v.as_mut_slice().iter_mut().zip(&packed) {
                    *d = half::bf16::from_f32(*s).to_bits();
                }
                PanelData::BF16(v)
            }
        };
        PackedLinear {
            k,
            n,
            kernel,
            panels,
            data,
            bias: b,
        }
    }

    /// Bytes of packed weights (what one pass over the layer reads).
    pub(crate) fn weight_bytes(&self) -> usize {
        match &self.data {
            PanelData::F32(v) => v.len() * 4,
            PanelData::F16(v) | PanelData::BF16(v) => v.len() * 2,
        }
    }
}

/// `out[i, j] = act(bias[j] + sum_k x[i, k] W[j, k])` for `i < m`, `j < w.n`; `act` is ReLU when
/// `relu`. Rows of `x` are `ldx` apart, rows of `out` `ldo` apart. Runs the kernel `w` was packed
/// for.
#[allow(clippy::too_many_arguments)]
pub(crate) fn matmul(
    x: &[f32],
    ldx: usize,
    m: usize,
    w: &PackedLinear,
    relu: bool,
    out: &mut [f32],
    ldo: usize,
) {
    if m == 0 {
        return;
    }
    assert!(
        ldx >= w.k && x.len() >= (m - 1) * ldx + w.k,
        "matmul input too small"
    );
    assert!(
        ldo >= w.n && out.len() >= (m - 1) * ldo + w.n,
        "matmul output too small"
    );
    let args = Args {
        x: x.as_ptr(),
        ldx,
        m,
        k: w.k,
        n: w.n,
        panels: w.panels,
        bias: w.bias.as_slice().as_ptr(),
        relu,
        out: out.as_mut_ptr(),
        ldo,
    };
    // SAFETY: the bounds were checked above; the panel buffers hold `panels * k * nr` values laid
    // out for `w.kernel`, and a kernel is only packed for (hence run on) a CPU that detected it.
    unsafe {
        match (&w.data, w.kernel) {
            #[cfg(target_arch = "x86_64")]
            (PanelData::F32(b), Kernel::Avx512) => {
                avx512::drive::<avx512::F32>(&args, b.as_slice().as_ptr())
            }
            #[cfg(target_arch = "x86_64")]
            (PanelData::F16(b), Kernel::Avx512) => {
                avx512::drive::<avx512::F16>(&args, b.as_slice().as_ptr())
            }
            #[cfg(target_arch = "x86_64")]
            (PanelData::BF16(b), Kernel::Avx512) => {
                avx512::drive::<avx512::Bf16>(&args, b.as_slice().as_ptr())
            }
            #[cfg(target_arch = "x86_64")]
            (PanelData::F32(b), Kernel::Avx2) => {
                avx2::drive::<avx2::F32>(&args, b.as_slice().as_ptr())
            }
            #[cfg(target_arch = "x86_64")]
            (PanelData::F16(b), Kernel::Avx2) => {
                avx2::drive::<avx2::F16>(&args, b.as_slice().as_ptr())
            }
            #[cfg(target_arch = "x86_64")]
            (PanelData::BF16(b), Kernel::Avx2) => {
                avx2::drive::<avx2::Bf16>(&args, b.as_slice().as_ptr())
            }
            #[cfg(target_arch = "aarch64")]
            (PanelData::F32(b), Kernel::Neon) => {
                neon::drive::<neon::F32>(&args, b.as_slice().as_ptr())
            }
            #[cfg(target_arch = "aarch64")]
            (PanelData::BF16(b), Kernel::Neon) => {
                neon::drive::<neon::Bf16>(&args, b.as_slice().as_ptr())
            }
            #[cfg(not(target_arch = "x86_64"))]
            (_, Kernel::Avx512) => unreachable!("AVX-512 panels on a target without it"),
            (PanelData::F32(b), _) => portable::drive::<f32>(&args, b.as_slice().as_ptr()),
            (PanelData::F16(b), _) => {
                portable::drive::<portable::F16>(&args, b.as_slice().as_ptr() as _)
            }
            (PanelData::BF16(b), _) => {
                portable::drive::<portable::Bf16>(&args, b.as_slice().as_ptr() as _)
            }
        }
    }
}

struct Args {
    x: *const f32,
    ldx: usize,
    m: usize,
    k: usize,
    n: usize,
    panels: usize,
    bias: *const f32,
    relu: bool,
    out: *mut f32,
    ldo: usize,
}

impl Args {
    /// Rows per block: as many as fit `bytes` of `x`, a multiple of `mr`.
    fn row_block(&self, bytes: usize, mr: usize) -> usize {
        ((bytes / (4 * self.k.max(1))) / mr * mr).max(mr)
    }
}

/// Mask of the first `n` (< 16) lanes.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn lane_mask(n: usize) -> u16 {
    ((1u32 << n) - 1) as u16
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::{lane_mask, Args, ROW_BLOCK_BYTES};
    use std::arch::x86_64::*;

    /// Outputs per packed panel (four 16-lane vectors).
    const NR: usize = 64;
    /// Rows per register tile.
    const MR: usize = 6;

    /// Loads one packed row of NR weights as four f32 vectors.
    pub(super) trait Panel {
        type E;
        unsafe fn load(p: *const Self::E) -> [__m512; 4];
    }
    pub(super) struct F32;
    pub(super) struct F16;
    pub(super) struct Bf16;

    impl Panel for F32 {
        type E = f32;
        #[inline(always)]
        unsafe fn load(p: *const f32) -> [__m512; 4] {
            unsafe { [ld32(p), ld32(p.add(16)), ld32(p.add(32)), ld32(p.add(48))] }
        }
    }
    impl Panel for F16 {
        type E = u16;
        #[inline(always)]
        unsafe fn load(p: *const u16) -> [__m512; 4] {
            unsafe { [ldh(p), ldh(p.add(16)), ldh(p.add(32)), ldh(p.add(48))] }
        }
    }
    impl Panel for Bf16 {
        type E = u16;
        #[inline(always)]
        unsafe fn load(p: *const u16) -> [__m512; 4] {
            unsafe { [ldb(p), ldb(p.add(16)), ldb(p.add(32)), ldb(p.add(48))] }
        }
    }

    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn ld32(p: *const f32) -> __m512 {
        unsafe { _mm512_loadu_ps(p) }
    }
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn ldh(p: *const u16) -> __m512 {
        unsafe { _mm512_cvtph_ps(_mm256_loadu_si256(p as *const __m256i)) }
    }
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn ldb(p: *const u16) -> __m512 {
        unsafe {
            _mm512_castsi512_ps(_mm512_slli_epi32(
                _mm512_cvtepu16_epi32(_mm256_loadu_si256(p as *const __m256i)),
                16,
            ))
        }
    }

    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn drive<P: Panel>(a: &Args, b: *const P::E) {
        let mc = a.row_block(ROW_BLOCK_BYTES, MR);
        let mut i0 = 0;
        while i0 < a.m {
            let end = (i0 + mc).min(a.m);
            // The tile that prefetches the next panel: the second when there are several (the
            // first one's loads of its own panel come from further away), else the only one.
            let tiles = (end - i0).div_ceil(MR);
            let prefetching = usize::from(tiles > 1);
            for p in 0..a.panels {
                let nvalid = (a.n - p * NR).min(NR);
                // SAFETY: panel `p` starts at `p * k * NR`; rows `i0..end` are in bounds; the
                // next panel is only prefetched (no access) and only when it exists.
                unsafe {
                    let bp = b.add(p * a.k * NR);
                    let next = if p + 1 < a.panels {
                        b.add((p + 1) * a.k * NR)
                    } else {
                        std::ptr::null()
                    };
                    let pf = |t: usize| {
                        if t == prefetching {
                            next
                        } else {
                            std::ptr::null()
                        }
                    };
                    let bias = a.bias.add(p * NR);
                    let (mut i, mut t) = (i0, 0);
                    while i + MR <= end {
                        tile::<MR, P>(a, i, bp, bias, p * NR, nvalid, pf(t));
                        i += MR;
                        t += 1;
                    }
                    let pf = pf(t);
                    match end - i {
                        1 => tile::<1, P>(a, i, bp, bias, p * NR, nvalid, pf),
                        2 => tile::<2, P>(a, i, bp, bias, p * NR, nvalid, pf),
                        3 => tile::<3, P>(a, i, bp, bias, p * NR, nvalid, pf),
                        4 => tile::<4, P>(a, i, bp, bias, p * NR, nvalid, pf),
                        5 => tile::<5, P>(a, i, bp, bias, p * NR, nvalid, pf),
                        _ => {}
                    }
                }
            }
            i0 = end;
        }
    }

    /// One register tile of `R` rows against one panel; where `prefetch` is not null, also
    /// prefetches that panel's row `kk` at every step (prefetches never fault and change no value).
    #[inline]
    #[target_feature(enable = "avx512f")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn tile<const R: usize, P: Panel>(
        a: &Args,
        row: usize,
        bp: *const P::E,
        bias: *const f32,
        col: usize,
        nvalid: usize,
        prefetch: *const P::E,
    ) {
        unsafe {
            let bv = [
                ld32(bias),
                ld32(bias.add(16)),
                ld32(bias.add(32)),
                ld32(bias.add(48)),
            ];
            let mut acc = [bv; R];
            let x = a.x.add(row * a.ldx);
            let row_bytes = NR * std::mem::size_of::<P::E>();
            for kk in 0..a.k {
                if !prefetch.is_null() {
                    let line = prefetch.add(kk * NR) as *const i8;
                    let mut off = 0;
                    while off < row_bytes {
                        _mm_prefetch::<_MM_HINT_T0>(line.add(off));
                        off += 64;
                    }
                }
                let w = P::load(bp.add(kk * NR));
                for (r, accr) in acc.iter_mut().enumerate() {
                    let xv = _mm512_set1_ps(*x.add(r * a.ldx + kk));
                    for v in 0..4 {
                        accr[v] = _mm512_fmadd_ps(xv, w[v], accr[v]);
                    }
                }
            }
            let zero = _mm512_setzero_ps();
            for (r, accr) in acc.iter().enumerate() {
                let o = a.out.add((row + r) * a.ldo + col);
                for (v, &val) in accr.iter().enumerate() {
                    let val = if a.relu {
                        _mm512_max_ps(val, zero)
                    } else {
                        val
                    };
                    let c = v * 16;
                    if c + 16 <= nvalid {
                        _mm512_storeu_ps(o.add(c), val);
                    } else if c < nvalid {
                        _mm512_mask_storeu_ps(o.add(c), lane_mask(nvalid - c), val);
                    }
                }
            }
        }
    }
}

/// The AVX2 + FMA kernel: 16-wide panels (two 8-lane vectors per packed row), 6 x 16 register
/// tiles (12 accumulators, two weight vectors and one broadcast: 15 of the 16 ymm registers).
/// Rows left over below 6 run tiles that span several panels, so that even one row keeps eight
/// independent FMA chains in flight.
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::{Args, ROW_BLOCK_BYTES};
    use std::arch::x86_64::*;

    /// Outputs per packed panel (two 8-lane vectors).
    const NR: usize = 16;
    /// Rows per register tile.
    const MR: usize = 6;
    /// Bytes of `x` kept hot per row block (the rows stream past each panel from L2).
    const ROW_BLOCK: usize = ROW_BLOCK_BYTES / 4;

    /// Loads one packed row of NR weights as two f32 vectors.
    pub(super) trait Panel {
        type E;
        unsafe fn load(p: *const Self::E) -> [__m256; 2];
    }
    pub(super) struct F32;
    pub(super) struct F16;
    pub(super) struct Bf16;

    impl Panel for F32 {
        type E = f32;
        #[inline(always)]
        unsafe fn load(p: *const f32) -> [__m256; 2] {
            unsafe { [ld32(p), ld32(p.add(8))] }
        }
    }
    impl Panel for F16 {
        type E = u16;
        #[inline(always)]
        unsafe fn load(p: *const u16) -> [__m256; 2] {
            unsafe { [ldh(p), ldh(p.add(8))] }
        }
    }
    impl Panel for Bf16 {
        type E = u16;
        #[inline(always)]
        unsafe fn load(p: *const u16) -> [__m256; 2] {
            unsafe { [ldb(p), ldb(p.add(8))] }
        }
    }

    #[inline]
    #[target_feature(enable = "avx2,fma,f16c")]
    unsafe fn ld32(p: *const f32) -> __m256 {
        unsafe { _mm256_loadu_ps(p) }
    }
    #[inline]
    #[target_feature(enable = "avx2,fma,f16c")]
    unsafe fn ldh(p: *const u16) -> __m256 {
        unsafe { _mm256_cvtph_ps(_mm_loadu_si128(p as *const __m128i)) }
    }
    #[inline]
    #[target_feature(enable = "avx2,fma,f16c")]
    unsafe fn ldb(p: *const u16) -> __m256 {
        unsafe {
            _mm256_castsi256_ps(_mm256_slli_epi32::<16>(_mm256_cvtepu16_epi32(
                _mm_loadu_si128(p as *const __m128i),
            )))
        }
    }

    #[target_feature(enable = "avx2,fma,f16c")]
    pub(super) unsafe fn drive<P: Panel>(a: &Args, b: *const P::E) {
        let mc = a.row_block(ROW_BLOCK, MR);
        let mut i0 = 0;
        while i0 < a.m {
            let end = (i0 + mc).min(a.m);
            let full = i0 + (end - i0) / MR * MR;
            // SAFETY: rows `i0..end` are in bounds; panels `0..panels` exist.
            unsafe {
                if full > i0 {
                    for p in 0..a.panels {
                        let mut i = i0;
                        while i < full {
                            tile::<MR, 1, P>(a, b, i, p);
                            i += MR;
                        }
                    }
                }
                match end - full {
                    1 => sweep::<1, 4, P>(a, b, full),
                    2 => sweep::<2, 2, P>(a, b, full),
                    3 => sweep::<3, 2, P>(a, b, full),
                    4 => sweep::<4, 1, P>(a, b, full),
                    5 => sweep::<5, 1, P>(a, b, full),
                    _ => {}
                }
            }
            i0 = end;
        }
    }

    /// `R` rows from `row` against every panel, `S` panels per tile (then one at a time).
    #[inline]
    #[target_feature(enable = "avx2,fma,f16c")]
    unsafe fn sweep<const R: usize, const S: usize, P: Panel>(
        a: &Args,
        b: *const P::E,
        row: usize,
    ) {
        let mut p = 0;
        // SAFETY: as in `drive`; every tile's panels are below `panels`.
        unsafe {
            while p + S <= a.panels {
                tile::<R, S, P>(a, b, row, p);
                p += S;
            }
            while p < a.panels {
                tile::<R, 1, P>(a, b, row, p);
                p += 1;
            }
        }
    }

    /// One register tile: rows `row..row + R` against panels `p0..p0 + S`.
    #[inline]
    #[target_feature(enable = "avx2,fma,f16c")]
    unsafe fn tile<const R: usize, const S: usize, P: Panel>(
        a: &Args,
        b: *const P::E,
        row: usize,
        p0: usize,
    ) {
        // SAFETY: the caller keeps rows and panels in bounds; bias and panels are padded to NR.
        unsafe {
            let mut acc = [[[_mm256_setzero_ps(); 2]; S]; R];
            let mut bp = [std::ptr::null::<P::E>(); S];
            for s in 0..S {
                let bias = a.bias.add((p0 + s) * NR);
                let bv = [_mm256_loadu_ps(bias), _mm256_loadu_ps(bias.add(8))];
                for accr in acc.iter_mut() {
                    accr[s] = bv;
                }
                bp[s] = b.add((p0 + s) * a.k * NR);
            }
            let x = a.x.add(row * a.ldx);
            for kk in 0..a.k {
                let mut w = [[_mm256_setzero_ps(); 2]; S];
                for s in 0..S {
                    w[s] = P::load(bp[s].add(kk * NR));
                }
                for (r, accr) in acc.iter_mut().enumerate() {
                    let xv = _mm256_broadcast_ss(&*x.add(r * a.ldx + kk));
                    for s in 0..S {
                        for v in 0..2 {
                            accr[s][v] = _mm256_fmadd_ps(xv, w[s][v], accr[s][v]);
                        }
                    }
                }
            }
            let zero = _mm256_setzero_ps();
            let lanes = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
            for (r, accr) in acc.iter().enumerate() {
                for (s, accs) in accr.iter().enumerate() {
                    let col = (p0 + s) * NR;
                    let nvalid = (a.n - col).min(NR);
                    let o = a.out.add((row + r) * a.ldo + col);
                    for (v, &val) in accs.iter().enumerate() {
                        let val = if a.relu {
                            _mm256_max_ps(val, zero)
                        } else {
                            val
                        };
                        let c = v * 8;
                        if c + 8 <= nvalid {
                            _mm256_storeu_ps(o.add(c), val);
                        } else if c < nvalid {
                            let mask =
                                _mm256_cmpgt_epi32(_mm256_set1_epi32((nvalid - c) as i32), lanes);
                            _mm256_maskstore_ps(o.add(c), mask, val);
                        }
                    }
                }
            }
        }
    }
}

/// The NEON kernel: 16-wide panels (four 4-lane vectors per packed row), 6 x 16 register tiles
/// (24 accumulators of the 32 vector registers).
#[cfg(target_arch = "aarch64")]
mod neon {
    use super::{Args, ROW_BLOCK_BYTES};
    use std::arch::aarch64::*;

    /// Outputs per packed panel (four 4-lane vectors).
    const NR: usize = 16;
    /// Rows per register tile.
    const MR: usize = 6;
    /// Bytes of `x` kept hot per row block.
    const ROW_BLOCK: usize = ROW_BLOCK_BYTES / 4;

    /// Loads one packed row of NR weights as four f32 vectors.
    pub(super) trait Panel {
        type E;
        unsafe fn load(p: *const Self::E) -> [float32x4_t; 4];
    }
    pub(super) struct F32;
    pub(super) struct Bf16;

    impl Panel for F32 {
        type E = f32;
        #[inline(always)]
        unsafe fn load(p: *const f32) -> [float32x4_t; 4] {
            unsafe {
                [
                    vld1q_f32(p),
                    vld1q_f32(p.add(4)),
                    vld1q_f32(p.add(8)),
                    vld1q_f32(p.add(12)),
                ]
            }
        }
    }
    impl Panel for Bf16 {
        type E = u16;
        #[inline(always)]
        unsafe fn load(p: *const u16) -> [float32x4_t; 4] {
            unsafe {
                let lo = vld1q_u16(p);
                let hi = vld1q_u16(p.add(8));
                [
                    vreinterpretq_f32_u32(vshll_n_u16::<16>(vget_low_u16(lo))),
                    vreinterpretq_f32_u32(vshll_high_n_u16::<16>(lo)),
                    vreinterpretq_f32_u32(vshll_n_u16::<16>(vget_low_u16(hi))),
                    vreinterpretq_f32_u32(vshll_high_n_u16::<16>(hi)),
                ]
            }
        }
    }

    pub(super) unsafe fn drive<P: Panel>(a: &Args, b: *const P::E) {
        let mc = a.row_block(ROW_BLOCK, MR);
        let mut i0 = 0;
        while i0 < a.m {
            let end = (i0 + mc).min(a.m);
            let full = i0 + (end - i0) / MR * MR;
            // SAFETY: rows `i0..end` are in bounds; panels `0..panels` exist.
            unsafe {
                if full > i0 {
                    for p in 0..a.panels {
                        let mut i = i0;
                        while i < full {
                            tile::<MR, 1, P>(a, b, i, p);
                            i += MR;
                        }
                    }
                }
                match end - full {
                    1 => sweep::<1, 2, P>(a, b, full),
                    2 => sweep::<2, 2, P>(a, b, full),
                    3 => sweep::<3, 1, P>(a, b, full),
                    4 => sweep::<4, 1, P>(a, b, full),
                    5 => sweep::<5, 1, P>(a, b, full),
                    _ => {}
                }
            }
            i0 = end;
        }
    }

    /// `R` rows from `row` against every panel, `S` panels per tile (then one at a time).
    #[inline(always)]
    unsafe fn sweep<const R: usize, const S: usize, P: Panel>(
        a: &Args,
        b: *const P::E,
        row: usize,
    ) {
        let mut p = 0;
        // SAFETY: as in `drive`; every tile's panels are below `panels`.
        unsafe {
            while p + S <= a.panels {
                tile::<R, S, P>(a, b, row, p);
                p += S;
            }
            while p < a.panels {
                tile::<R, 1, P>(a, b, row, p);
                p += 1;
            }
        }
    }

    /// One register tile: rows `row..row + R` against panels `p0..p0 + S`.
    #[inline(always)]
    unsafe fn tile<const R: usize, const S: usize, P: Panel>(
        a: &Args,
        b: *const P::E,
        row: usize,
        p0: usize,
    ) {
        // SAFETY: the caller keeps rows and panels in bounds; bias and panels are padded to NR.
        unsafe {
            let mut acc = [[[vdupq_n_f32(0.0); 4]; S]; R];
            let mut bp = [std::ptr::null::<P::E>(); S];
            for s in 0..S {
                let bias = a.bias.add((p0 + s) * NR);
                let bv = [
                    vld1q_f32(bias),
                    vld1q_f32(bias.add(4)),
                    vld1q_f32(bias.add(8)),
                    vld1q_f32(bias.add(12)),
                ];
                for accr in acc.iter_mut() {
                    accr[s] = bv;
                }
                bp[s] = b.add((p0 + s) * a.k * NR);
            }
            let x = a.x.add(row * a.ldx);
            for kk in 0..a.k {
                let mut w = [[vdupq_n_f32(0.0); 4]; S];
                for s in 0..S {
                    w[s] = P::load(bp[s].add(kk * NR));
                }
                for (r, accr) in acc.iter_mut().enumerate() {
                    let xv = vdupq_n_f32(*x.add(r * a.ldx + kk));
                    for s in 0..S {
                        for v in 0..4 {
                            accr[s][v] = vfmaq_f32(accr[s][v], xv, w[s][v]);
                        }
                    }
                }
            }
            let zero = vdupq_n_f32(0.0);
            for (r, accr) in acc.iter().enumerate() {
                for (s, accs) in accr.iter().enumerate() {
                    let col = (p0 + s) * NR;
                    let nvalid = (a.n - col).min(NR);
                    let o = a.out.add((row + r) * a.ldo + col);
                    for (v, &val) in accs.iter().enumerate() {
                        let val = if a.relu { vmaxq_f32(val, zero) } else { val };
                        let c = v * 4;
                        if c + 4 <= nvalid {
                            vst1q_f32(o.add(c), val);
                        } else if c < nvalid {
                            let mut lanes = [0f32; 4];
                            vst1q_f32(lanes.as_mut_ptr(), val);
                            std::ptr::copy_nonoverlapping(lanes.as_ptr(), o.add(c), nvalid - c);
                        }
                    }
                }
            }
        }
    }
}

/// The portable kernel: 16-wide panels, 4 x 16 tiles, `f32::mul_add` (one rounding, as the
/// hardware kernels' FMA instructions).
mod portable {
    use super::{Args, ROW_BLOCK_BYTES};

    /// Outputs per packed panel.
    const NR: usize = 16;
    /// Rows per tile.
    const MR: usize = 4;

    /// Converts one stored weight to f32.
    pub(super) trait Elem: Copy {
        fn get(self) -> f32;
    }
    impl Elem for f32 {
        #[inline(always)]
        fn get(self) -> f32 {
            self
        }
    }
    #[derive(Clone, Copy)]
    #[repr(transparent)]
    pub(super) struct F16(u16);
    #[derive(Clone, Copy)]
    #[repr(transparent)]
    pub(super) struct Bf16(u16);
    impl Elem for F16 {
        #[inline(always)]
        fn get(self) -> f32 {
            half::f16::from_bits(self.0).to_f32()
        }
    }
    impl Elem for Bf16 {
        #[inline(always)]
        fn get(self) -> f32 {
            f32::from_bits((self.0 as u32) << 16)
        }
    }

    pub(super) unsafe fn drive<E: Elem>(a: &Args, b: *const E) {
        let mc = a.row_block(ROW_BLOCK_BYTES, MR);
        let mut i0 = 0;
        while i0 < a.m {
            let end = (i0 + mc).min(a.m);
            for p in 0..a.panels {
                // SAFETY: rows `i0..end` are in bounds; panel `p` exists.
                unsafe {
                    let mut i = i0;
                    while i + MR <= end {
                        tile::<MR, E>(a, b, i, p);
                        i += MR;
                    }
                    match end - i {
                        1 => tile::<1, E>(a, b, i, p),
                        2 => tile::<2, E>(a, b, i, p),
                        3 => tile::<3, E>(a, b, i, p),
                        _ => {}
                    }
                }
            }
            i0 = end;
        }
    }

    #[inline(always)]
    unsafe fn tile<const R: usize, E: Elem>(a: &Args, b: *const E, row: usize, p: usize) {
        // SAFETY: the caller keeps rows and the panel in bounds; bias and panels are padded.
        unsafe {
            let bp = b.add(p * a.k * NR);
            let mut init = [0f32; NR];
            init.copy_from_slice(std::slice::from_raw_parts(a.bias.add(p * NR), NR));
            let mut acc = [init; R];
            let x = a.x.add(row * a.ldx);
            for kk in 0..a.k {
                let wrow = std::slice::from_raw_parts(bp.add(kk * NR), NR);
                let mut w = [0f32; NR];
                for (d, s) in w.iter_mut().zip(wrow) {
                    *d = s.get();
                }
                for (r, accr) in acc.iter_mut().enumerate() {
                    let xv = *x.add(r * a.ldx + kk);
                    for (c, wv) in accr.iter_mut().zip(&w) {
                        *c = xv.mul_add(*wv, *c);
                    }
                }
            }
            let col = p * NR;
            let nvalid = (a.n - col).min(NR);
            for (r, accr) in acc.iter().enumerate() {
                let o = std::slice::from_raw_parts_mut(a.out.add((row + r) * a.ldo + col), nvalid);
                for (d, &v) in o.iter_mut().zip(accr.iter()) {
                    // As the hardware kernels' max(v, 0): NaN and -0 become 0.
                    *d = if a.relu && v.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater) {
                        0.0
                    } else {
                        v
                    };
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Deterministic values in about [-1, 1] with many mantissa bits set.
    fn values(n: usize, seed: u64) -> Vec<f32> {
        let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        (0..n)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                (s >> 40) as f32 / (1u64 << 23) as f32 - 1.0
            })
            .collect()
    }

    /// The contract every kernel keeps: one FMA chain per output, from the bias, over k in order.
    fn reference(
        x: &[f32],
        w: &[f32],
        bias: &[f32],
        m: usize,
        n: usize,
        k: usize,
        relu: bool,
    ) -> Vec<f32> {
        let mut out = vec![0f32; m * n];
        for i in 0..m {
            for j in 0..n {
                let mut acc = bias[j];
                for kk in 0..k {
                    acc = x[i * k + kk].mul_add(w[j * k + kk], acc);
                }
                let positive = acc.partial_cmp(&0.0) == Some(std::cmp::Ordering::Greater);
                out[i * n + j] = if relu && !positive { 0.0 } else { acc };
            }
        }
        out
    }

    fn stored(w: &[f32], storage: WeightStorage) -> Vec<f32> {
        match storage {
            WeightStorage::F32 => w.to_vec(),
            WeightStorage::F16 => w.iter().map(|&v| half::f16::from_f32(v).to_f32()).collect(),
            WeightStorage::BF16 => w
                .iter()
                .map(|&v| half::bf16::from_f32(v).to_f32())
                .collect(),
        }
    }

    /// Every tile shape, panel remainder and row block of every kernel this CPU has, bit for bit.
    #[test]
    fn every_supported_kernel_keeps_the_fma_chain_contract() {
        let mut shapes = Vec::new();
        for m in 1..=13 {
            for (n, k) in [
                (1, 3),
                (7, 17),
                (16, 1),
                (17, 5),
                (40, 9),
                (69, 33),
                (130, 4),
            ] {
                shapes.push((m, n, k));
            }
        }
        // Large enough to cross every kernel's row block, with a partial last tile.
        shapes.push((263, 21, 1024));
        for kernel in Kernel::ALL.into_iter().filter(|k| k.supported()) {
            for storage in [WeightStorage::F32, WeightStorage::F16, WeightStorage::BF16] {
                for &(m, n, k) in &shapes {
                    let w = values(n * k, (m * 1000 + n * 10 + k) as u64);
                    let bias = values(n, 7 + n as u64);
                    let x = values(m * k, 3 + m as u64);
                    let packed = PackedLinear::pack(&w, &bias, n, k, storage, kernel);
                    let ws = stored(&w, storage);
                    for relu in [false, true] {
                        // Outputs `ldo = n + 3` apart: the columns past `n` must stay untouched.
                        let ldo = n + 3;
                        let mut out = vec![f32::NAN; m * ldo];
                        matmul(&x, k, m, &packed, relu, &mut out, ldo);
                        let want = reference(&x, &ws, &bias, m, n, k, relu);
                        for i in 0..m {
                            for j in 0..ldo {
                                let got = out[i * ldo + j];
                                if j < n {
                                    assert_eq!(
                                        got.to_bits(),
                                        want[i * n + j].to_bits(),
                                        "{kernel} {storage:?} m {m} n {n} k {k} relu {relu}: [{i}, {j}]"
                                    );
                                } else {
                                    assert!(got.is_nan(), "{kernel}: wrote past n at [{i}, {j}]");
                                }
                            }
                        }
                    }
                }
            }
        }
    }
}
