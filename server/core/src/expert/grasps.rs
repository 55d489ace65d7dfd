//! Antipodal parallel-jaw grasps for the Panda gripper, sampled on an object's collision shape
//! with parry ray casts, scored, filtered for gripper-object overlap, and cached per object so
//! a scene pays for them once.
//!
//! A grasp is a hand pose in the object's frame: the fingers close along the hand's y axis, the
//! hand approaches along its z axis, and `TCP_IN_HAND_M` (between the pads) sits at the grasp
//! centre.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use parry3d_f64::math::Pose;
use parry3d_f64::query::Ray;
use parry3d_f64::shape::SharedShape;

use super::geometry::{ObjectShape, from_vec, gripper_hits, to_pose, vec};
use crate::error::CoreError;
use crate::hand::TCP_IN_HAND_M;
use crate::objects::ObjectModel;
use crate::rng::{Rng, mix_seed};

/// One grasp of an object.
#[derive(Clone, Copy, Debug)]
pub struct Grasp {
    /// Object frame from hand frame.
    pub object_from_hand: Isometry3<f64>,
    /// Distance between the two contacts.
    pub width_m: f64,
    /// Antipodal quality in (0, 1]: the worst cosine between a contact normal and the closing
    /// axis.
    pub quality: f64,
}

#[derive(Clone, Debug)]
pub struct GraspParams {
    /// Rays cast at the object.
    pub rays: usize,
    /// Approach directions tried around each closing axis.
    pub approaches: usize,
    /// Largest angle between a contact normal and the closing axis (friction cone), radians.
    pub max_normal_angle_rad: f64,
    /// Widest object span the open fingers take (they open to 0.08 m).
    pub max_width_m: f64,
    /// Most grasps kept per object (the best by quality).
    pub max_grasps: usize,
}

impl Default for GraspParams {
    fn default() -> Self {
        Self {
            rays: 400,
            approaches: 8,
            max_normal_angle_rad: 0.35,
            max_width_m: 0.074,
            max_grasps: 1000,
        }
    }
}

/// Samples the grasps of one object; the same object always gets the same grasps.
pub fn sample_grasps(model: &ObjectModel, params: &GraspParams) -> Result<Vec<Grasp>, CoreError> {
    let shape = ObjectShape::new(model)?;
    let pose = to_pose(&shape.body_from_shape);
    let seed = model
        .name
        .bytes()
        .fold(0u64, |h, b| mix_seed(&[h, b as u64]));
    let mut rng = Rng::new(seed);
    let (lo, hi) = model.bounds_m;
    let centre = Vector3::from_fn(|k, _| 0.5 * (lo[k] + hi[k]));
    let reach = 2.0 * Vector3::from_fn(|k, _| hi[k] - lo[k]).norm() + 0.05;
    let cos_max = params.max_normal_angle_rad.cos();
    let placed = super::geometry::PlacedShape {
        name: model.name.clone(),
        is_target: true,
        shape: shape.shape.clone(),
        pose,
        world_from_object: Isometry3::identity(),
    };
    let mut grasps = Vec::new();
    for _ in 0..params.rays {
        // A ray from outside toward the object's centre, slightly off-centre.
        let dir = random_unit(&mut rng);
        let aim = centre + random_unit(&mut rng) * 0.3 * reach * 0.1;
        let ray = Ray::new(vec(&(aim - dir * reach)), vec(&dir));
        let Some(first) = shape
            .shape
            .cast_ray_and_get_normal(&pose, &ray, 2.0 * reach, true)
        else {
            continue;
        };
        let p1 = aim - dir * reach + dir * first.time_of_impact;
        let n1 = from_vec(first.normal);
        // The opposite contact: come back along the normal from beyond the object.
        let back = Ray::new(vec(&(p1 - n1 * reach)), vec(&n1));
        let Some(second) = shape
            .shape
            .cast_ray_and_get_normal(&pose, &back, 2.0 * reach, true)
        else {
            continue;
        };
        let p2 = p1 - n1 * reach + n1 * second.time_of_impact;
        let n2 = from_vec(second.normal);
        let span = p1 - p2;
        let width = span.norm();
        if !(0.005..=params.max_width_m).contains(&width) {
            continue;
        }
        let axis = span / width;
        let quality = n1.dot(&axis).min(-n2.dot(&axis));
        if quality < cos_max {
            continue;
        }
        let centre_point = 0.5 * (p1 + p2);
        let mut pairs = vec![(centre_point, axis, width, quality)];
        // The same pair with a level closing axis, if it still holds: a tilted axis tilts the
        // wide fingers, and the lower one reaches the table first.
        if axis.z.abs() > 1e-3 && axis.z.abs() < 0.5 {
            let level = Vector3::new(axis.x, axis.y, 0.0).normalize();
            if let Some((w, q)) = antipodal_along(&shape.shape, &pose, &centre_point, &level, reach)
                && w <= params.max_width_m
                && q >= cos_max
            {
                pairs.push((centre_point, level, w, q));
            }
        }
        for (centre_point, axis, width, quality) in pairs {
            let perp = axis
                .cross(&if axis.z.abs() < 0.9 {
                    Vector3::z()
                } else {
                    Vector3::x()
                })
                .normalize();
            // Random approaches around the closing axis, plus the most nearly top-down one.
            let down = Vector3::new(0.0, 0.0, -1.0);
            let straight_down = (down - axis * axis.dot(&down)).try_normalize(1e-6);
            for k in 0..=params.approaches {
                let approach = if k == params.approaches {
                    match straight_down {
                        Some(v) => v,
                        None => continue,
                    }
                } else {
                    let angle =
                        std::f64::consts::TAU * (k as f64 + rng.unit()) / params.approaches as f64;
                    UnitQuaternion::from_axis_angle(&nalgebra::Unit::new_normalize(axis), angle)
                        * perp
                };
                // Resting objects cannot be grasped from below the table.
                if approach.z > 0.3 {
                    continue;
                }
                let x = axis.cross(&approach);
                let rot =
                    Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, axis, approach]));
                let rotation = UnitQuaternion::from_rotation_matrix(&rot);
                let tcp = Vector3::from(TCP_IN_HAND_M);
                let origin = centre_point - rotation * tcp;
                let object_from_hand = Isometry3::from_parts(Translation3::from(origin), rotation);
                if gripper_hits(&object_from_hand, &placed, 0.002) {
                    continue;
                }
                grasps.push(Grasp {
                    object_from_hand,
                    width_m: width,
                    quality,
                });
            }
        }
    }
    // Keep a spread of approach directions: many grasps tie on quality (flat faces), and
    // truncating by it alone can drop every top-down grasp of a low object.
    for i in (1..grasps.len()).rev() {
        grasps.swap(i, rng.below(i + 1));
    }
    grasps.truncate(params.max_grasps);
    grasps.sort_by(|a, b| b.quality.total_cmp(&a.quality));
    Ok(grasps)
}

/// The two contacts of fingers closing along `axis` through `centre`: (their distance, the
/// worst cosine between a contact normal and the axis), or None if a ray misses.
pub fn antipodal_along(
    shape: &SharedShape,
    pose: &Pose,
    centre: &Vector3<f64>,
    axis: &Vector3<f64>,
    reach: f64,
) -> Option<(f64, f64)> {
    let hit = |from: Vector3<f64>, dir: Vector3<f64>| {
        shape
            .cast_ray_and_get_normal(pose, &Ray::new(vec(&from), vec(&dir)), 2.0 * reach, true)
            .map(|h| (from + dir * h.time_of_impact, from_vec(h.normal)))
    };
    let (p1, n1) = hit(centre + axis * reach, -axis)?;
    let (p2, n2) = hit(centre - axis * reach, *axis)?;
    Some(((p1 - p2).norm(), n1.dot(axis).min(-n2.dot(axis))))
}

fn random_unit(rng: &mut Rng) -> Vector3<f64> {
    loop {
        let v = Vector3::new(rng.normal(), rng.normal(), rng.normal());
        if v.norm() > 1e-6 {
            return v.normalize();
        }
    }
}

/// Grasp sets by object name, computed on first use and shared by every env of a pool.
#[derive(Default)]
pub struct GraspCache {
    sets: Mutex<HashMap<String, Arc<Vec<Grasp>>>>,
    pub params: GraspParams,
}

impl GraspCache {
    pub fn new(params: GraspParams) -> Self {
        Self {
            sets: Mutex::default(),
            params,
        }
    }

    pub fn get(&self, model: &ObjectModel) -> Result<Arc<Vec<Grasp>>, CoreError> {
        if let Some(set) = self.sets.lock().unwrap().get(&model.name) {
            return Ok(set.clone());
        }
        // Computed outside the lock; two envs racing on one object compute the same set.
        let set = Arc::new(sample_grasps(model, &self.params)?);
        self.sets
            .lock()
            .unwrap()
            .insert(model.name.clone(), set.clone());
        Ok(set)
    }
}

/// The grasp centre (between the pads) of a hand pose.
pub fn grasp_centre(world_from_hand: &Isometry3<f64>) -> Point3<f64> {
    world_from_hand * Point3::from(TCP_IN_HAND_M)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::objects::{ObjectSet, Split, catalogue};

    #[test]
    fn every_object_has_antipodal_grasps_centred_on_it() {
        let deps = crate::deps_dir();
        let mut objects = catalogue(ObjectSet::Procedural, Split::All, &deps).unwrap();
        objects.extend(catalogue(ObjectSet::Household, Split::All, &deps).unwrap());
        let params = GraspParams::default();
        for model in &objects {
            let grasps = sample_grasps(model, &params).unwrap();
            assert!(
                grasps.len() >= 20,
                "{}: only {} grasps",
                model.name,
                grasps.len()
            );
            let (lo, hi) = model.bounds_m;
            for g in &grasps {
                let c = grasp_centre(&g.object_from_hand);
                for k in 0..3 {
                    assert!(
                        c[k] >= lo[k] - 1e-6 && c[k] <= hi[k] + 1e-6,
                        "{}: {c:?}",
                        model.name
                    );
                }
                assert!(
                    g.width_m <= params.max_width_m
                        && g.quality >= params.max_normal_angle_rad.cos()
                );
                // Never from below: the approach axis (hand z) points down or sideways.
                assert!((g.object_from_hand.rotation * Vector3::z()).z <= 0.3 + 1e-9);
            }
            let again = sample_grasps(model, &params).unwrap();
            assert_eq!(
                again.len(),
                grasps.len(),
                "grasps of {} are not deterministic",
                model.name
            );
        }
    }
}
