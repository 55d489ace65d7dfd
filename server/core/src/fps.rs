//! Greedy farthest-point sampling over f32 points, vectorised on x86_64 (AVX2 where the CPU
//! has it) and bit for bit the straightforward scalar pass: the per-frame subsampling of the
//! point cloud (`cloud`).

/// Reused buffers of `farthest_point_sample`: the points by coordinate and each point's
/// squared distance to the nearest point picked so far.
#[derive(Default)]
pub struct FpsScratch {
    xs: Vec<f32>,
    ys: Vec<f32>,
    zs: Vec<f32>,
    distances: Vec<f32>,
}

/// Greedy farthest-point sampling of `k` points from `points`, starting at `start`: calls
/// `emit` with the index of each pick in order. Each next pick is the first point (lowest
/// index) at the largest squared distance, in f32, to the picks so far.
pub fn farthest_point_sample(
    points: &[[f32; 3]],
    k: usize,
    start: usize,
    scratch: &mut FpsScratch,
    mut emit: impl FnMut(usize),
) {
    if points.is_empty() || k == 0 {
        return;
    }
    let FpsScratch {
        xs,
        ys,
        zs,
        distances,
    } = scratch;
    xs.clear();
    ys.clear();
    zs.clear();
    xs.extend(points.iter().map(|p| p[0]));
    ys.extend(points.iter().map(|p| p[1]));
    zs.extend(points.iter().map(|p| p[2]));
    distances.clear();
    distances.resize(points.len(), f32::INFINITY);
    let mut current = start.min(points.len() - 1);
    for _ in 0..k.min(points.len()) {
        emit(current);
        current = update_distances(xs, ys, zs, distances, points[current]);
    }
}

/// Lowers each point's distance to its squared distance from `c` where that is smaller and
/// returns the first index (lowest) of the largest distance. Vectorised: AVX2 where the CPU has it, the same arithmetic
/// (sub, mul, add, min in f32, never fused) either way, so results are bit-identical.
fn update_distances(xs: &[f32], ys: &[f32], zs: &[f32], d: &mut [f32], c: [f32; 3]) -> usize {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2, checked just above.
            return unsafe { update_distances_avx2(xs, ys, zs, d, c) };
        }
    }
    update_distances_portable(xs, ys, zs, d, c)
}

/// `update_distances_portable` in AVX2, 8 lanes: the same f32 operations in the same order
/// (`min_ps(e, d)` is `if e < d { e } else { d }`), ties to the lowest index.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn update_distances_avx2(
    xs: &[f32],
    ys: &[f32],
    zs: &[f32],
    d: &mut [f32],
    c: [f32; 3],
) -> usize {
    use std::arch::x86_64::*;
    let n = d.len();
    assert!(xs.len() >= n && ys.len() >= n && zs.len() >= n);
    let body = n / 8 * 8;
    let (cx, cy, cz) = (
        _mm256_set1_ps(c[0]),
        _mm256_set1_ps(c[1]),
        _mm256_set1_ps(c[2]),
    );
    let mut best = _mm256_set1_ps(f32::NEG_INFINITY);
    let mut best_at = _mm256_setzero_si256();
    let mut at = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    let eight = _mm256_set1_epi32(8);
    let mut i = 0;
    while i < body {
        // SAFETY: i + 8 <= body <= n <= each slice's length.
        let (x, y, z, old) = unsafe {
            (
                _mm256_loadu_ps(xs.as_ptr().add(i)),
                _mm256_loadu_ps(ys.as_ptr().add(i)),
                _mm256_loadu_ps(zs.as_ptr().add(i)),
                _mm256_loadu_ps(d.as_ptr().add(i)),
            )
        };
        let (dx, dy, dz) = (
            _mm256_sub_ps(x, cx),
            _mm256_sub_ps(y, cy),
            _mm256_sub_ps(z, cz),
        );
        let e = _mm256_add_ps(
            _mm256_add_ps(_mm256_mul_ps(dx, dx), _mm256_mul_ps(dy, dy)),
            _mm256_mul_ps(dz, dz),
        );
        let m = _mm256_min_ps(e, old);
        // SAFETY: as for the loads.
        unsafe { _mm256_storeu_ps(d.as_mut_ptr().add(i), m) };
        let better = _mm256_cmp_ps::<_CMP_GT_OQ>(m, best);
        best = _mm256_blendv_ps(best, m, better);
        best_at = _mm256_blendv_epi8(best_at, at, _mm256_castps_si256(better));
        at = _mm256_add_epi32(at, eight);
        i += 8;
    }
    let mut lane_best = [0f32; 8];
    let mut lane_at = [0u32; 8];
    // SAFETY: 8 floats and 8 u32s, unaligned stores.
    unsafe {
        _mm256_storeu_ps(lane_best.as_mut_ptr(), best);
        _mm256_storeu_si256(lane_at.as_mut_ptr().cast(), best_at);
    }
    finish_argmax(xs, ys, zs, d, c, body, &lane_best, &lane_at)
}

/// Reduces per-lane maxima (each lane's first occurrence) to the first global one, then
/// updates and considers the tail `body..` (later than every lane's index).
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn finish_argmax(
    xs: &[f32],
    ys: &[f32],
    zs: &[f32],
    d: &mut [f32],
    c: [f32; 3],
    body: usize,
    lane_best: &[f32],
    lane_at: &[u32],
) -> usize {
    let (mut max, mut max_at) = (f32::NEG_INFINITY, usize::MAX);
    for (&b, &i) in lane_best.iter().zip(lane_at) {
        let i = i as usize;
        if body > 0 && (b > max || (b == max && i < max_at)) {
            (max, max_at) = (b, i);
        }
    }
    for i in body..d.len() {
        let (dx, dy, dz) = (xs[i] - c[0], ys[i] - c[1], zs[i] - c[2]);
        let e = dx * dx + dy * dy + dz * dz;
        if e < d[i] {
            d[i] = e;
        }
        if d[i] > max || max_at == usize::MAX {
            (max, max_at) = (d[i], i);
        }
    }
    if max_at == usize::MAX { 0 } else { max_at }
}

#[inline(always)]
fn update_distances_portable(
    xs: &[f32],
    ys: &[f32],
    zs: &[f32],
    d: &mut [f32],
    c: [f32; 3],
) -> usize {
    const LANES: usize = 16;
    let n = d.len();
    let (xs, ys, zs) = (&xs[..n], &ys[..n], &zs[..n]);
    // Per lane: the largest distance so far and the first index holding it.
    let mut best = [f32::NEG_INFINITY; LANES];
    let mut best_at = [0u32; LANES];
    let mut at: [u32; LANES] = std::array::from_fn(|l| l as u32);
    let body = n / LANES * LANES;
    for (((x, y), z), dd) in xs[..body]
        .chunks_exact(LANES)
        .zip(ys[..body].chunks_exact(LANES))
        .zip(zs[..body].chunks_exact(LANES))
        .zip(d[..body].chunks_exact_mut(LANES))
    {
        for l in 0..LANES {
            let (dx, dy, dz) = (x[l] - c[0], y[l] - c[1], z[l] - c[2]);
            let e = dx * dx + dy * dy + dz * dz;
            let m = if e < dd[l] { e } else { dd[l] };
            dd[l] = m;
            let better = m > best[l];
            best[l] = if better { m } else { best[l] };
            best_at[l] = if better { at[l] } else { best_at[l] };
            at[l] += LANES as u32;
        }
    }
    finish_argmax(xs, ys, zs, d, c, body, &best, &best_at)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    #[test]
    fn fps_spreads_points() {
        // Two clusters far apart: two samples must take one from each.
        let mut pts = vec![[0.0, 0.0, 0.0]; 50];
        pts.extend(vec![[1.0, 0.0, 0.0]; 50]);
        let mut got = Vec::new();
        farthest_point_sample(&pts, 2, 0, &mut FpsScratch::default(), |i| got.push(pts[i]));
        assert_eq!(got, vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]);
    }

    /// The straightforward FPS this module had, for the vectorised one to match bit for bit.
    fn reference_fps(points: &[[f32; 3]], k: usize, start: usize) -> Vec<usize> {
        let mut distances = vec![f32::INFINITY; points.len()];
        let mut current = start.min(points.len() - 1);
        let mut out = Vec::new();
        for _ in 0..k.min(points.len()) {
            out.push(current);
            let c = points[current];
            let mut best = (0usize, -1.0f32);
            for (i, p) in points.iter().enumerate() {
                let d = (p[0] - c[0]).powi(2) + (p[1] - c[1]).powi(2) + (p[2] - c[2]).powi(2);
                if d < distances[i] {
                    distances[i] = d;
                }
                if distances[i] > best.1 {
                    best = (i, distances[i]);
                }
            }
            current = best.0;
        }
        out
    }

    #[test]
    fn fps_matches_the_reference_bit_for_bit() {
        let mut rng = Rng::new(11);
        let mut scratch = FpsScratch::default();
        for n in [1usize, 7, 16, 17, 100, 1000, 2051] {
            // Coarse coordinates make equal distances (ties) common.
            let pts: Vec<[f32; 3]> = (0..n)
                .map(|_| std::array::from_fn(|_| (rng.below(9) as f32) * 0.01 + 0.3))
                .collect();
            for k in [1, 5, n / 3 + 1, n] {
                let start = rng.below(n);
                let mut got = Vec::new();
                farthest_point_sample(&pts, k, start, &mut scratch, |i| got.push(i));
                assert_eq!(got, reference_fps(&pts, k, start), "n {n} k {k}");
            }
        }
    }
}
