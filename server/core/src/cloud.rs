//! Point clouds from the wrist camera: back-projection of labelled depth, farthest-point
//! sampling per frame, aggregation over the episode in the world frame, and the fixed-size
//! observation in the current `ee` frame. Owns no rendering and no physics.
//!
//! Memory is bounded: each class keeps at most `CloudConfig::reservoir()` points, a uniform
//! random subset of every point the episode has added (reservoir sampling, Vitter's algorithm
//! R). The observation draws its rows uniformly from what memory holds, so it is distributed
//! exactly as a uniform draw from all points seen, as it was when memory kept them all; while a
//! class has not overflowed its reservoir nothing changes at all (no random number is drawn).

use nalgebra::{Isometry3, Point3};

use crate::camera::{Frame, Intrinsics, Label};
use crate::rng::Rng;

/// How many points each frame adds and each observation holds.
#[derive(Clone, Copy, Debug)]
pub struct CloudConfig {
    pub num_points: usize,
    pub max_target_points: usize,
    pub first_frame_points: usize,
    pub frame_points: usize,
}

/// The least number of points memory keeps per class (when `num_points` is smaller): about 28
/// frames of target points at the default budgets before the reservoir starts replacing.
pub const MIN_RESERVOIR_POINTS: usize = 8192;

impl CloudConfig {
    /// Points memory keeps per class: at least `num_points`, so an observation never has to
    /// repeat a point while more distinct ones were seen.
    pub fn reservoir(&self) -> usize {
        self.num_points.max(MIN_RESERVOIR_POINTS)
    }
}

/// Target and obstacle points seen so far this episode, world frame: all of them while a class
/// has fewer than `CloudConfig::reservoir()`, a uniform random subset of that size after.
#[derive(Default)]
pub struct CloudMemory {
    pub target_world: Vec<[f32; 3]>,
    pub obstacle_world: Vec<[f32; 3]>,
    /// Points added to each class this episode (memory holds min(seen, reservoir) of them).
    target_seen: usize,
    obstacle_seen: usize,
    reservoir_cap: usize,
    frames: usize,
    target_pixels: Vec<u32>,
    obstacle_pixels: Vec<u32>,
    index_scratch: Vec<u32>,
    candidates: Vec<[f32; 3]>,
    fps: FpsScratch,
}

impl CloudMemory {
    pub fn clear(&mut self) {
        self.target_world.clear();
        self.obstacle_world.clear();
        self.target_seen = 0;
        self.obstacle_seen = 0;
        self.frames = 0;
    }

    /// Target points added this episode (memory may hold a uniform subset of them).
    pub fn target_seen(&self) -> usize {
        self.target_seen
    }

    /// Pixels of the last frame added that show the target (every target pixel has a depth, so
    /// this is `frame.count(Label::Target)` without another pass over the frame).
    pub fn last_target_pixels(&self) -> usize {
        self.target_pixels.len()
    }

    /// Obstacle points added this episode.
    pub fn obstacle_seen(&self) -> usize {
        self.obstacle_seen
    }

    /// Adds one frame's target and obstacle points; returns the number of target points added.
    pub fn add_frame(
        &mut self,
        cfg: &CloudConfig,
        frame: &Frame,
        k: &Intrinsics,
        world_from_camera: &Isometry3<f64>,
        rng: &mut Rng,
    ) -> usize {
        let budget = if self.frames == 0 {
            cfg.first_frame_points
        } else {
            cfg.frame_points
        };
        self.frames += 1;
        self.reservoir_cap = cfg.reservoir();
        classify_pixels(
            &frame.labels,
            &frame.depth_m,
            &mut self.target_pixels,
            &mut self.obstacle_pixels,
        );
        let target_added = self.add_class(
            frame,
            k,
            world_from_camera,
            Label::Target,
            budget / 2,
            rng,
            true,
        );
        self.add_class(
            frame,
            k,
            world_from_camera,
            Label::Obstacle,
            budget - target_added,
            rng,
            false,
        );
        target_added
    }

    #[allow(clippy::too_many_arguments)]
    fn add_class(
        &mut self,
        frame: &Frame,
        k: &Intrinsics,
        world_from_camera: &Isometry3<f64>,
        label: Label,
        budget: usize,
        rng: &mut Rng,
        target: bool,
    ) -> usize {
        let pixels = if target {
            &mut self.target_pixels
        } else {
            &mut self.obstacle_pixels
        };
        debug_assert!(label == Label::Target || !target);
        if pixels.is_empty() || budget == 0 {
            return 0;
        }
        // FPS is quadratic: first thin to a few times the budget at random (a partial
        // Fisher-Yates shuffle in place: the same draws and picks as shuffling indices).
        let cap = 4 * budget;
        let pixels: &[u32] = if pixels.len() > cap {
            let n = pixels.len();
            for i in 0..cap {
                let j = i + rng.below(n - i);
                pixels.swap(i, j);
            }
            &pixels[..cap]
        } else {
            pixels
        };
        self.candidates.clear();
        let size = frame.size as usize;
        for &i in pixels {
            let (u, v) = ((i as usize % size) as f64, (i as usize / size) as f64);
            let p_cam = k.back_project(u, v, frame.depth_m[i as usize] as f64);
            let p = world_from_camera * Point3::from(p_cam);
            self.candidates.push([p.x as f32, p.y as f32, p.z as f32]);
        }
        let keep = budget.min(self.candidates.len());
        let start = rng.below(self.candidates.len());
        let reservoir = self.reservoir_cap;
        let (out, seen) = if target {
            (&mut self.target_world, &mut self.target_seen)
        } else {
            (&mut self.obstacle_world, &mut self.obstacle_seen)
        };
        // Draws for the reservoir come after FPS's: FPS itself draws nothing.
        let mut picked = std::mem::take(&mut self.index_scratch);
        picked.clear();
        farthest_point_sample(&self.candidates, keep, start, &mut self.fps, |i| {
            picked.push(i as u32)
        });
        for &i in &picked {
            let p = self.candidates[i as usize];
            if out.len() < reservoir {
                out.push(p);
            } else {
                // Algorithm R: the n-th point seen replaces a random slot with chance cap/n.
                let j = rng.below(*seen + 1);
                if j < reservoir {
                    out[j] = p;
                }
            }
            *seen += 1;
        }
        self.index_scratch = picked;
        keep
    }

    /// Writes the observation: `num_points` rows of (x, y, z, mask) in the frame `ee`, at most
    /// `max_target_points` on the target (mask 0), the rest obstacles (mask 1), padded by
    /// repeating points when memory holds fewer. Returns false when memory is empty.
    pub fn observe(
        &mut self,
        cfg: &CloudConfig,
        world_from_ee: &Isometry3<f64>,
        rng: &mut Rng,
        out: &mut [f32],
    ) -> bool {
        debug_assert_eq!(out.len(), 4 * cfg.num_points);
        let (nt, no) = (self.target_world.len(), self.obstacle_world.len());
        if nt + no == 0 {
            out.fill(0.0);
            return false;
        }
        let want_target = if no == 0 {
            cfg.num_points
        } else {
            cfg.max_target_points.min(cfg.num_points)
        };
        let take_target = if nt == 0 {
            0
        } else {
            want_target.min(cfg.num_points)
        };
        let ee_from_world = world_from_ee.inverse();
        let (targets, obstacles, scratch) = (
            &self.target_world,
            &self.obstacle_world,
            &mut self.index_scratch,
        );
        let mut row = 0;
        let mut write = |p: [f32; 3], mask: f32, row: &mut usize| {
            let q = ee_from_world * Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
            out[4 * *row..4 * *row + 4]
                .copy_from_slice(&[q.x as f32, q.y as f32, q.z as f32, mask]);
            *row += 1;
        };
        // Target rows: a random subset when there are more than wanted, all of them plus random
        // repeats otherwise (only when there is nothing else to fill with).
        let n_target_rows = if no == 0 {
            take_target
        } else {
            take_target.min(nt)
        };
        sample_indices(nt, n_target_rows, rng, scratch, |i| {
            write(targets[i], Label::Target as u8 as f32, &mut row)
        });
        let rest = cfg.num_points - row;
        if no > 0 {
            sample_indices(no, rest, rng, scratch, |i| {
                write(obstacles[i], Label::Obstacle as u8 as f32, &mut row)
            });
        } else if nt > 0 && rest > 0 {
            sample_indices(nt, rest, rng, scratch, |i| {
                write(targets[i], Label::Target as u8 as f32, &mut row)
            });
        }
        true
    }
}

/// Row-major indices of the pixels with a depth (> 0) labelled target and obstacle, into
/// `target` and `obstacle` (cleared first; no allocation once they have grown). Most pixels
/// are neither (robot, table, floor, nothing), so SSE2 tests 16 labels at a time and only
/// the matches are looked at one by one, in ascending order: the same lists as a scalar pass.
fn classify_pixels(labels: &[u8], depth: &[f32], target: &mut Vec<u32>, obstacle: &mut Vec<u32>) {
    target.clear();
    obstacle.clear();
    let n = labels.len().min(depth.len());
    let mut visit = |i: usize| {
        if depth[i] > 0.0 {
            match labels[i] {
                l if l == Label::Target as u8 => target.push(i as u32),
                l if l == Label::Obstacle as u8 => obstacle.push(i as u32),
                _ => {}
            }
        }
    };
    #[cfg(not(target_arch = "x86_64"))]
    let body = 0;
    #[cfg(target_arch = "x86_64")]
    let body = {
        use std::arch::x86_64::*;
        let body = n / 16 * 16;
        // SAFETY: SSE2 is part of the x86_64 baseline; each load reads labels[base..base + 16]
        // with base + 16 <= body <= n.
        unsafe {
            let (t, o) = (
                _mm_set1_epi8(Label::Target as i8),
                _mm_set1_epi8(Label::Obstacle as i8),
            );
            let mut base = 0;
            while base < body {
                let v = _mm_loadu_si128(labels.as_ptr().add(base).cast());
                let hit = _mm_or_si128(_mm_cmpeq_epi8(v, t), _mm_cmpeq_epi8(v, o));
                let mut mask = _mm_movemask_epi8(hit) as u32;
                while mask != 0 {
                    visit(base + mask.trailing_zeros() as usize);
                    mask &= mask - 1;
                }
                base += 16;
            }
        }
        body
    };
    (body..n).for_each(visit);
}

/// Calls `f` with `k` indices of 0..n: distinct while k <= n, then every index once and random
/// repeats.
fn sample_indices(
    n: usize,
    k: usize,
    rng: &mut Rng,
    scratch: &mut Vec<u32>,
    mut f: impl FnMut(usize),
) {
    if n == 0 || k == 0 {
        return;
    }
    if k <= n {
        // Partial Fisher-Yates over a reused index buffer: no allocation once it has grown.
        scratch.clear();
        scratch.extend(0..n as u32);
        for i in 0..k {
            let j = i + rng.below(n - i);
            scratch.swap(i, j);
            f(scratch[i] as usize);
        }
    } else {
        (0..n).for_each(&mut f);
        for _ in n..k {
            f(rng.below(n));
        }
    }
}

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

    #[test]
    fn classify_matches_a_scalar_pass() {
        let mut rng = Rng::new(7);
        for n in [0usize, 1, 15, 16, 17, 50_176, 50_177] {
            let labels: Vec<u8> = (0..n).map(|_| rng.below(4) as u8).collect();
            let depth: Vec<f32> = (0..n).map(|_| [0.0, 0.5, -1.0][rng.below(3)]).collect();
            let (mut t, mut o) = (Vec::new(), Vec::new());
            classify_pixels(&labels, &depth, &mut t, &mut o);
            let want = |label: Label| -> Vec<u32> {
                (0..n as u32)
                    .filter(|&i| depth[i as usize] > 0.0 && labels[i as usize] == label as u8)
                    .collect()
            };
            assert_eq!(t, want(Label::Target), "n {n}");
            assert_eq!(o, want(Label::Obstacle), "n {n}");
        }
    }

    #[test]
    fn memory_is_bounded_and_uniform() {
        let cfg = CloudConfig {
            num_points: 64,
            max_target_points: 16,
            first_frame_points: 8,
            frame_points: 8,
        };
        let size = 32u32;
        let mut frame = Frame::new(size);
        let k = Intrinsics::from_fov(size, 90.0);
        let mut mem = CloudMemory::default();
        let mut rng = Rng::new(5);
        let cap = cfg.reservoir();
        // Every frame shows the whole image as target at a new depth: points of frame f
        // have z = f + 1 in the world, so memory tells which frames it kept.
        let frames = 3 * cap / 4;
        for f in 0..frames {
            frame.labels.fill(Label::Target as u8);
            frame.depth_m.fill(1.0 + f as f32);
            mem.add_frame(&cfg, &frame, &k, &Isometry3::identity(), &mut rng);
            assert!(mem.target_world.len() <= cap);
        }
        assert_eq!(mem.target_world.len(), cap);
        let seen = mem.target_seen();
        assert_eq!(seen, 4 + (frames - 1) * 4);
        // Uniform over frames: the kept share of the first and the last half are near 1/2.
        let early = mem
            .target_world
            .iter()
            .filter(|p| p[2] <= frames as f32 / 2.0)
            .count() as f64
            / cap as f64;
        assert!((early - 0.5).abs() < 0.05, "early share {early}");
    }

    #[test]
    fn observation_respects_target_cap_and_pads() {
        let cfg = CloudConfig {
            num_points: 64,
            max_target_points: 16,
            first_frame_points: 8,
            frame_points: 8,
        };
        let mut mem = CloudMemory {
            target_world: (0..40).map(|i| [i as f32, 0.0, 0.0]).collect(),
            obstacle_world: (0..10).map(|i| [0.0, i as f32, 1.0]).collect(),
            ..Default::default()
        };
        let mut out = vec![0.0; 4 * 64];
        assert!(mem.observe(&cfg, &Isometry3::identity(), &mut Rng::new(3), &mut out));
        let targets = out.chunks(4).filter(|r| r[3] == 0.0).count();
        assert_eq!(targets, 16);
        assert_eq!(out.chunks(4).filter(|r| r[3] == 1.0).count(), 48);
        // The 10 obstacle points all appear before repeats are drawn.
        let mut seen: Vec<i32> = out
            .chunks(4)
            .filter(|r| r[3] == 1.0)
            .map(|r| r[1] as i32)
            .collect();
        seen.sort();
        seen.dedup();
        assert_eq!(seen.len(), 10);
    }
}
