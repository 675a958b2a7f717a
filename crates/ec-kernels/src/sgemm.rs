//! Single-precision matrix multiply with an AVX-512 micro-kernel.
//!
//! The `gemm` crate candle uses has only AVX2/FMA kernels on stable Rust, and its packing and
//! threading overheads dominate at the sizes of our models (a few hundred to a few thousand
//! rows, K = 128–1024). This is the blocked algorithm of Goto/BLIS: all of B packed up front
//! into 32-column panels per K block of 128, a 12 × 32 register tile (24 zmm accumulators)
//! per micro-kernel call reading A in place (only a last, partial 12-row panel is packed),
//! one parallel region per product over blocks of rows. Without AVX-512 it falls back to the
//! `gemm` crate.

use rayon::prelude::*;

use crate::cpu::View;

/// Rows of the register tile.
const MR: usize = 12;
/// Columns of the register tile (two zmm registers).
const NR: usize = 32;
/// Depth of a K block (the packed B block stays in L2).
const KC: usize = 128;
/// Most rows per task (a multiple of MR).
const MC: usize = 96;

/// What the kernel does to a finished tile of C before storing it (after the last K block),
/// while it is still in registers: no extra pass over C.
#[derive(Clone, Copy)]
pub(crate) enum Epilogue<'a> {
    None,
    /// `c += bias[j]` (one value per column).
    Bias(&'a [f32]),
    /// `c = gelu(c + bias[j])` (exact GELU).
    BiasGelu(&'a [f32]),
    /// `c *= scale[i]` (one value per row).
    RowScale(&'a [f32]),
}

/// Blocks of 12-row panels for `m` rows: a multiple of the thread count (when `parallel`),
/// each of at most [`MC`] rows. Block `i` of `n` covers panels `i·P/n .. (i+1)·P/n`, so block
/// sizes differ by at most one panel: at 245 rows (sampling at batch 1) two threads get 10 and
/// 11 panels, where fixed blocks of three panels gave them 12 and 9.
fn blocks(m: usize, parallel: bool) -> usize {
    let panels = m.div_ceil(MR);
    let per = MC / MR;
    let n = if parallel {
        let t = rayon::current_num_threads().max(1);
        t * panels.div_ceil(t * per)
    } else {
        panels.div_ceil(per)
    };
    n.clamp(1, panels.max(1))
}

/// Whether this CPU runs the AVX-512 kernel.
pub(crate) fn has_avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// `C[m × n] (+)= A[m × k] · B[k × n]`, C row-major with row stride `ldc`.
///
/// `parallel` splits the rows over rayon's pool; pass `false` inside tasks that are already
/// parallel.
///
/// # Safety
/// The views must address `m × k` and `k × n` valid elements and `c` `m` rows of `n` valid
/// elements; `c` must not alias the inputs or be accessed by another thread meanwhile.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn sgemm(
    m: usize,
    n: usize,
    k: usize,
    a: View,
    b: View,
    c: *mut f32,
    ldc: usize,
    accumulate: bool,
    parallel: bool,
) {
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            for r in 0..m {
                // SAFETY: row r of C has n valid elements (caller's contract).
                unsafe { std::ptr::write_bytes(c.add(r * ldc), 0, n) };
            }
        }
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if has_avx512() {
        // SAFETY: forwarded contract; AVX-512 checked above.
        unsafe { avx512::sgemm(m, n, k, a, b, c, ldc, accumulate, parallel) };
        return;
    }
    let threads = if parallel { rayon::current_num_threads() } else { 1 };
    let par = if threads > 1 { gemm::Parallelism::Rayon(threads) } else { gemm::Parallelism::None };
    // SAFETY: forwarded contract; gemm's strides are (column, row).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c,
            1,
            ldc as isize,
            accumulate,
            a.ptr,
            a.cs as isize,
            a.rs as isize,
            b.ptr,
            b.cs as isize,
            b.rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            par,
        )
    }
}

/// Packs all of B, K block after K block, each into `NR`-column panels (k-major inside a
/// panel, zero-padded): K block `k0` starts at `k0 · panels · NR`.
///
/// Only the padding of a last, partial panel is zeroed, and a transposed B (a weight `W` read
/// as `Wᵀ`) is read along its contiguous rows. With `parallel` the panels are packed on rayon's
/// pool: at a few hundred rows of A (sampling at batch 1) packing a weight is a tenth of the
/// product.
fn pack_b(b: View, k: usize, n: usize, out: &mut Vec<f32>, parallel: bool) {
    let panels = n.div_ceil(NR);
    let len = k * panels * NR;
    // Every element is written below (the padding explicitly): a reused buffer only grows, and
    // only a prefix of it is used (shrinking it would zero the regrown part on the next call).
    if out.len() < len {
        out.resize(len, 0.0);
    }
    let mut tasks = Vec::with_capacity(k.div_ceil(KC) * panels);
    let mut rest = &mut out[..len];
    for k0 in (0..k).step_by(KC) {
        let kc = KC.min(k - k0);
        let (block, tail) = rest.split_at_mut(kc * panels * NR);
        rest = tail;
        tasks.extend(
            block.chunks_exact_mut(kc * NR).enumerate().map(|(p, panel)| (k0, kc, p, panel)),
        );
    }
    let pack = |(k0, kc, p, panel): (usize, usize, usize, &mut [f32])| {
        let b = &b; // the whole (Sync) view, not its raw-pointer field
        let j0 = p * NR;
        let w = NR.min(n - j0);
        if w < NR {
            panel.fill(0.0);
        }
        if b.cs == 1 {
            for kk in 0..kc {
                // SAFETY: (k0 + kk, j0 .. j0 + w) lies inside B's k × n (sgemm's contract).
                unsafe {
                    let row = b.ptr.add((k0 + kk) * b.rs + j0);
                    std::ptr::copy_nonoverlapping(row, panel.as_mut_ptr().add(kk * NR), w);
                }
            }
        } else {
            // Column j of B is contiguous along k (stride rs): full 16 × 16 blocks are
            // transposed in registers, the rest read column by column.
            let mut kk0 = 0;
            #[cfg(target_arch = "x86_64")]
            if b.rs == 1 && w == NR && has_avx512() {
                while kk0 + 16 <= kc {
                    for half in 0..2 {
                        // SAFETY: columns j0 + 16·half .. +16 and depths k0 + kk0 .. +16 lie
                        // inside B; the panel holds kc · NR values; AVX-512 was detected.
                        unsafe {
                            avx512::transpose16(
                                b.ptr.add((k0 + kk0) + (j0 + 16 * half) * b.cs),
                                b.cs,
                                panel.as_mut_ptr().add(kk0 * NR + 16 * half),
                                NR,
                            )
                        };
                    }
                    kk0 += 16;
                }
            }
            for j in 0..w {
                // SAFETY: (k0 .. k0 + kc, j0 + j) lies inside B's k × n.
                let col = unsafe { b.ptr.add(k0 * b.rs + (j0 + j) * b.cs) };
                for kk in kk0..kc {
                    // SAFETY: as above.
                    panel[kk * NR + j] = unsafe { *col.add(kk * b.rs) };
                }
            }
        }
    };
    if parallel && tasks.len() > 1 && k * n >= 1 << 14 {
        tasks.into_par_iter().for_each(pack);
    } else {
        tasks.into_iter().for_each(pack);
    }
}

/// Packs rows `i0..i0+mc`, depth `k0..k0+kc` of A into `MR`-row panels, k-major, zero-padded.
fn pack_a(a: View, i0: usize, mc: usize, k0: usize, kc: usize, out: &mut Vec<f32>) {
    let panels = mc.div_ceil(MR);
    let len = panels * kc * MR;
    // As in `pack_b`: every element is written below, a reused buffer only grows.
    if out.len() < len {
        out.resize(len, 0.0);
    }
    for (p, panel) in out[..len].chunks_exact_mut(kc * MR).enumerate() {
        let r0 = i0 + p * MR;
        let h = MR.min(i0 + mc - r0);
        if h < MR {
            panel.fill(0.0);
        }
        if a.rs == 1 {
            // A stored transposed: the panel's rows are contiguous for every depth.
            for kk in 0..kc {
                // SAFETY: (r0 + r, k0 + kk) lies inside A's m × k for r < h.
                unsafe {
                    let src = a.ptr.add(r0 + (k0 + kk) * a.cs);
                    std::ptr::copy_nonoverlapping(src, panel.as_mut_ptr().add(kk * MR), h);
                }
            }
            continue;
        }
        // Row-major A: each row is read in order and written with stride MR.
        for r in 0..h {
            // SAFETY: (r0 + r, k0 .. k0 + kc) lies inside A's m × k.
            let row = unsafe { a.ptr.add((r0 + r) * a.rs + k0 * a.cs) };
            if a.cs == 1 {
                // SAFETY: kc contiguous values of row r.
                let src = unsafe { std::slice::from_raw_parts(row, kc) };
                for (kk, &v) in src.iter().enumerate() {
                    panel[kk * MR + r] = v;
                }
            } else {
                for kk in 0..kc {
                    // SAFETY: as above.
                    panel[kk * MR + r] = unsafe { *row.add(kk * a.cs) };
                }
            }
        }
    }
}

/// `B = Wᵀ` of a weight `W [n, k]` (row-major), packed once for [`sgemm_prepacked`]; `None`
/// without AVX-512 (the fallback multiplies W directly).
pub(crate) fn prepack_transposed(w: &[f32], n: usize, k: usize) -> Option<Vec<f32>> {
    let mut out = Vec::new();
    prepack(View::transposed(w.as_ptr(), k), k, n, &mut out, true).then_some(out)
}

/// Packs the `k × n` matrix `b` into `out` for [`sgemm_prepacked`] (serially unless
/// `parallel`: callers already inside a parallel task pack on their own thread); false, with
/// `out` untouched, without AVX-512 or for an empty B.
///
/// `b` must address a valid `k × n` matrix.
pub(crate) fn prepack(b: View, k: usize, n: usize, out: &mut Vec<f32>, parallel: bool) -> bool {
    if !has_avx512() || n == 0 || k == 0 {
        return false;
    }
    pack_b(b, k, n, out, parallel);
    true
}

/// `C[m × n] = epilogue(A[m × k] · B)` with B from [`prepack`] (or [`prepack_transposed`]),
/// split over rayon's pool when `parallel`.
///
/// # Safety
/// As [`sgemm`] (with `accumulate == false`), `bp` packed for these `k`, `n`; AVX-512 present;
/// a bias holds at least `n` values, a row scale at least `m`.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn sgemm_prepacked(
    m: usize,
    n: usize,
    k: usize,
    a: View,
    bp: &[f32],
    c: *mut f32,
    ldc: usize,
    parallel: bool,
    epilogue: Epilogue,
) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: forwarded contract.
    unsafe {
        avx512::sgemm_packed(m, n, k, a, bp, c, ldc, false, parallel, epilogue)
    };
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (m, n, k, a, bp, c, ldc, parallel, epilogue);
        unreachable!("prepacked matrices exist only with the AVX-512 kernel");
    }
}

thread_local! {
    /// Packing buffers kept per thread between calls: allocating and zeroing them anew was
    /// a twentieth of sampling at batch 1.
    static B_PACK: std::cell::Cell<Vec<f32>> = const { std::cell::Cell::new(Vec::new()) };
    static A_PACK: std::cell::Cell<Vec<f32>> = const { std::cell::Cell::new(Vec::new()) };
}

/// A thread's packing buffer (empty if a nested call on this thread holds it), given back
/// when dropped.
struct Reuse {
    buf: Vec<f32>,
    key: &'static std::thread::LocalKey<std::cell::Cell<Vec<f32>>>,
}

impl Reuse {
    fn new(key: &'static std::thread::LocalKey<std::cell::Cell<Vec<f32>>>) -> Self {
        Self { buf: key.with(|cell| cell.take()), key }
    }
}

impl Drop for Reuse {
    fn drop(&mut self) {
        let buf = std::mem::take(&mut self.buf);
        self.key.with(|cell| cell.replace(buf));
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::*;
    use std::arch::x86_64::*;

    #[derive(Clone, Copy)]
    struct CPtr(*mut f32);
    // SAFETY: tasks write disjoint row blocks of C.
    unsafe impl Send for CPtr {}
    // SAFETY: as above.
    unsafe impl Sync for CPtr {}
    impl CPtr {
        fn at(self, off: usize) -> *mut f32 {
            // SAFETY: callers stay inside C.
            unsafe { self.0.add(off) }
        }
    }

    /// See [`super::sgemm`].
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn sgemm(
        m: usize,
        n: usize,
        k: usize,
        a: View,
        b: View,
        c: *mut f32,
        ldc: usize,
        accumulate: bool,
        parallel: bool,
    ) {
        let mut bpack = Reuse::new(&B_PACK);
        pack_b(b, k, n, &mut bpack.buf, parallel);
        // SAFETY: forwarded contract; bpack holds B packed for (k, n).
        unsafe {
            sgemm_packed(m, n, k, a, &bpack.buf, c, ldc, accumulate, parallel, Epilogue::None)
        };
    }

    /// [`sgemm`] with B already packed by [`super::pack_b`] for these `k` and `n`.
    ///
    /// # Safety
    /// As [`super::sgemm`]; `bp` must hold at least `k · ⌈n / 32⌉ · 32` packed values.
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn sgemm_packed(
        m: usize,
        n: usize,
        k: usize,
        a: View,
        bp: &[f32],
        c: *mut f32,
        ldc: usize,
        accumulate: bool,
        parallel: bool,
        epilogue: Epilogue,
    ) {
        let c = CPtr(c);
        match epilogue {
            Epilogue::None => {}
            Epilogue::Bias(b) | Epilogue::BiasGelu(b) => assert!(b.len() >= n, "bias too short"),
            Epilogue::RowScale(s) => assert!(s.len() >= m, "row scale too short"),
        }
        let panels = n.div_ceil(NR);
        assert!(bp.len() >= k * panels * NR, "packed B too short");
        let panels_m = m.div_ceil(MR);
        let blocks = blocks(m, parallel);
        // Fewer row blocks than threads (a product of a few rows, e.g. the modulations of
        // one sample): the column panels are split too, so that no thread sits idle and falls
        // asleep (waking it again cost more than the product).
        let threads = if parallel { rayon::current_num_threads().max(1) } else { 1 };
        let col_groups = if blocks < threads { threads.div_ceil(blocks).min(panels) } else { 1 };
        // One task per block of rows (and group of column panels), through every K block: one
        // parallel region per product.
        let run = |task: usize, apack: &mut Vec<f32>| {
            let (blk, cg) = (task / col_groups, task % col_groups);
            let (pj0, pj1) = (cg * panels / col_groups, (cg + 1) * panels / col_groups);
            let i0 = blk * panels_m / blocks * MR;
            let mc = ((blk + 1) * panels_m / blocks * MR).min(m) - i0;
            for k0 in (0..k).step_by(KC) {
                let kc = KC.min(k - k0);
                let acc = accumulate || k0 > 0;
                let epi = if k0 + kc == k { epilogue } else { Epilogue::None };
                let bk = &bp[k0 * panels * NR..(k0 + kc) * panels * NR];
                // A is read in place (either layout), but for a last, partial panel, packed
                // zero-padded so that the kernel never reads past A. (Packing row-major A cost a
                // tenth of sampling at batch 1, and with B packed in 128-deep panels the 12 row
                // streams no longer thrash L1 even at power-of-two strides: measured equal or
                // faster from 768³ to 1536³.)
                let full = mc / MR;
                if full * MR < mc {
                    pack_a(a, i0 + full * MR, mc - full * MR, k0, kc, apack);
                }
                for pi in 0..mc.div_ceil(MR) {
                    let r0 = i0 + pi * MR;
                    let h = MR.min(m - r0);
                    let (ap, a_rs, a_cs) = if pi < full {
                        // SAFETY: (r0, k0) lies inside A.
                        (unsafe { a.ptr.add(r0 * a.rs + k0 * a.cs) }, a.rs, a.cs)
                    } else {
                        // SAFETY: the packed panels of rows from i0 + full·MR, kc·MR each.
                        (unsafe { apack.as_ptr().add((pi - full) * kc * MR) }, 1, MR)
                    };
                    for pj in pj0..pj1 {
                        let bpn = &bk[pj * kc * NR..(pj + 1) * kc * NR];
                        let j0 = pj * NR;
                        let w = NR.min(n - j0);
                        // SAFETY: the tile (r0.., j0..) of h × w lies inside C, the A panel
                        // has MR rows of kc values at (a_rs, a_cs); AVX-512 was detected by
                        // the caller.
                        unsafe {
                            kernel(
                                kc,
                                Panel { ptr: ap, rs: a_rs, cs: a_cs },
                                bpn.as_ptr(),
                                c.at(r0 * ldc + j0),
                                ldc,
                                h,
                                w,
                                acc,
                                Tail { epi, r0, j0 },
                            )
                        };
                    }
                }
            }
        };
        let tasks = blocks * col_groups;
        if parallel && tasks > 1 {
            (0..tasks)
                .into_par_iter()
                .for_each_init(|| Reuse::new(&A_PACK), |ap, task| run(task, &mut ap.buf));
        } else {
            let mut ap = Reuse::new(&A_PACK);
            (0..tasks).for_each(|task| run(task, &mut ap.buf));
        }
    }

    /// Writes the transpose of the 16 × 16 block at `src` (rows `ld_src` apart) to `dst` (rows
    /// `ld_dst` apart): `dst[i][j] = src[j][i]`.
    ///
    /// # Safety
    /// Both blocks must be valid (16 rows of 16 values); AVX-512F must be available.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn transpose16(src: *const f32, ld_src: usize, dst: *mut f32, ld_dst: usize) {
        // SAFETY: the caller's contract; the shuffles only move lanes.
        unsafe {
            let r: [__m512; 16] = std::array::from_fn(|i| _mm512_loadu_ps(src.add(i * ld_src)));
            // Interleave pairs of rows (32-bit), then pairs of pairs (64-bit).
            let t: [__m512; 16] = std::array::from_fn(|i| {
                let (a, b) = (r[i & !1], r[i | 1]);
                if i % 2 == 0 { _mm512_unpacklo_ps(a, b) } else { _mm512_unpackhi_ps(a, b) }
            });
            let u: [__m512; 16] = std::array::from_fn(|i| {
                let g = i / 4 * 4;
                let (a, b) = (t[g + (i % 4) / 2], t[g + 2 + (i % 4) / 2]);
                if i % 2 == 0 {
                    _mm512_shuffle_ps::<0x44>(a, b)
                } else {
                    _mm512_shuffle_ps::<0xEE>(a, b)
                }
            });
            // u[4q + c] holds, in each 128-bit lane L, column c of rows 4q..4q+4 for depths
            // 4L..4L+4 of lane L; gather the lanes across the four quads.
            let v: [__m512; 16] = std::array::from_fn(|i| {
                let c = i % 4;
                let (a, b) = if i < 8 { (u[c], u[4 + c]) } else { (u[8 + c], u[12 + c]) };
                if (i / 4) % 2 == 0 {
                    _mm512_shuffle_f32x4::<0x88>(a, b)
                } else {
                    _mm512_shuffle_f32x4::<0xDD>(a, b)
                }
            });
            for i in 0..16 {
                let c = i % 4;
                let lane_pair = i / 4; // which 128-bit lane of the source rows
                let (a, b) = match lane_pair {
                    0 => (v[c], v[8 + c]),
                    1 => (v[4 + c], v[12 + c]),
                    2 => (v[c], v[8 + c]),
                    _ => (v[4 + c], v[12 + c]),
                };
                let o = if lane_pair < 2 {
                    _mm512_shuffle_f32x4::<0x88>(a, b)
                } else {
                    _mm512_shuffle_f32x4::<0xDD>(a, b)
                };
                _mm512_storeu_ps(dst.add(i * ld_dst), o);
            }
        }
    }

    /// MR rows of A: element (r, k) at `ptr + r·rs + k·cs`.
    #[derive(Clone, Copy)]
    struct Panel {
        ptr: *const f32,
        rs: usize,
        cs: usize,
    }

    /// The epilogue of a tile and where the tile lies in C (row `r0`, column `j0`).
    #[derive(Clone, Copy)]
    struct Tail<'a> {
        epi: Epilogue<'a>,
        r0: usize,
        j0: usize,
    }

    /// One `h × w` (≤ 12 × 32) tile of C from an A panel and a packed B panel.
    #[target_feature(enable = "avx512f")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn kernel(
        kc: usize,
        a: Panel,
        b: *const f32,
        c: *mut f32,
        ldc: usize,
        h: usize,
        w: usize,
        accumulate: bool,
        tail: Tail,
    ) {
        // Twelve rows of two zmm accumulators, named so that they stay in registers (an array
        // indexed in a loop is kept on the stack).
        macro_rules! tile {
            ($($c0:ident $c1:ident $r:literal),*) => {{
                $(let mut $c0 = _mm512_setzero_ps(); let mut $c1 = _mm512_setzero_ps();)*
                // SAFETY: the packed panels hold kc · MR and kc · NR elements.
                unsafe {
                    for kk in 0..kc {
                        let b0 = _mm512_loadu_ps(b.add(kk * NR));
                        let b1 = _mm512_loadu_ps(b.add(kk * NR + 16));
                        let ak = a.ptr.add(kk * a.cs);
                        $(
                            let av = _mm512_set1_ps(*ak.add($r * a.rs));
                            $c0 = _mm512_fmadd_ps(av, b0, $c0);
                            $c1 = _mm512_fmadd_ps(av, b1, $c1);
                        )*
                    }
                }
                [$([$c0, $c1]),*]
            }};
        }
        let acc = tile!(
            c00 c01 0, c10 c11 1, c20 c21 2, c30 c31 3, c40 c41 4, c50 c51 5,
            c60 c61 6, c70 c71 7, c80 c81 8, c90 c91 9, ca0 ca1 10, cb0 cb1 11
        );
        // Masks for a partial tile's columns.
        let (m0, m1) = (crate::math::x16::lanes(w, 0), crate::math::x16::lanes(w, 16));
        for (r, acc_r) in acc.iter().enumerate().take(h) {
            // SAFETY: row r of the tile has w valid elements at c + r·ldc; masked lanes are
            // neither read nor written.
            unsafe {
                let row = c.add(r * ldc);
                for (half, (&v, m)) in acc_r.iter().zip([m0, m1]).enumerate() {
                    if m == 0 {
                        continue;
                    }
                    let p = row.add(16 * half);
                    let v =
                        if accumulate { _mm512_add_ps(v, _mm512_maskz_loadu_ps(m, p)) } else { v };
                    let col = tail.j0 + 16 * half;
                    // SAFETY: the bias has n ≥ col + (lanes of m) values, the row scale m
                    // rows (checked by sgemm_packed).
                    let v = match tail.epi {
                        Epilogue::None => v,
                        Epilogue::Bias(b) => {
                            _mm512_add_ps(v, _mm512_maskz_loadu_ps(m, b.as_ptr().add(col)))
                        }
                        Epilogue::BiasGelu(b) => {
                            let u = _mm512_add_ps(v, _mm512_maskz_loadu_ps(m, b.as_ptr().add(col)));
                            crate::math::x16::gelu_and_grad(u).0
                        }
                        Epilogue::RowScale(s) => {
                            _mm512_mul_ps(v, _mm512_set1_ps(*s.get_unchecked(tail.r0 + r)))
                        }
                    };
                    _mm512_mask_storeu_ps(p, m, v);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn naive(m: usize, n: usize, k: usize, a: View, b: View) -> Vec<f64> {
        let mut c = vec![0f64; m * n];
        for i in 0..m {
            for j in 0..n {
                let mut s = 0f64;
                for kk in 0..k {
                    // SAFETY: inside the test matrices.
                    unsafe {
                        s += f64::from(*a.ptr.add(i * a.rs + kk * a.cs))
                            * f64::from(*b.ptr.add(kk * b.rs + j * b.cs));
                    }
                }
                c[i * n + j] = s;
            }
        }
        c
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn register_transpose_of_a_16_by_16_block() {
        if !has_avx512() {
            return;
        }
        let src: Vec<f32> = (0..16 * 20).map(|v| v as f32).collect();
        let mut dst = vec![-1f32; 16 * 18];
        // SAFETY: 16 rows of 20 (read 16) and 16 rows of 18 (written 16).
        unsafe { avx512::transpose16(src.as_ptr(), 20, dst.as_mut_ptr(), 18) };
        for i in 0..16 {
            for j in 0..18 {
                let want = if j < 16 { src[j * 20 + i] } else { -1.0 };
                assert_eq!(dst[i * 18 + j], want, "dst[{i}][{j}]");
            }
        }
    }

    #[test]
    fn matches_a_naive_product_for_every_layout_and_edge() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        for &(m, n, k) in &[
            (1, 1, 1),
            (13, 33, 7),
            (96, 64, 256),
            (200, 45, 300),
            (7, 130, 513),
            (30, 96, 150),
            (5, 1536, 64),
            (1, 70, 40),
        ] {
            let av: Vec<f32> = (0..m * k).map(|_| rng.random_range(-1.0..1.0)).collect();
            let bv: Vec<f32> = (0..k * n).map(|_| rng.random_range(-1.0..1.0)).collect();
            for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
                let a =
                    if ta { View::transposed(av.as_ptr(), m) } else { View::rows(av.as_ptr(), k) };
                let b =
                    if tb { View::transposed(bv.as_ptr(), k) } else { View::rows(bv.as_ptr(), n) };
                let want = naive(m, n, k, a, b);
                for (accumulate, parallel) in [(false, true), (true, false)] {
                    let ldc = n + 3;
                    let mut c = vec![0.5f32; m * ldc];
                    // SAFETY: the views and C match the sizes above.
                    unsafe { sgemm(m, n, k, a, b, c.as_mut_ptr(), ldc, accumulate, parallel) };
                    for i in 0..m {
                        for j in 0..ldc {
                            let got = f64::from(c[i * ldc + j]);
                            let w = if j >= n {
                                0.5
                            } else {
                                want[i * n + j] + if accumulate { 0.5 } else { 0.0 }
                            };
                            assert!(
                                (got - w).abs() < 1e-4,
                                "{m}×{n}×{k} ta={ta} tb={tb} acc={accumulate}: c[{i},{j}] = {got} vs {w}"
                            );
                        }
                    }
                }
            }
        }
    }
}
