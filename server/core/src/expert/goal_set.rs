//! The goal set: the target's grasps placed in the scene (free of the other objects and the
//! table, high enough to hold, ranked by preference), and where the hand is relative to one
//! (at the grasp, or on its approach corridor).

use nalgebra::{Isometry3, Translation3, Vector3};

use super::cache::ExpertCache;
use super::chomp::Q;
use super::geometry::{PlacedShape, SceneGeometry, gripper_hits, gripper_lowest_z};
use super::grasps::{Grasp, GraspParams, antipodal_along, grasp_centre};
use super::params::PlannerParams;

/// Height above the table the open gripper must keep at the grasp.
const TABLE_CLEARANCE_M: f64 = 0.004;
/// How much higher than the grasp sampler chose a top-down grasp may hold a low object.
const MAX_SHALLOWER_M: f64 = 0.015;

/// A grasp of the goal set with its standoff and IK solutions for both.
pub(super) struct Goal {
    pub grasp: Isometry3<f64>,
    pub standoff: Isometry3<f64>,
    pub q_standoff: Q,
    pub q_grasp: Q,
}

/// Why a grasp is no goal in this scene.
pub(super) enum Rejected {
    /// Its gripper, standoff or approach meets another object or the table.
    Blocked,
    /// The object is too low to hold without the fingertips in the table.
    TooLow,
}

/// A grasp placed in the scene: (preference, grasp pose, standoff pose), or why not.
pub(super) fn scene_grasp(
    g: &Grasp,
    target: &PlacedShape,
    geometry: &SceneGeometry,
    hand_now: &Isometry3<f64>,
    cache: &ExpertCache,
    params: &PlannerParams,
) -> Result<(f64, Isometry3<f64>, Isometry3<f64>), Rejected> {
    let mut grasp = target.world_from_object * g.object_from_hand;
    let approach = grasp.rotation * Vector3::z();
    // Low objects: hold them higher up rather than put the fingertips into the table.
    let low = TABLE_CLEARANCE_M - gripper_lowest_z(&grasp, 0.0);
    if low > 0.0 && approach.z < -0.3 {
        let back = low / -approach.z;
        if back > MAX_SHALLOWER_M {
            return Err(Rejected::TooLow);
        }
        grasp.translation.vector -= approach * back;
        // Higher up, a curved side may no longer hold: the contacts must stay antipodal.
        if !still_antipodal(target, &grasp, &cache.grasps.params) {
            return Err(Rejected::TooLow);
        }
    }
    let standoff = Isometry3::from_parts(
        Translation3::from(grasp.translation.vector - approach * params.standoff_m),
        grasp.rotation,
    );
    let free = |pose: &Isometry3<f64>, with_target: bool| {
        gripper_lowest_z(pose, 0.0) > TABLE_CLEARANCE_M - 1e-9
            && geometry
                .objects
                .iter()
                .filter(|o| with_target || !o.is_target)
                .all(|o| !gripper_hits(pose, o, 0.004))
    };
    if !free(&grasp, false) {
        return Err(Rejected::Blocked);
    }
    if !free(&standoff, true) {
        return Err(Rejected::Blocked);
    }
    // The straight approach must stay clear of the obstacles too.
    for s in [0.33, 0.66] {
        let mid = Isometry3::from_parts(
            Translation3::from(grasp.translation.vector - approach * params.standoff_m * s),
            grasp.rotation,
        );
        if !free(&mid, false) {
            return Err(Rejected::Blocked);
        }
    }
    let down = -approach.z;
    let turn = hand_now.rotation.angle_to(&grasp.rotation) / std::f64::consts::PI;
    Ok((down + 0.5 * g.quality - 0.5 * turn, grasp, standoff))
}

/// Are the contacts where the closed fingers would meet `target` from the grasp centre of
/// `world_from_hand` still antipodal? The pads' friction (1.0 against the objects' 1.0) holds
/// up to 45 degrees; the sampler asks 20, a raised grasp gets 30.
fn still_antipodal(
    target: &PlacedShape,
    world_from_hand: &Isometry3<f64>,
    params: &GraspParams,
) -> bool {
    let centre = grasp_centre(world_from_hand).coords;
    let axis = world_from_hand.rotation * Vector3::y();
    antipodal_along(&target.shape, &target.pose, &centre, &axis, 0.2).is_some_and(
        |(width, quality)| {
            width <= params.max_width_m && quality >= (params.max_normal_angle_rad + 0.17).cos()
        },
    )
}

/// Is the hand within `grasp_now_m` / `grasp_now_rad` of the grasp pose?
pub(super) fn at_grasp(
    hand: &Isometry3<f64>,
    grasp: &Isometry3<f64>,
    params: &PlannerParams,
) -> bool {
    (hand.translation.vector - grasp.translation.vector).norm() <= params.grasp_now_m
        && hand.rotation.angle_to(&grasp.rotation) <= params.grasp_now_rad
}

/// Is the hand on the grasp's approach corridor: turned little from it, close to its approach
/// axis, and between the standoff and the grasp along it?
pub(super) fn on_approach(
    hand: &Isometry3<f64>,
    grasp: &Isometry3<f64>,
    params: &PlannerParams,
) -> bool {
    let axis = grasp.rotation * Vector3::z();
    let offset = hand.translation.vector - grasp.translation.vector;
    let along = offset.dot(&axis);
    let lateral = (offset - axis * along).norm();
    let slack = params.approach_along_m;
    hand.rotation.angle_to(&grasp.rotation) <= params.approach_rad
        && lateral <= params.approach_lateral_m
        && (-params.standoff_m - slack..=slack).contains(&along)
}
