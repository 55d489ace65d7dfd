//! PointNet++ grouping of an observation's cloud, computed beside it: per set-abstraction
//! level, farthest-point centres and each centre's ball of neighbours, as indices. The same
//! indices as the Python client's `hcg.models.pointnet2.sample_groups` on the same f32
//! coordinates, bit for bit: FPS starts at point 0 and takes the lowest index on ties (`fps`);
//! a ball holds the lowest indices within the radius (squared distances summed x, y, z in f32,
//! compared with `radius_m^2` rounded to f32, as torch compares an f32 tensor with a Python
//! float), padded with its first; an empty ball falls back to the centre's nearest point (lowest
//! index on ties); each level runs on the previous level's centres. Owns no cloud and no env.

use serde::{Deserialize, Serialize};

use crate::error::CoreError;
use crate::fps::{FpsScratch, farthest_point_sample};

/// Most levels a spec may have.
pub const MAX_LEVELS: usize = 4;
/// Most neighbours per ball.
pub const MAX_NSAMPLE: usize = 128;
/// Most indices per env (every level's S + S x K): 512 KiB of u16 per observation. The paper's
/// encoder (512/256/128 centres, 64 neighbours) needs 58240.
pub const MAX_INDICES: usize = 1 << 18;
/// Most point-to-centre distances per env and level summed over levels (centres x the
/// level's input points, what FPS and the ball query each cost): about 2 x 16.8M f32
/// operations' worth, tens of ms per env at worst. The paper's encoder needs 2.26M.
pub const MAX_PAIRS: usize = 1 << 24;

/// One set-abstraction level: `npoint` centres, up to `nsample` neighbours within `radius_m`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GroupLevel {
    pub npoint: usize,
    pub radius_m: f64,
    pub nsample: usize,
}

/// The levels of one encoder, the first on the observation's `num_points` points.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GroupingSpec {
    pub levels: Vec<GroupLevel>,
}

impl GroupingSpec {
    /// Checks the levels against clouds of `num_points` points: 1..=`MAX_LEVELS` levels,
    /// `npoint` in 1..=num_points and non-increasing, `nsample` in 1..=`MAX_NSAMPLE`, a finite
    /// positive radius, at most `MAX_INDICES` indices and `MAX_PAIRS` distances per env.
    pub fn validate(&self, num_points: usize) -> Result<(), CoreError> {
        let bad = |field: &'static str, value: String, reason: String| {
            Err(CoreError::Config {
                field,
                value,
                reason,
            })
        };
        let n = self.levels.len();
        if !(1..=MAX_LEVELS).contains(&n) {
            return bad(
                "grouping.levels",
                format!("{n} levels"),
                format!("must hold 1..={MAX_LEVELS} levels"),
            );
        }
        let mut input = num_points;
        for (l, level) in self.levels.iter().enumerate() {
            if !(1..=input).contains(&level.npoint) {
                let of = if l == 0 {
                    format!("num_points ({num_points})")
                } else {
                    format!("level {}'s npoint ({input})", l - 1)
                };
                return bad(
                    "grouping.levels.npoint",
                    level.npoint.to_string(),
                    format!("level {l}: must be in 1..={input}, at most {of}"),
                );
            }
            if !(1..=MAX_NSAMPLE).contains(&level.nsample) {
                return bad(
                    "grouping.levels.nsample",
                    level.nsample.to_string(),
                    format!("level {l}: must be in 1..={MAX_NSAMPLE}"),
                );
            }
            if !(level.radius_m.is_finite() && level.radius_m > 0.0) {
                return bad(
                    "grouping.levels.radius_m",
                    level.radius_m.to_string(),
                    format!("level {l}: must be a finite number > 0"),
                );
            }
            input = level.npoint;
        }
        let indices = self.indices_per_env();
        if indices > MAX_INDICES {
            return bad(
                "grouping.levels",
                format!("{indices} indices per env"),
                format!("the levels' npoint x (1 + nsample) must sum to at most {MAX_INDICES}"),
            );
        }
        let pairs = self.pairs_per_env(num_points);
        if pairs > MAX_PAIRS {
            return bad(
                "grouping.levels",
                format!("{pairs} centre-point pairs per env"),
                format!(
                    "each level's npoint x its input points must sum to at most {MAX_PAIRS} \
                     (num_points = {num_points})"
                ),
            );
        }
        Ok(())
    }

    /// Indices per env: for each level its `npoint` centres, then `npoint` x `nsample` ball
    /// indices (the Python client's `pack_groups` layout).
    pub fn indices_per_env(&self) -> usize {
        self.levels.iter().map(|l| l.npoint * (1 + l.nsample)).sum()
    }

    /// Centre-to-point distances of one env's grouping, level by level.
    fn pairs_per_env(&self, num_points: usize) -> usize {
        let mut input = num_points;
        let mut pairs = 0usize;
        for l in &self.levels {
            pairs = pairs.saturating_add(l.npoint.saturating_mul(input));
            input = l.npoint;
        }
        pairs
    }
}

/// Reused buffers of `group_cloud`: the level's input points (as rows and by coordinate), the
/// next level's, the centres picked, and the FPS buffers.
#[derive(Default)]
pub struct GroupScratch {
    points: Vec<[f32; 3]>,
    next: Vec<[f32; 3]>,
    xs: Vec<f32>,
    ys: Vec<f32>,
    zs: Vec<f32>,
    centres: Vec<usize>,
    fps: FpsScratch,
}

/// Groups one observation's cloud `cloud` (P x 4 f32 rows: x, y, z, mask) by `spec` into
/// `out` (`spec.indices_per_env()` indices, the `pack_groups` layout: per level its centres,
/// then its balls row by row). `spec` must be valid for P points (`GroupingSpec::validate`).
/// Allocates nothing once `scratch` has grown to the cloud's size.
pub fn group_cloud(
    spec: &GroupingSpec,
    cloud: &[f32],
    scratch: &mut GroupScratch,
    out: &mut [u16],
) {
    scratch.points.clear();
    scratch
        .points
        .extend(cloud.chunks_exact(4).map(|p| [p[0], p[1], p[2]]));
    group_levels(spec, scratch, out);
}

/// `group_cloud` on points given as (x, y, z).
pub fn group_points(
    spec: &GroupingSpec,
    points: &[[f32; 3]],
    scratch: &mut GroupScratch,
    out: &mut [u16],
) {
    scratch.points.clear();
    scratch.points.extend_from_slice(points);
    group_levels(spec, scratch, out);
}

/// Groups `scratch.points`, level by level.
fn group_levels(spec: &GroupingSpec, scratch: &mut GroupScratch, out: &mut [u16]) {
    assert_eq!(out.len(), spec.indices_per_env(), "groups buffer size");
    assert!(
        scratch.points.len() <= 1 << 16,
        "u16 indices hold at most 65536 points"
    );
    let mut at = 0;
    for level in &spec.levels {
        let s = level.npoint.min(scratch.points.len());
        let k = level.nsample;
        let GroupScratch {
            points,
            next,
            xs,
            ys,
            zs,
            centres,
            fps,
        } = scratch;
        centres.clear();
        farthest_point_sample(points, s, 0, fps, |i| centres.push(i));
        for (o, &c) in out[at..at + s].iter_mut().zip(centres.iter()) {
            *o = c as u16;
        }
        at += s;
        set_coordinates(points, xs, ys, zs);
        for &c in centres.iter() {
            ball_query_one(xs, ys, zs, points[c], level.radius_m, &mut out[at..at + k]);
            at += k;
        }
        next.clear();
        next.extend(centres.iter().map(|&c| points[c]));
        std::mem::swap(points, next);
    }
}

fn set_coordinates(points: &[[f32; 3]], xs: &mut Vec<f32>, ys: &mut Vec<f32>, zs: &mut Vec<f32>) {
    xs.clear();
    ys.clear();
    zs.clear();
    xs.extend(points.iter().map(|p| p[0]));
    ys.extend(points.iter().map(|p| p[1]));
    zs.extend(points.iter().map(|p| p[2]));
}

/// Ball query of `centres` in `points`: for each centre, `nsample` indices into `points`, the
/// lowest within `radius_m` first, padded with the first; an empty ball falls back to the
/// centre's nearest point (lowest index on ties). Rows of `out`, one per centre.
pub fn ball_query(
    radius_m: f64,
    nsample: usize,
    points: &[[f32; 3]],
    centres: &[[f32; 3]],
    out: &mut [u16],
) {
    assert_eq!(out.len(), centres.len() * nsample, "ball buffer size");
    let xs: Vec<f32> = points.iter().map(|p| p[0]).collect();
    let ys: Vec<f32> = points.iter().map(|p| p[1]).collect();
    let zs: Vec<f32> = points.iter().map(|p| p[2]).collect();
    for (c, ball) in centres.iter().zip(out.chunks_exact_mut(nsample.max(1))) {
        ball_query_one(&xs, &ys, &zs, *c, radius_m, ball);
    }
}

/// Points tested at a time: their distances are computed together (vectorised), then the
/// ones inside are taken in index order.
const BLOCK: usize = 16;

/// One centre's ball into `ball` (its length is nsample).
fn ball_query_one(
    xs: &[f32],
    ys: &[f32],
    zs: &[f32],
    c: [f32; 3],
    radius_m: f64,
    ball: &mut [u16],
) {
    let n = xs.len();
    let (xs, ys, zs) = (&xs[..n], &ys[..n], &zs[..n]);
    // torch compares an f32 tensor with a Python float after rounding the float to f32.
    let r2 = (radius_m * radius_m) as f32;
    let k = ball.len();
    let mut found = 0;
    let d2 = |i: usize| {
        let (dx, dy, dz) = (c[0] - xs[i], c[1] - ys[i], c[2] - zs[i]);
        dx * dx + dy * dy + dz * dz
    };
    let mut start = 0;
    'scan: while start < n {
        let end = (start + BLOCK).min(n);
        let mut inside = 0u32;
        if end - start == BLOCK {
            let (bx, by, bz) = (
                &xs[start..start + BLOCK],
                &ys[start..start + BLOCK],
                &zs[start..start + BLOCK],
            );
            for l in 0..BLOCK {
                let (dx, dy, dz) = (c[0] - bx[l], c[1] - by[l], c[2] - bz[l]);
                let d = dx * dx + dy * dy + dz * dz;
                inside |= u32::from(d <= r2) << l;
            }
        } else {
            for i in start..end {
                inside |= u32::from(d2(i) <= r2) << (i - start);
            }
        }
        while inside != 0 {
            let l = inside.trailing_zeros() as usize;
            inside &= inside - 1;
            ball[found] = (start + l) as u16;
            found += 1;
            if found == k {
                break 'scan;
            }
        }
        start = end;
    }
    let first = if found > 0 {
        ball[0]
    } else {
        // Nearest point, lowest index on ties (torch's argmin).
        let mut best = (0usize, f32::INFINITY);
        for i in 0..n {
            let d = d2(i);
            if d < best.1 {
                best = (i, d);
            }
        }
        best.0 as u16
    };
    ball[found..].fill(first);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    fn level(npoint: usize, radius_m: f64, nsample: usize) -> GroupLevel {
        GroupLevel {
            npoint,
            radius_m,
            nsample,
        }
    }

    fn spec(levels: &[(usize, f64, usize)]) -> GroupingSpec {
        GroupingSpec {
            levels: levels.iter().map(|&(s, r, k)| level(s, r, k)).collect(),
        }
    }

    fn groups(spec: &GroupingSpec, points: &[[f32; 3]]) -> Vec<u16> {
        let mut out = vec![0; spec.indices_per_env()];
        group_points(spec, points, &mut GroupScratch::default(), &mut out);
        out
    }

    /// The straightforward grouping, torch's semantics written out: FPS by full argmax
    /// scans, the ball by sorting the in-radius indices.
    fn reference(spec: &GroupingSpec, points: &[[f32; 3]]) -> Vec<u16> {
        let d2 = |a: [f32; 3], b: [f32; 3]| {
            let (dx, dy, dz) = (a[0] - b[0], a[1] - b[1], a[2] - b[2]);
            dx * dx + dy * dy + dz * dz
        };
        let mut out = Vec::new();
        let mut pts = points.to_vec();
        for l in &spec.levels {
            let mut nearest = vec![f32::INFINITY; pts.len()];
            let mut centres = Vec::new();
            let mut far = 0;
            for _ in 0..l.npoint {
                centres.push(far);
                for (i, p) in pts.iter().enumerate() {
                    nearest[i] = nearest[i].min(d2(*p, pts[far]));
                }
                far = 0;
                for i in 0..pts.len() {
                    if nearest[i] > nearest[far] {
                        far = i;
                    }
                }
            }
            out.extend(centres.iter().map(|&c| c as u16));
            let r2 = (l.radius_m * l.radius_m) as f32;
            for &c in &centres {
                let mut inside: Vec<usize> = (0..pts.len())
                    .filter(|&i| d2(pts[c], pts[i]) <= r2)
                    .collect();
                inside.truncate(l.nsample);
                let first = inside[0];
                inside.resize(l.nsample, first);
                out.extend(inside.iter().map(|&i| i as u16));
            }
            pts = centres.iter().map(|&c| pts[c]).collect();
        }
        out
    }

    #[test]
    fn a_line_of_points_groups_as_written_out() {
        // Five points on x at 0, 1, 2, 3, 4 cm; FPS from 0 picks 4 (farthest), then 2.
        let pts: Vec<[f32; 3]> = (0..5).map(|i| [i as f32 * 0.01, 0.0, 0.0]).collect();
        let s = spec(&[(3, 0.015, 4), (2, 0.03, 3)]);
        let got = groups(&s, &pts);
        #[rustfmt::skip]
        let want: Vec<u16> = vec![
            0, 4, 2,                             // level 0 centres
            0, 1, 0, 0,  3, 4, 3, 3,  1, 2, 3, 1, // their balls, short ones padded with the first
            0, 1,                                // level 1 centres (into level 0's centres)
            0, 2, 0,  1, 2, 1,                   // within 3 cm of x = 0 and of x = 4 cm
        ];
        assert_eq!(got, want);
        assert_eq!(got, reference(&s, &pts));
    }

    #[test]
    fn ties_take_the_lowest_index() {
        // A square of side 1/8 (exact in binary): from corner 0, corners 1 and 3 are at the
        // same distance, 2 is farthest; then 1 and 3 tie again (1 wins). Duplicated points tie
        // at distance 0.
        let pts = [
            [0.0, 0.0, 0.0],
            [0.125, 0.0, 0.0],
            [0.125, 0.125, 0.0],
            [0.0, 0.125, 0.0],
            [0.0, 0.0, 0.0],
        ];
        let s = spec(&[(5, 0.125, 5)]);
        let got = groups(&s, &pts);
        // Centres 0, 2, 1, 3, then every distance is 0: argmax's first index, 0 again.
        assert_eq!(&got[..5], &[0, 2, 1, 3, 0]);
        // A side's neighbours are exactly at the radius (d2 = 1/64 both sides): inside.
        assert_eq!(&got[5..10], &[0, 1, 3, 4, 0]);
        assert_eq!(got, reference(&s, &pts));
    }

    #[test]
    fn empty_balls_fall_back_to_the_nearest_point() {
        let pts = [
            [0.0, 0.0, 0.0],
            [0.5, 0.0, 0.0],
            [0.3, 0.0, 0.0],
            [0.3, 0.0, 0.0],
        ];
        let centres = [[0.31, 0.0, 0.0], [10.0, 0.0, 0.0], [0.0, 0.0, 0.0]];
        let mut out = vec![9; 3 * 3];
        ball_query(0.005, 3, &pts, &centres, &mut out);
        // Nearest to 0.31 is 2 (tied with its duplicate 3); far away: 1 (x = 0.5); the centre
        // on point 0 holds it.
        assert_eq!(out, vec![2, 2, 2, 1, 1, 1, 0, 0, 0]);
    }

    #[test]
    fn npoint_equal_to_the_cloud_takes_every_point_once() {
        let mut rng = Rng::new(3);
        let pts: Vec<[f32; 3]> = (0..37)
            .map(|_| std::array::from_fn(|_| rng.uniform(-0.2, 0.2) as f32))
            .collect();
        let s = spec(&[(37, 0.05, 8), (37, 0.1, 2)]);
        let got = groups(&s, &pts);
        let mut centres = got[..37].to_vec();
        centres.sort_unstable();
        assert_eq!(centres, (0..37).collect::<Vec<u16>>());
        assert_eq!(got, reference(&s, &pts));
    }

    #[test]
    fn random_clouds_match_the_reference() {
        let mut rng = Rng::new(17);
        let mut scratch = GroupScratch::default();
        for n in [1usize, 15, 16, 17, 100, 512, 1500] {
            for coarse in [false, true] {
                // Coarse coordinates (a 1 cm grid) make ties and exact-radius points common.
                let pts: Vec<[f32; 3]> = (0..n)
                    .map(|_| {
                        std::array::from_fn(|_| {
                            if coarse {
                                rng.below(12) as f32 * 0.01
                            } else {
                                rng.uniform(-0.15, 0.15) as f32
                            }
                        })
                    })
                    .collect();
                let s1 = (n / 4).max(1);
                let s = spec(&[(s1, 0.03, 16), ((s1 / 3).max(1), 0.08, 5)]);
                s.validate(n).unwrap();
                let mut out = vec![0; s.indices_per_env()];
                group_points(&s, &pts, &mut scratch, &mut out);
                assert_eq!(out, reference(&s, &pts), "n {n} coarse {coarse}");
            }
        }
    }

    #[test]
    fn a_cloud_with_its_mask_groups_as_its_points() {
        let pts = [[0.0, 0.0, 0.0], [0.02, 0.0, 0.0], [0.0, 0.5, 0.0]];
        let cloud: Vec<f32> = pts.iter().flat_map(|p| [p[0], p[1], p[2], 1.0]).collect();
        let s = spec(&[(2, 0.05, 2)]);
        let mut out = vec![0; s.indices_per_env()];
        group_cloud(&s, &cloud, &mut GroupScratch::default(), &mut out);
        assert_eq!(out, groups(&s, &pts));
        assert_eq!(out, vec![0, 2, 0, 1, 2, 2]);
    }

    #[test]
    fn bad_specs_name_the_field() {
        let err = |s: GroupingSpec, n: usize| s.validate(n).unwrap_err().to_string();
        assert!(err(spec(&[]), 512).contains("grouping.levels"));
        assert!(err(spec(&[(1, 0.1, 1); 5]), 512).contains("grouping.levels"));
        let e = err(spec(&[(64, 0.1, 16), (128, 0.2, 16)]), 512);
        assert!(
            e.contains("grouping.levels.npoint") && e.contains("level 1"),
            "{e}"
        );
        assert!(err(spec(&[(513, 0.1, 16)]), 512).contains("npoint"));
        assert!(err(spec(&[(0, 0.1, 16)]), 512).contains("npoint"));
        assert!(err(spec(&[(64, 0.1, 129)]), 512).contains("nsample"));
        assert!(err(spec(&[(64, 0.1, 0)]), 512).contains("nsample"));
        for r in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            assert!(err(spec(&[(64, r, 16)]), 512).contains("radius_m"), "{r}");
        }
        // 4 levels of 4096 centres x 128 neighbours: past the index budget.
        let e = err(spec(&[(4096, 0.1, 128); 4]), 4096);
        assert!(e.contains("indices"), "{e}");
        // 8192 centres on 65536 points with one neighbour: few indices, too many distances.
        let e = err(spec(&[(8192, 0.1, 1)]), 65536);
        assert!(e.contains("pairs"), "{e}");
        // The paper's encoder and cpu_small's fit.
        spec(&[(512, 0.1, 64), (256, 0.2, 64), (128, 0.4, 64)])
            .validate(4096)
            .unwrap();
        spec(&[(64, 0.1, 16), (16, 0.25, 16)])
            .validate(512)
            .unwrap();
    }
}
