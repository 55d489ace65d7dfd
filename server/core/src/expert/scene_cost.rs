//! The obstacle cost CHOMP minimises: hinges on every arm sphere's clearance to its nearest
//! object and to the table, with the gradient through the spheres' Jacobians.

use std::sync::Arc;

use mujoco_rs::prelude::*;
use nalgebra::Vector3;

use super::arm_model::{ArmSphere, SpheresAt, spheres_at};
use super::chomp::{Q, WaypointCost, hinge};
use super::geometry::{SceneGeometry, signed_distance};
use super::params::PlannerParams;
use crate::robot::{ARM_JOINTS, RobotIds};

/// The obstacle cost of a waypoint: CHOMP hinges on every arm sphere's clearance to its
/// nearest object and to the table.
pub(super) struct SceneCost<'a> {
    pub scratch: &'a mut MjData<Arc<MjModel>>,
    pub ids: &'a RobotIds,
    pub spheres: &'a [ArmSphere],
    pub geometry: &'a SceneGeometry,
    pub params: &'a PlannerParams,
    pub buffer: SpheresAt,
}

impl WaypointCost for SceneCost<'_> {
    fn cost(&mut self, q: &Q, gradient: Option<&mut Q>) -> f64 {
        let want_grad = gradient.is_some();
        spheres_at(
            self.scratch,
            self.ids,
            self.spheres,
            q,
            want_grad,
            &mut self.buffer,
        );
        let mut total = 0.0;
        let mut grad = [0.0; ARM_JOINTS];
        for (k, s) in self.spheres.iter().enumerate() {
            let c = self.buffer.centres[k];
            let mut terms: Vec<(f64, f64, Vector3<f64>)> = Vec::with_capacity(2);
            // Table: the plane z = 0.
            terms.push((c.z - s.radius_m, self.params.margin_table_m, Vector3::z()));
            // The nearest object that counts for this sphere.
            let mut nearest: Option<(f64, f64, Vector3<f64>)> = None;
            for o in &self.geometry.objects {
                if o.is_target && s.on_gripper {
                    continue;
                }
                let (d, n) = signed_distance(o, &c);
                let d = d - s.radius_m;
                let eps = if o.is_target {
                    self.params.margin_target_m
                } else {
                    self.params.margin_obstacle_m
                };
                if nearest.is_none_or(|(best, _, _)| d < best) {
                    nearest = Some((d, eps, n));
                }
            }
            terms.extend(nearest);
            for (d, eps, n) in terms {
                let (cost, slope) = hinge(d, eps);
                total += cost;
                if want_grad && slope != 0.0 {
                    let g = self.buffer.jacobians[k].transpose() * (n * slope);
                    for j in 0..ARM_JOINTS {
                        grad[j] += g[j];
                    }
                }
            }
        }
        if let Some(out) = gradient {
            for j in 0..ARM_JOINTS {
                out[j] += grad[j];
            }
        }
        total
    }
}
