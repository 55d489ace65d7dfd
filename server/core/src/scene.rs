//! Sampling of scenes: which objects, where on the table, and where the arm starts.
//! Pure geometry from a seed; compiling and checking the scene in MuJoCo is `env`'s job.
//!
//! Layout follows the method's environment: the target in front of the robot
//! (x 0.50-0.55 m, y +-0.125 m, uniform yaw), obstacles on a jittered 3 x 3 grid around it,
//! footprints kept apart, exactly as many as drawn (a layout that cannot hold them all is
//! rejected and drawn again). The start pose lies on a hemisphere 0.6-0.8 m around the target,
//! clipped to a workspace box, with the hand looking at the target.

use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};

use crate::config::EnvConfig;
use crate::mjcf::{PlacedObject, TABLE_TOP_Z_M};
use crate::objects::ObjectModel;
use crate::rng::Rng;

/// Gap kept between footprints at placement.
const FOOTPRINT_GAP_M: f64 = 0.01;
const GRID_SPACING_M: f64 = 0.13;
const GRID_JITTER_M: f64 = 0.025;
/// Further passes over the grid cells still empty (a new model, jitter and yaw each time)
/// before a layout that cannot hold its obstacle count is given up.
const REFILL_PASSES: usize = 8;
/// Where obstacles may stand.
const OBSTACLE_X_M: (f64, f64) = (0.27, 0.68);
const OBSTACLE_Y_M: (f64, f64) = (-0.28, 0.28);
/// Box the start position of the hand is clipped to.
const WORKSPACE_MIN_M: [f64; 3] = [0.15, -0.4, 0.25];
const WORKSPACE_MAX_M: [f64; 3] = [0.65, 0.4, 0.65];

/// A sampled table layout: object 0 is the target, then exactly the drawn number of
/// obstacles; none when they do not all fit (the caller draws a new layout from the same rng).
pub fn sample_layout(
    cfg: &EnvConfig,
    catalogue: &[ObjectModel],
    rng: &mut Rng,
) -> Option<Vec<PlacedObject>> {
    let n_obstacles = cfg.min_obstacles + rng.below(cfg.max_obstacles - cfg.min_obstacles + 1);
    let target_model = catalogue[rng.below(catalogue.len())].clone();
    let target_xy = [rng.uniform(0.50, 0.55), rng.uniform(-0.125, 0.125)];
    let mut placed = vec![place(
        target_model,
        target_xy,
        rng.uniform(0.0, std::f64::consts::TAU),
    )];
    // Eight grid cells around the target, in random order.
    let mut cells: Vec<(i32, i32)> = (-1..=1)
        .flat_map(|i| (-1..=1).map(move |j| (i, j)))
        .filter(|c| *c != (0, 0))
        .collect();
    for i in (1..cells.len()).rev() {
        let j = rng.below(i + 1);
        cells.swap(i, j);
    }
    // One pass over the cells in that order, then, while obstacles are missing, passes over the
    // cells left empty. The first pass alone draws what it always drew, so layouts that fit at
    // once are the same as before.
    let mut empty = cells;
    for _ in 0..=REFILL_PASSES {
        let mut still_empty = Vec::new();
        for &(i, j) in &empty {
            if placed.len() > n_obstacles {
                break;
            }
            match try_cell(catalogue, target_xy, (i, j), &placed, rng) {
                Some(o) => placed.push(o),
                None => still_empty.push((i, j)),
            }
        }
        if placed.len() > n_obstacles {
            return Some(placed);
        }
        empty = still_empty;
    }
    None
}

/// An obstacle of a random model, jitter and yaw in grid cell `(i, j)` around the target, if it
/// lies in the obstacle area and clear of the footprints already placed.
fn try_cell(
    catalogue: &[ObjectModel],
    target_xy: [f64; 2],
    (i, j): (i32, i32),
    placed: &[PlacedObject],
    rng: &mut Rng,
) -> Option<PlacedObject> {
    let model = catalogue[rng.below(catalogue.len())].clone();
    let x = target_xy[0] + i as f64 * GRID_SPACING_M + rng.uniform(-GRID_JITTER_M, GRID_JITTER_M);
    let y = target_xy[1] + j as f64 * GRID_SPACING_M + rng.uniform(-GRID_JITTER_M, GRID_JITTER_M);
    let yaw = rng.uniform(0.0, std::f64::consts::TAU);
    if !(OBSTACLE_X_M.0..=OBSTACLE_X_M.1).contains(&x)
        || !(OBSTACLE_Y_M.0..=OBSTACLE_Y_M.1).contains(&y)
    {
        return None;
    }
    let r = model.footprint_radius_m();
    let clear = placed.iter().all(|o| {
        let d = ((o.pos_m[0] - x).powi(2) + (o.pos_m[1] - y).powi(2)).sqrt();
        d > r + o.model.footprint_radius_m() + FOOTPRINT_GAP_M
    });
    clear.then(|| place(model, [x, y], yaw))
}

fn place(model: ObjectModel, xy: [f64; 2], yaw: f64) -> PlacedObject {
    let q = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw);
    // 1 mm above the table so nothing touches at placement; settling lowers it.
    let z = TABLE_TOP_Z_M + model.rest_height_m() + 0.001;
    PlacedObject {
        model,
        pos_m: [xy[0], xy[1], z],
        quat: [q.w, q.i, q.j, q.k],
    }
}

/// A start pose of the hand: on a hemisphere around `target_m`, clipped to the workspace,
/// the hand's z axis (toward the fingers) pointing at the target.
pub fn sample_start_pose(target_m: &Vector3<f64>, rng: &mut Rng) -> Isometry3<f64> {
    let radius = rng.uniform(0.6, 0.8);
    // Facing the robot side of the target: azimuth around -x, elevation well above the table.
    let azimuth = std::f64::consts::PI + rng.uniform(-1.0, 1.0);
    let elevation = rng.uniform(0.6, 1.35);
    let dir = Vector3::new(
        elevation.cos() * azimuth.cos(),
        elevation.cos() * azimuth.sin(),
        elevation.sin(),
    );
    let mut p = target_m + dir * radius;
    for k in 0..3 {
        p[k] = p[k].clamp(WORKSPACE_MIN_M[k], WORKSPACE_MAX_M[k]);
    }
    let roll = rng.uniform(-0.3, 0.3);
    look_at(&p, target_m, roll)
}

/// Hand pose at `eye_m` with its z axis toward `at_m`, fingers (y) level, rolled by `roll`.
pub fn look_at(eye_m: &Vector3<f64>, at_m: &Vector3<f64>, roll: f64) -> Isometry3<f64> {
    let z = (at_m - eye_m).normalize();
    let mut y = Vector3::z().cross(&z);
    if y.norm() < 1e-6 {
        y = Vector3::y();
    }
    let y = y.normalize();
    let x = y.cross(&z);
    let rot = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z]));
    let rolled = UnitQuaternion::from_rotation_matrix(&rot)
        * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), roll);
    Isometry3::from_parts(Translation3::from(*eye_m), rolled)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::objects::{Split, catalogue};

    #[test]
    fn layouts_are_seeded_and_apart() {
        let cat = catalogue(
            crate::objects::ObjectSet::Procedural,
            Split::Train,
            std::path::Path::new("/"),
        )
        .unwrap();
        let cfg = EnvConfig {
            min_obstacles: 7,
            max_obstacles: 7,
            ..Default::default()
        };
        let mut fitted = 0;
        for seed in 0..50 {
            let a = sample_layout(&cfg, &cat, &mut Rng::new(seed));
            let b = sample_layout(&cfg, &cat, &mut Rng::new(seed));
            assert_eq!(a.is_some(), b.is_some());
            let (Some(a), Some(b)) = (a, b) else {
                continue;
            };
            fitted += 1;
            assert_eq!(
                a.len(),
                8,
                "seed {seed}: the target and exactly 7 obstacles"
            );
            assert_eq!(a.len(), b.len());
            assert!(
                a.iter()
                    .zip(&b)
                    .all(|(x, y)| x.pos_m == y.pos_m && x.model.name == y.model.name)
            );
            for (i, o) in a.iter().enumerate() {
                for p in &a[i + 1..] {
                    let d = ((o.pos_m[0] - p.pos_m[0]).powi(2) + (o.pos_m[1] - p.pos_m[1]).powi(2))
                        .sqrt();
                    assert!(d > o.model.footprint_radius_m() + p.model.footprint_radius_m());
                }
            }
        }
        // A layout that does not fit is drawn again by the env; most fit at the first draw.
        assert!(fitted >= 40, "only {fitted} of 50 layouts held 7 obstacles");
    }

    #[test]
    fn start_pose_looks_at_the_target() {
        let target = Vector3::new(0.52, 0.05, 0.03);
        for seed in 0..20 {
            let pose = sample_start_pose(&target, &mut Rng::new(seed));
            let z = pose.rotation * Vector3::z();
            let to_target = (target - pose.translation.vector).normalize();
            assert!(z.dot(&to_target) > 0.999);
            assert!(pose.translation.vector.z >= WORKSPACE_MIN_M[2]);
        }
    }
}
