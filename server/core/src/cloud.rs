//! Point clouds from the wrist camera: back-projection of labelled depth, farthest-point
//! sampling per frame, aggregation over the episode in the world frame, and the fixed-size
//! observation in the current `ee` frame. Owns no rendering and no physics.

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

/// Target and obstacle points seen so far this episode, world frame.
#[derive(Default)]
pub struct CloudMemory {
    pub target_world: Vec<[f32; 3]>,
    pub obstacle_world: Vec<[f32; 3]>,
    frames: usize,
    pixel_scratch: Vec<u32>,
    index_scratch: Vec<u32>,
    chosen: Vec<u32>,
    candidates: Vec<[f32; 3]>,
    distances: Vec<f32>,
}

impl CloudMemory {
    pub fn clear(&mut self) {
        self.target_world.clear();
        self.obstacle_world.clear();
        self.frames = 0;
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
        self.pixel_scratch.clear();
        self.pixel_scratch.extend(
            frame
                .labels
                .iter()
                .zip(&frame.depth_m)
                .enumerate()
                .filter(|(_, (l, d))| **l == label as u8 && **d > 0.0)
                .map(|(i, _)| i as u32),
        );
        if self.pixel_scratch.is_empty() || budget == 0 {
            return 0;
        }
        // FPS is quadratic: first thin to a few times the budget at random.
        let cap = 4 * budget;
        let pixels: &[u32] = if self.pixel_scratch.len() > cap {
            rng.choose_distinct(
                self.pixel_scratch.len(),
                cap,
                &mut self.index_scratch,
                &mut self.chosen,
            );
            for c in &mut self.chosen {
                *c = self.pixel_scratch[*c as usize];
            }
            &self.chosen
        } else {
            &self.pixel_scratch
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
        let out = if target {
            &mut self.target_world
        } else {
            &mut self.obstacle_world
        };
        farthest_point_sample(&self.candidates, keep, start, &mut self.distances, |p| {
            out.push(p)
        });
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

/// Greedy farthest-point sampling of `k` points from `points`, starting at `start`.
pub fn farthest_point_sample(
    points: &[[f32; 3]],
    k: usize,
    start: usize,
    distances: &mut Vec<f32>,
    mut emit: impl FnMut([f32; 3]),
) {
    if points.is_empty() || k == 0 {
        return;
    }
    distances.clear();
    distances.resize(points.len(), f32::INFINITY);
    let mut current = start.min(points.len() - 1);
    for _ in 0..k.min(points.len()) {
        let c = points[current];
        emit(c);
        let mut best = (0usize, -1.0f32);
        for (i, p) in points.iter().enumerate() {
            let d = (p[0] - c[0]).powi(2) + (p[1] - c[1]).powi(2) + (p[2] - c[2]).powi(2);
            let di = &mut distances[i];
            if d < *di {
                *di = d;
            }
            if *di > best.1 {
                best = (i, *di);
            }
        }
        current = best.0;
    }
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
        farthest_point_sample(&pts, 2, 0, &mut Vec::new(), |p| got.push(p));
        assert_eq!(got, vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]);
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
