//! The vectorised inner loops of the neighbour engine: squared distances
//! from one point to a run of candidates, counting and compacting those
//! within a radius (AVX2 when the CPU has it, chosen at run time; a scalar
//! fallback of the same results otherwise), and choosing and sorting the k
//! smallest in fixed scratch buffers.

use super::{HINT_GROWTH, HINT_TRIES, Real, squared};

/// Writes the squared distances from `p` to the points `(x, y, z)` into
/// `out` (all five the same length). Compiled for several instruction sets
/// and picked at run time.
#[multiversion::multiversion(targets("x86_64+avx2", "x86_64+sse4.2"))]
pub(super) fn distances_to<S: Real>(p: [S; 3], x: &[S], y: &[S], z: &[S], out: &mut [S]) {
    for (((slot, &x), &y), &z) in out.iter_mut().zip(x).zip(y).zip(z) {
        *slot = squared(p, x, y, z);
    }
}

/// How many of `distances` are at most `tau` (vectorised).
#[multiversion::multiversion(targets("x86_64+avx2", "x86_64+sse4.2"))]
pub(super) fn count_at_most<S: Real>(distances: &[S], tau: S) -> usize {
    distances.iter().map(|&d| usize::from(d <= tau)).sum()
}

/// Writes the keys of the squared distances from `p` to the points
/// `(x, y, z)` that are at most `tau` to the front of `out` (at least as
/// long as `x`) and returns how many: [`distances_to`] and
/// [`compact_at_most`] in one pass, without storing the distances.
#[inline]
pub(super) fn scan_within<S: Real>(
    p: [S; 3],
    x: &[S],
    y: &[S],
    z: &[S],
    tau: S,
    out: &mut [u64],
) -> usize {
    #[cfg(target_arch = "x86_64")]
    if out.len() >= x.len()
        && y.len() == x.len()
        && z.len() == x.len()
        && std::arch::is_x86_feature_detected!("avx2")
    {
        let p64 = p.map(Into::<f64>::into);
        let tau64: f64 = tau.into();
        if let (Some(x), Some(y), Some(z)) = (as_slice_of(x), as_slice_of(y), as_slice_of(z)) {
            // SAFETY: AVX2 is present; the slices are checked above.
            return unsafe { avx2::scan_within_f64(p64, x, y, z, tau64, out) };
        }
        if let (Some(x), Some(y), Some(z)) = (as_slice_of(x), as_slice_of(y), as_slice_of(z)) {
            // `S` is `f32` here: narrowing its widened values is exact.
            #[allow(clippy::cast_possible_truncation)]
            let (p32, tau32) = (p64.map(|c| c as f32), tau64 as f32);
            // SAFETY: as above.
            return unsafe { avx2::scan_within_f32(p32, x, y, z, tau32, out) };
        }
    }
    scan_within_scalar(p, x, y, z, tau, out)
}

/// `v` as a slice of `T` when `S` is `T` (the vector kernels are written
/// for one coordinate type each), else `None`.
#[inline]
pub(super) fn as_slice_of<T: 'static, S: 'static>(v: &[S]) -> Option<&[T]> {
    (std::any::TypeId::of::<S>() == std::any::TypeId::of::<T>()).then(|| {
        // SAFETY: `S` and `T` are the same type (same type id).
        unsafe { std::slice::from_raw_parts(v.as_ptr().cast::<T>(), v.len()) }
    })
}

/// The portable one-pass scan (branch-free, as [`compact_at_most_scalar`]).
#[inline]
pub(super) fn scan_within_scalar<S: Real>(
    p: [S; 3],
    x: &[S],
    y: &[S],
    z: &[S],
    tau: S,
    out: &mut [u64],
) -> usize {
    let mut n = 0;
    for ((&x, &y), &z) in x.iter().zip(y).zip(z) {
        let d = squared(p, x, y, z);
        // `n` never passes the values read so far: in bounds.
        if let Some(slot) = out.get_mut(n) {
            *slot = d.to_key();
        }
        n += usize::from(d <= tau);
    }
    n
}

/// Writes the keys of the `distances` at most `tau` to the front of `out`
/// (at least as long as `distances`) and returns how many. Branch-free:
/// every key is stored, and the write position advances only past those
/// that pass, so no misprediction depends on the data.
#[inline]
pub(super) fn compact_at_most<S: Real>(distances: &[S], tau: S, out: &mut [u64]) -> usize {
    #[cfg(target_arch = "x86_64")]
    if out.len() >= distances.len()
        && std::arch::is_x86_feature_detected!("avx2")
        && let Some(distances) = as_slice_of::<f64, S>(distances)
    {
        // SAFETY: AVX2 is present; `out` is at least as long as `distances`.
        return unsafe { avx2::compact_f64(distances, tau.into(), out) };
    }
    compact_at_most_scalar(distances, tau, out)
}

/// AVX2 compaction of `f64` distances: four compared at once, the passing
/// lanes packed to the front by a permutation from a table of the sixteen
/// masks, stored together (the scalar loop stores lane by lane).
#[cfg(target_arch = "x86_64")]
pub(super) mod avx2 {
    use std::arch::x86_64::{
        __m256i, _CMP_LE_OQ, _mm256_add_epi64, _mm256_add_pd, _mm256_add_ps, _mm256_blendv_epi8,
        _mm256_castpd_si256, _mm256_castps_si256, _mm256_castsi256_si128, _mm256_cmp_pd,
        _mm256_cmp_ps, _mm256_cmpgt_epi64, _mm256_cvtepu32_epi64, _mm256_extracti128_si256,
        _mm256_loadu_pd, _mm256_loadu_ps, _mm256_loadu_si256, _mm256_maskload_epi64,
        _mm256_maskstore_epi64, _mm256_movemask_pd, _mm256_movemask_ps, _mm256_mul_pd,
        _mm256_mul_ps, _mm256_permute2x128_si256, _mm256_permute4x64_epi64,
        _mm256_permutevar8x32_epi32, _mm256_set_epi64x, _mm256_set1_epi64x, _mm256_set1_pd,
        _mm256_set1_ps, _mm256_shuffle_epi32, _mm256_storeu_si256, _mm256_sub_pd, _mm256_sub_ps,
        _mm256_unpackhi_epi64, _mm256_unpacklo_epi64, _mm256_xor_si256,
    };

    /// For each 4-bit mask, the 32-bit lane pairs of its set 64-bit lanes,
    /// in order, packed to the front.
    const fn table() -> [[i32; 8]; 16] {
        let mut t = [[0i32; 8]; 16];
        let mut mask = 0;
        while mask < 16 {
            let mut out = 0;
            let mut lane: i32 = 0;
            while lane < 4 {
                if mask & (1 << lane) != 0 {
                    t[mask][2 * out] = 2 * lane;
                    t[mask][2 * out + 1] = 2 * lane + 1;
                    out += 1;
                }
                lane += 1;
            }
            mask += 1;
        }
        t
    }
    static PACK: [[i32; 8]; 16] = table();

    /// Stores the 64-bit lanes of `lanes` whose bits are set in `mask`
    /// (below 16), in order, at `out[n..]` (all four lanes are written; those
    /// past the kept ones are overwritten later or ignored) and returns how
    /// many were kept.
    ///
    /// # Safety
    /// The CPU has AVX2 and `n + 4 <= out.len()`.
    #[inline]
    #[target_feature(enable = "avx2")]
    unsafe fn store_packed(lanes: __m256i, mask: usize, out: &mut [u64], n: usize) -> usize {
        // SAFETY: the table row holds 8 i32 (32 bytes, unaligned load); the
        // caller guarantees 4 u64 of room at `n`.
        unsafe {
            let index = _mm256_loadu_si256(PACK[mask & 15].as_ptr().cast::<__m256i>());
            let packed = _mm256_permutevar8x32_epi32(lanes, index);
            _mm256_storeu_si256(out.as_mut_ptr().add(n).cast::<__m256i>(), packed);
        }
        mask.count_ones() as usize
    }

    /// Lane-wise minimum and maximum of keys below 2^63 (signed compare).
    #[inline]
    #[target_feature(enable = "avx2")]
    fn min_max(a: __m256i, b: __m256i) -> (__m256i, __m256i) {
        let greater = _mm256_cmpgt_epi64(a, b);
        (
            _mm256_blendv_epi8(a, b, greater),
            _mm256_blendv_epi8(b, a, greater),
        )
    }

    /// One comparator stage inside a register: each lane of `x` is compared
    /// with the same lane of `partner` (a lane permutation of `x`), and keeps
    /// the minimum where `upper` is clear, the maximum where it is all ones.
    #[inline]
    #[target_feature(enable = "avx2")]
    fn in_register_stage(x: __m256i, partner: __m256i, upper: __m256i) -> __m256i {
        // Take the partner where it is the wanted one: smaller in a lower
        // lane (x > partner), not smaller in an upper lane.
        let take = _mm256_xor_si256(_mm256_cmpgt_epi64(x, partner), upper);
        _mm256_blendv_epi8(x, partner, take)
    }

    /// The last two stages of a bitonic merge, inside each register: lanes
    /// two apart, then neighbours.
    #[inline]
    #[target_feature(enable = "avx2")]
    fn finish_in_register(x: __m256i) -> __m256i {
        let upper_half = _mm256_set_epi64x(-1, -1, 0, 0);
        let odd = _mm256_set_epi64x(-1, 0, -1, 0);
        let x = in_register_stage(x, _mm256_permute4x64_epi64::<0b01_00_11_10>(x), upper_half);
        in_register_stage(x, _mm256_shuffle_epi32::<0b01_00_11_10>(x), odd)
    }

    #[inline]
    #[target_feature(enable = "avx2")]
    fn reversed(x: __m256i) -> __m256i {
        _mm256_permute4x64_epi64::<0b00_01_10_11>(x)
    }

    /// Leaves the `kept` smallest of `keys` (at most 32, at least `kept`)
    /// ascending at its front, branch-free: a sorting network in eight
    /// registers (std's sort mispredicts about ten branches on each of the
    /// ~20–32 values a point keeps). Keys must be below 2^63 (the bits of
    /// non-negative `f32`/`f64` values are).
    ///
    /// The 8-input network of 19 comparators sorts the four columns of the
    /// 8 × 4 array of registers at once; a transpose makes each column two
    /// registers; bitonic merges join the columns into runs of 16, then 32.
    ///
    /// # Safety
    /// The CPU has AVX2, `keys.len() <= 32` and `kept <= keys.len()`.
    #[target_feature(enable = "avx2")]
    pub(in crate::spatial::knn) unsafe fn sort_up_to_32(keys: &mut [u64], kept: usize) {
        #[allow(clippy::cast_possible_wrap)]
        let (count, kept) = (
            _mm256_set1_epi64x(keys.len() as i64),
            _mm256_set1_epi64x(kept as i64),
        );
        let pad = _mm256_set1_epi64x(i64::MAX);
        let lanes = _mm256_set_epi64x(3, 2, 1, 0);
        let base = keys.as_mut_ptr().cast::<i64>();
        // Slot `4·i + lane`: the key there, or the pad past the end.
        let load = |i: i64| {
            let slot = _mm256_add_epi64(lanes, _mm256_set1_epi64x(4 * i));
            let inside = _mm256_cmpgt_epi64(count, slot);
            // `wrapping_add`: past the length the address is never read, but
            // `add` would already be out of bounds there.
            let address = base.wrapping_add(4 * i as usize);
            // SAFETY: the masked load reads only the lanes of slots below
            // the length, all inside `keys`.
            let loaded = unsafe { _mm256_maskload_epi64(address, inside) };
            _mm256_blendv_epi8(pad, loaded, inside)
        };
        let (mut r0, mut r1, mut r2, mut r3) = (load(0), load(1), load(2), load(3));
        let (mut r4, mut r5, mut r6, mut r7) = (load(4), load(5), load(6), load(7));
        macro_rules! cmp {
            ($a:ident, $b:ident) => {
                ($a, $b) = min_max($a, $b);
            };
        }
        // The columns: Batcher-style optimal network for 8 inputs.
        cmp!(r0, r2);
        cmp!(r1, r3);
        cmp!(r4, r6);
        cmp!(r5, r7);
        cmp!(r0, r4);
        cmp!(r1, r5);
        cmp!(r2, r6);
        cmp!(r3, r7);
        cmp!(r0, r1);
        cmp!(r2, r3);
        cmp!(r4, r5);
        cmp!(r6, r7);
        cmp!(r2, r4);
        cmp!(r3, r5);
        cmp!(r1, r4);
        cmp!(r3, r6);
        cmp!(r1, r2);
        cmp!(r3, r4);
        cmp!(r5, r6);
        // Transpose each 4 × 4 half: column c of rows 0–3, of rows 4–7.
        let (l0, l1, l2, l3) = transpose(r0, r1, r2, r3);
        let (h0, h1, h2, h3) = transpose(r4, r5, r6, r7);
        // Runs of 8 are (l_c, h_c); merge columns 0 + 1 and 2 + 3.
        let (mut a0, mut a1, mut a2, mut a3) = (l0, h0, reversed(h1), reversed(l1));
        let (mut b0, mut b1, mut b2, mut b3) = (l2, h2, reversed(h3), reversed(l3));
        cmp!(a0, a2);
        cmp!(a1, a3);
        cmp!(a0, a1);
        cmp!(a2, a3);
        cmp!(b0, b2);
        cmp!(b1, b3);
        cmp!(b0, b1);
        cmp!(b2, b3);
        let (a0, a1, a2, a3) = (
            finish_in_register(a0),
            finish_in_register(a1),
            finish_in_register(a2),
            finish_in_register(a3),
        );
        let (b0, b1, b2, b3) = (
            finish_in_register(b0),
            finish_in_register(b1),
            finish_in_register(b2),
            finish_in_register(b3),
        );
        // The two runs of 16 into 32.
        let (mut s0, mut s1, mut s2, mut s3) = (a0, a1, a2, a3);
        let (mut s4, mut s5, mut s6, mut s7) =
            (reversed(b3), reversed(b2), reversed(b1), reversed(b0));
        cmp!(s0, s4);
        cmp!(s1, s5);
        cmp!(s2, s6);
        cmp!(s3, s7);
        cmp!(s0, s2);
        cmp!(s1, s3);
        cmp!(s4, s6);
        cmp!(s5, s7);
        cmp!(s0, s1);
        cmp!(s2, s3);
        cmp!(s4, s5);
        cmp!(s6, s7);
        let store = |i: i64, x: __m256i| {
            let slot = _mm256_add_epi64(lanes, _mm256_set1_epi64x(4 * i));
            let wanted = _mm256_cmpgt_epi64(kept, slot);
            let address = base.wrapping_add(4 * i as usize);
            // SAFETY: the masked store writes only the lanes of slots below
            // `kept <= len`, all inside `keys`.
            unsafe { _mm256_maskstore_epi64(address, wanted, finish_in_register(x)) };
        };
        store(0, s0);
        store(1, s1);
        store(2, s2);
        store(3, s3);
        store(4, s4);
        store(5, s5);
        store(6, s6);
        store(7, s7);
    }

    /// Transposes a 4 × 4 block of 64-bit lanes held in four registers.
    #[inline]
    #[target_feature(enable = "avx2")]
    fn transpose(
        q0: __m256i,
        q1: __m256i,
        q2: __m256i,
        q3: __m256i,
    ) -> (__m256i, __m256i, __m256i, __m256i) {
        let t0 = _mm256_unpacklo_epi64(q0, q1);
        let t1 = _mm256_unpackhi_epi64(q0, q1);
        let t2 = _mm256_unpacklo_epi64(q2, q3);
        let t3 = _mm256_unpackhi_epi64(q2, q3);
        (
            _mm256_permute2x128_si256::<0x20>(t0, t2),
            _mm256_permute2x128_si256::<0x20>(t1, t3),
            _mm256_permute2x128_si256::<0x31>(t0, t2),
            _mm256_permute2x128_si256::<0x31>(t1, t3),
        )
    }

    /// As [`super::scan_within`] for `f64`: the squared distances in the
    /// same operation order as [`super::squared`], `(dx·dx + dy·dy) + dz·dz`
    /// with no fused multiply-add, so they equal the scalar ones bit for bit.
    ///
    /// # Safety
    /// The CPU has AVX2; `x`, `y`, `z` have one length and `out` is at least
    /// that long.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn scan_within_f64(
        p: [f64; 3],
        x: &[f64],
        y: &[f64],
        z: &[f64],
        tau: f64,
        out: &mut [u64],
    ) -> usize {
        let len = x.len();
        let (px, py, pz) = (
            _mm256_set1_pd(p[0]),
            _mm256_set1_pd(p[1]),
            _mm256_set1_pd(p[2]),
        );
        let t = _mm256_set1_pd(tau);
        let mut n = 0usize;
        let mut i = 0usize;
        while i + 4 <= len {
            // SAFETY: `i + 4 <= len` for all three slices (one length), and
            // `n <= i`, so the 4 lanes stored at `n` end within
            // `len <= out.len()`.
            unsafe {
                let dx = _mm256_sub_pd(px, _mm256_loadu_pd(x.as_ptr().add(i)));
                let dy = _mm256_sub_pd(py, _mm256_loadu_pd(y.as_ptr().add(i)));
                let dz = _mm256_sub_pd(pz, _mm256_loadu_pd(z.as_ptr().add(i)));
                let d = _mm256_add_pd(
                    _mm256_add_pd(_mm256_mul_pd(dx, dx), _mm256_mul_pd(dy, dy)),
                    _mm256_mul_pd(dz, dz),
                );
                #[allow(clippy::cast_sign_loss)]
                let mask = _mm256_movemask_pd(_mm256_cmp_pd::<_CMP_LE_OQ>(d, t)) as usize & 15;
                n += store_packed(_mm256_castpd_si256(d), mask, out, n);
            }
            i += 4;
        }
        // The last few points inline: calling `scan_within_scalar` for them
        // measured 2.6 % more instructions over a whole 1 M-point SOR.
        while i < len {
            let d = super::squared(p, x[i], y[i], z[i]);
            if let Some(slot) = out.get_mut(n) {
                *slot = d.to_bits();
            }
            n += usize::from(d <= tau);
            i += 1;
        }
        n
    }

    /// As [`super::scan_within`] for `f32`: eight distances at a time (in
    /// the scalar operation order, so equal bit for bit), each half of the
    /// eight widened to the `u64` keys of [`super::Real::to_key`] and packed
    /// as [`scan_within_f64`] packs.
    ///
    /// # Safety
    /// The CPU has AVX2; `x`, `y`, `z` have one length and `out` is at least
    /// that long.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn scan_within_f32(
        p: [f32; 3],
        x: &[f32],
        y: &[f32],
        z: &[f32],
        tau: f32,
        out: &mut [u64],
    ) -> usize {
        let len = x.len();
        let (px, py, pz) = (
            _mm256_set1_ps(p[0]),
            _mm256_set1_ps(p[1]),
            _mm256_set1_ps(p[2]),
        );
        let t = _mm256_set1_ps(tau);
        let mut n = 0usize;
        let mut i = 0usize;
        while i + 8 <= len {
            // SAFETY: `i + 8 <= len` for all three slices (one length). Each
            // half stores 4 lanes at `n`, which is at most `i` before the
            // first and `i + 4` before the second, so both stores end within
            // `i + 8 <= len <= out.len()`.
            unsafe {
                let dx = _mm256_sub_ps(px, _mm256_loadu_ps(x.as_ptr().add(i)));
                let dy = _mm256_sub_ps(py, _mm256_loadu_ps(y.as_ptr().add(i)));
                let dz = _mm256_sub_ps(pz, _mm256_loadu_ps(z.as_ptr().add(i)));
                let d = _mm256_add_ps(
                    _mm256_add_ps(_mm256_mul_ps(dx, dx), _mm256_mul_ps(dy, dy)),
                    _mm256_mul_ps(dz, dz),
                );
                #[allow(clippy::cast_sign_loss)]
                let mask = _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_LE_OQ>(d, t)) as usize & 255;
                let bits = _mm256_castps_si256(d);
                let low = _mm256_cvtepu32_epi64(_mm256_castsi256_si128(bits));
                n += store_packed(low, mask & 15, out, n);
                let high = _mm256_cvtepu32_epi64(_mm256_extracti128_si256::<1>(bits));
                n += store_packed(high, mask >> 4, out, n);
            }
            i += 8;
        }
        // The last few points inline, as in `scan_within_f64`.
        while i < len {
            let d = super::squared(p, x[i], y[i], z[i]);
            if let Some(slot) = out.get_mut(n) {
                *slot = u64::from(d.to_bits());
            }
            n += usize::from(d <= tau);
            i += 1;
        }
        n
    }

    /// As [`super::compact_at_most`] for `f64`.
    ///
    /// # Safety
    /// The CPU has AVX2 and `out.len() >= distances.len()`.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn compact_f64(distances: &[f64], tau: f64, out: &mut [u64]) -> usize {
        let t = _mm256_set1_pd(tau);
        let mut n = 0usize;
        let mut chunks = distances.chunks_exact(4);
        for chunk in &mut chunks {
            // SAFETY: `chunk` holds 4 f64 (unaligned load allowed).
            let v = unsafe { _mm256_loadu_pd(chunk.as_ptr()) };
            #[allow(clippy::cast_sign_loss)]
            let mask = _mm256_movemask_pd(_mm256_cmp_pd::<_CMP_LE_OQ>(v, t)) as usize & 15;
            if mask != 0 {
                // SAFETY: `n` is at most the number of distances before this
                // chunk, so the 4 lanes stored at `n` end within
                // `distances.len() <= out.len()`.
                n += unsafe { store_packed(_mm256_castpd_si256(v), mask, out, n) };
            }
        }
        for &d in chunks.remainder() {
            if let Some(slot) = out.get_mut(n) {
                *slot = d.to_bits();
            }
            n += usize::from(d <= tau);
        }
        n
    }
}

/// The portable compaction.
#[inline]
pub(super) fn compact_at_most_scalar<S: Real>(distances: &[S], tau: S, out: &mut [u64]) -> usize {
    let mut n = 0;
    let mut blocks = distances.chunks_exact(8);
    let mut base = 0;
    for block in &mut blocks {
        // Candidates come in runs of nearby points: most blocks of eight
        // hold none within `tau`, and a vectorised test skips them.
        if block.iter().fold(false, |any, &d| any | (d <= tau)) {
            for &d in block {
                // `n` never passes the values read so far: in bounds.
                if let Some(slot) = out.get_mut(n) {
                    *slot = d.to_key();
                }
                n += usize::from(d <= tau);
            }
        }
        base += 8;
    }
    let _ = base;
    for &d in blocks.remainder() {
        if let Some(slot) = out.get_mut(n) {
            *slot = d.to_key();
        }
        n += usize::from(d <= tau);
    }
    n
}

/// Leaves the keys of the `min(k, len)` smallest `distances`, ascending,
/// at the front of `out` (at least as long as `distances`) and returns how
/// many. `hint` is a squared distance expected to hold about k of them (the
/// previous, neighbouring point's k-th): the smallest of a few radii from it
/// that holds k is found by counting, and only those values are gathered and
/// sorted. The result is exact whatever the hint.
pub(super) fn select_k_smallest<S: Real>(
    distances: &[S],
    k: usize,
    hint: Option<S>,
    out: &mut [u64],
) -> usize {
    let mut count = None;
    if let Some(hint) = hint {
        let mut radius_sq: f64 = hint.into();
        for _ in 0..HINT_TRIES {
            let tau = S::from_f64(radius_sq);
            if count_at_most(distances, tau) >= k {
                count = Some(compact_at_most(distances, tau, out));
                break;
            }
            radius_sq *= HINT_GROWTH;
        }
    }
    let count = count.unwrap_or_else(|| {
        for (slot, d) in out.iter_mut().zip(distances) {
            *slot = d.to_key();
        }
        distances.len()
    });
    sort_k_smallest(&mut out[..count], k)
}

/// Leaves the `min(k, len)` smallest of `chosen` ascending at its front and
/// returns how many (what follows them is left unspecified). Keys must be
/// below 2^63, as those of non-negative `f32`/`f64` values are: the vector
/// network compares them as signed integers.
#[inline]
pub(super) fn sort_k_smallest(chosen: &mut [u64], k: usize) -> usize {
    debug_assert!(chosen.iter().all(|&key| key >> 63 == 0));
    let count = chosen.len();
    let kept = count.min(k);
    #[cfg(target_arch = "x86_64")]
    if count > 16 && count <= 32 && std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: AVX2 is present; at most 32 keys, `kept <= count`.
        unsafe { avx2::sort_up_to_32(chosen, kept) };
        return kept;
    }
    if count <= k || (count <= 2 * k && count <= SORT_ALL) {
        // A few more than k (the usual case, the radius being counted):
        // sorting them all costs less than partitioning first.
        chosen.sort_unstable();
    } else {
        chosen.select_nth_unstable(k - 1);
        chosen[..kept].sort_unstable();
    }
    kept
}

/// Up to this many values within the counted radius are sorted whole.
pub(super) const SORT_ALL: usize = 48;

/// Makes `buffer` at least `len` long, growing only (no clearing).
#[inline]
pub(super) fn grow(buffer: &mut Vec<u64>, len: usize) {
    if buffer.len() < len {
        buffer.resize(len, 0);
    }
}
