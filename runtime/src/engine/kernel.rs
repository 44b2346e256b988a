//! Packed weights and the matrix-multiply kernel of the engine.
//!
//! A Linear layer `y = x W^T + b` (W stored `[out, in]`) is packed once at load into column
//! panels of [`NR`] outputs: panel `p` holds `W[p*NR + j][k]` at `[k][j]`, zero-padded past `out`.
//! The kernel computes every output element as one fused multiply-add chain that starts from the
//! bias and runs over `k = 0, 1, ..., in-1` in order. That order does not depend on the number of
//! rows, on which tile a row falls in, or on the instruction set (the AVX-512 path and the
//! portable path give the same bits), which is what makes the engine's results independent of
//! batch size and batch composition.

use std::alloc::{alloc_zeroed, dealloc, Layout};

/// Outputs per packed panel (four 16-lane vectors).
pub(crate) const NR: usize = 64;
/// Rows per register tile.
pub(crate) const MR: usize = 6;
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

    /// `len` zero values (all-zero bits are a valid value for the types used here).
    pub(crate) fn zeroed(len: usize) -> Self {
        let layout = Self::layout(len);
        // SAFETY: the layout has a non-zero size.
        let ptr = unsafe { alloc_zeroed(layout) } as *mut T;
        if ptr.is_null() {
            std::alloc::handle_alloc_error(layout);
        }
        AlignedVec { ptr, len }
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

enum PanelData {
    F32(AlignedVec<f32>),
    F16(AlignedVec<u16>),
    BF16(AlignedVec<u16>),
}

/// One Linear layer, packed for the kernel.
pub(crate) struct PackedLinear {
    /// Inputs.
    pub k: usize,
    /// Outputs.
    pub n: usize,
    panels: usize,
    data: PanelData,
    /// Bias, zero-padded to `panels * NR` (always f32).
    bias: AlignedVec<f32>,
}

impl PackedLinear {
    /// Packs `weight` (`[n, k]`, row-major, PyTorch layout) and `bias` (`[n]`).
    pub(crate) fn pack(
        weight: &[f32],
        bias: &[f32],
        n: usize,
        k: usize,
        storage: WeightStorage,
    ) -> Self {
        assert_eq!(weight.len(), n * k, "weight shape");
        assert_eq!(bias.len(), n, "bias shape");
        let panels = n.div_ceil(NR);
        let mut b = AlignedVec::<f32>::zeroed(panels * NR);
        b.as_mut_slice()[..n].copy_from_slice(bias);
        let index = |p: usize, kk: usize, j: usize| (p * k + kk) * NR + j;
        let mut packed = vec![0f32; panels * k * NR];
        for o in 0..n {
            let (p, j) = (o / NR, o % NR);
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

/// Which code path runs the kernel.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Isa {
    /// AVX-512F intrinsics.
    Avx512,
    /// Plain Rust compiled for AVX2 + FMA.
    Avx2,
    /// Plain Rust for the baseline target (FMA through `f32::mul_add`).
    Portable,
}

impl Isa {
    /// The best path this CPU supports, or the portable one when `portable` is set.
    pub(crate) fn detect(portable: bool) -> Self {
        if portable {
            return Isa::Portable;
        }
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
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
}

/// `out[i, j] = act(bias[j] + sum_k x[i, k] W[j, k])` for `i < m`, `j < w.n`; `act` is ReLU when
/// `relu`. Rows of `x` are `ldx` apart, rows of `out` `ldo` apart.
#[allow(clippy::too_many_arguments)]
pub(crate) fn matmul(
    isa: Isa,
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
    // SAFETY: the bounds were checked above; the panel buffers hold `panels * k * NR` values.
    unsafe {
        match (&w.data, isa) {
            #[cfg(target_arch = "x86_64")]
            (PanelData::F32(b), Isa::Avx512) => {
                avx512::drive::<avx512::F32>(&args, b.as_slice().as_ptr())
            }
            #[cfg(target_arch = "x86_64")]
            (PanelData::F16(b), Isa::Avx512) => {
                avx512::drive::<avx512::F16>(&args, b.as_slice().as_ptr())
            }
            #[cfg(target_arch = "x86_64")]
            (PanelData::BF16(b), Isa::Avx512) => {
                avx512::drive::<avx512::Bf16>(&args, b.as_slice().as_ptr())
            }
            #[cfg(target_arch = "x86_64")]
            (PanelData::F32(b), Isa::Avx2) => {
                portable::drive_avx2::<f32>(&args, b.as_slice().as_ptr())
            }
            #[cfg(target_arch = "x86_64")]
            (PanelData::F16(b), Isa::Avx2) => {
                portable::drive_avx2::<portable::F16>(&args, b.as_slice().as_ptr() as _)
            }
            #[cfg(target_arch = "x86_64")]
            (PanelData::BF16(b), Isa::Avx2) => {
                portable::drive_avx2::<portable::Bf16>(&args, b.as_slice().as_ptr() as _)
            }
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
    /// Rows per block: as many as fit the budget, a multiple of MR.
    fn row_block(&self) -> usize {
        ((ROW_BLOCK_BYTES / (4 * self.k.max(1))) / MR * MR).max(MR)
    }
}

/// Mask of the first `n` (< 16) lanes.
#[inline(always)]
fn lane_mask(n: usize) -> u16 {
    ((1u32 << n) - 1) as u16
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::{lane_mask, Args, MR, NR};
    use std::arch::x86_64::*;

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
        let mc = a.row_block();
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

mod portable {
    use super::{Args, MR, NR};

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

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn drive_avx2<E: Elem>(a: &Args, b: *const E) {
        unsafe { drive_inner(a, b) }
    }

    pub(super) unsafe fn drive<E: Elem>(a: &Args, b: *const E) {
        unsafe { drive_inner(a, b) }
    }

    #[inline(always)]
    unsafe fn drive_inner<E: Elem>(a: &Args, b: *const E) {
        let mc = a.row_block();
        let mut i0 = 0;
        while i0 < a.m {
            let end = (i0 + mc).min(a.m);
            for p in 0..a.panels {
                let nvalid = (a.n - p * NR).min(NR);
                // SAFETY: as in the AVX-512 driver.
                unsafe {
                    let bp = b.add(p * a.k * NR);
                    let bias = a.bias.add(p * NR);
                    let mut i = i0;
                    while i + MR <= end {
                        tile::<MR, E>(a, i, bp, bias, p * NR, nvalid);
                        i += MR;
                    }
                    match end - i {
                        1 => tile::<1, E>(a, i, bp, bias, p * NR, nvalid),
                        2 => tile::<2, E>(a, i, bp, bias, p * NR, nvalid),
                        3 => tile::<3, E>(a, i, bp, bias, p * NR, nvalid),
                        4 => tile::<4, E>(a, i, bp, bias, p * NR, nvalid),
                        5 => tile::<5, E>(a, i, bp, bias, p * NR, nvalid),
                        _ => {}
                    }
                }
            }
            i0 = end;
        }
    }

    #[inline(always)]
    unsafe fn tile<const R: usize, E: Elem>(
        a: &Args,
        row: usize,
        bp: *const E,
        bias: *const f32,
        col: usize,
        nvalid: usize,
    ) {
        unsafe {
            let mut init = [0f32; NR];
            init.copy_from_slice(std::slice::from_raw_parts(bias, NR));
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
            for (r, accr) in acc.iter().enumerate() {
                let o = std::slice::from_raw_parts_mut(a.out.add((row + r) * a.ldo + col), nvalid);
                for (d, &v) in o.iter_mut().zip(accr.iter()) {
                    *d = if a.relu {
                        if v > 0.0 {
                            v
                        } else {
                            0.0
                        }
                    } else {
                        v
                    };
                }
            }
        }
    }
}
