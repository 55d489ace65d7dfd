//! Point clouds from the wrist camera: back-projection of labelled depth, farthest-point
//! sampling per frame (`fps`), aggregation over the episode in the world frame, and the
//! fixed-size observation in the current `ee` frame. Owns no rendering and no physics.
//!
//! Memory is bounded: each class keeps at most `CloudConfig::reservoir()` points, a uniform
//! random subset of every point the episode has added (reservoir sampling, Vitter's algorithm
//! R). The observation draws its rows uniformly from what memory holds, so it is distributed
//! exactly as a uniform draw from all points seen, as it was when memory kept them all; while a
//! class has not overflowed its reservoir nothing changes at all (no random number is drawn).

use nalgebra::{Isometry3, Point3};

use crate::camera::Intrinsics;
use crate::fps::{FpsScratch, farthest_point_sample};
use crate::render::{Frame, Label};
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

/// What `CloudMemory` holds that later frames and observations read (its scratch buffers
/// aside): the points kept and the counts seen, for saving an env (`env_state`).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct CloudState {
    pub target_world: Vec<[f32; 3]>,
    pub obstacle_world: Vec<[f32; 3]>,
    pub target_seen: u64,
    pub obstacle_seen: u64,
    pub frames: u64,
}

impl CloudMemory {
    /// The memory's state (points and counts), for `restore`.
    pub fn state(&self) -> CloudState {
        CloudState {
            target_world: self.target_world.clone(),
            obstacle_world: self.obstacle_world.clone(),
            target_seen: self.target_seen as u64,
            obstacle_seen: self.obstacle_seen as u64,
            frames: self.frames as u64,
        }
    }

    /// Puts back a state `state` returned under the same `cfg`; refuses one memory could not
    /// have held (more points than seen or than the reservoir keeps, non-finite points).
    pub fn restore(&mut self, cfg: &CloudConfig, state: &CloudState) -> Result<(), String> {
        let cap = cfg.reservoir();
        for (name, points, seen) in [
            ("target", &state.target_world, state.target_seen),
            ("obstacle", &state.obstacle_world, state.obstacle_seen),
        ] {
            if points.len() as u64 != seen.min(cap as u64) {
                return Err(format!(
                    "the cloud keeps {} {name} points of {seen} seen, not min(seen, {cap})",
                    points.len()
                ));
            }
            if points.iter().flatten().any(|v| !v.is_finite()) {
                return Err(format!("a {name} point of the cloud is not finite"));
            }
        }
        if state.frames > u32::MAX as u64 {
            return Err(format!("the cloud counts {} frames", state.frames));
        }
        self.target_world.clone_from(&state.target_world);
        self.obstacle_world.clone_from(&state.obstacle_world);
        self.target_seen = state.target_seen as usize;
        self.obstacle_seen = state.obstacle_seen as usize;
        self.frames = state.frames as usize;
        self.reservoir_cap = cap;
        Ok(())
    }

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

#[cfg(test)]
mod tests {
    use super::*;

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
