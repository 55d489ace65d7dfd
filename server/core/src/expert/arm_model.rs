//! The arm as the planner sees it: spheres fitted to each robot link's collision geoms (read
//! from the compiled model, so they follow assets/mjcf/panda.xml), their world positions and
//! position Jacobians at a joint configuration, computed by MuJoCo's own kinematics on a
//! scratch `MjData`.

use mujoco_rs::mujoco_c::{_mjtGeomBase as GeomType, mj_jac};
use mujoco_rs::prelude::*;
use mujoco_rs::wrappers::mj_model::traits::ModelType;
use nalgebra::{Matrix3, SMatrix, UnitQuaternion, Vector3};

use crate::robot::{ARM_JOINTS, RobotIds, pose_arm};

/// A sphere fixed to a robot body.
#[derive(Clone, Copy, Debug)]
pub struct ArmSphere {
    pub body: usize,
    pub centre_in_body_m: Vector3<f64>,
    pub radius_m: f64,
    /// On the hand or a finger (allowed near the target).
    pub on_gripper: bool,
}

/// Longest stretch of a link one sphere covers.
const SPHERE_SPAN_M: f64 = 0.07;

/// Fits spheres to the collision geoms (group 2) of every moving robot body: the vertices of a
/// body are cut into slices along their main axis, one sphere per slice, each covering its
/// slice's vertices.
pub fn arm_spheres(model: &MjModel, ids: &RobotIds) -> Vec<ArmSphere> {
    let ffi = model.ffi();
    let geom_body = model.geom_bodyid();
    let geom_type = model.geom_type();
    let geom_group = model.geom_group();
    let geom_pos = model.geom_pos();
    let geom_quat = model.geom_quat();
    let geom_size = model.geom_size();
    let geom_data = model.geom_dataid();
    let vert_adr = model.mesh_vertadr();
    let vert_num = model.mesh_vertnum();
    let verts = model.mesh_vert();
    let mut spheres = Vec::new();
    // link0 is bolted to the world: nothing to plan for it.
    for body in ids.robot_bodies.0 + 1..ids.robot_bodies.1 {
        let mut points: Vec<Vector3<f64>> = Vec::new();
        for g in 0..ffi.ngeom as usize {
            if geom_body[g] as usize != body || geom_group[g] != 2 {
                continue;
            }
            let p = geom_pos[g];
            let q = geom_quat[g];
            let body_from_geom = |v: Vector3<f64>| {
                Vector3::new(p[0], p[1], p[2])
                    + UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
                        q[0], q[1], q[2], q[3],
                    )) * v
            };
            if geom_type[g] == GeomType::mjGEOM_MESH {
                let m = geom_data[g] as usize;
                let (a, n) = (vert_adr[m] as usize, vert_num[m] as usize);
                for v in &verts[a..a + n] {
                    points.push(body_from_geom(Vector3::new(
                        v[0] as f64,
                        v[1] as f64,
                        v[2] as f64,
                    )));
                }
            } else if geom_type[g] == GeomType::mjGEOM_BOX {
                let s = geom_size[g];
                for c in 0..8 {
                    let corner = Vector3::new(
                        if c & 1 == 0 { -s[0] } else { s[0] },
                        if c & 2 == 0 { -s[1] } else { s[1] },
                        if c & 4 == 0 { -s[2] } else { s[2] },
                    );
                    points.push(body_from_geom(corner));
                }
            }
        }
        if points.is_empty() {
            continue;
        }
        let on_gripper = body >= ids.hand_body;
        spheres.extend(fit_spheres(&points).into_iter().map(|(c, r)| ArmSphere {
            body,
            centre_in_body_m: c,
            radius_m: r,
            on_gripper,
        }));
    }
    spheres
}

/// Spheres covering `points`: slices along the principal axis.
fn fit_spheres(points: &[Vector3<f64>]) -> Vec<(Vector3<f64>, f64)> {
    let n = points.len() as f64;
    let mean = points.iter().sum::<Vector3<f64>>() / n;
    let mut cov = Matrix3::zeros();
    for p in points {
        let d = p - mean;
        cov += d * d.transpose();
    }
    let eig = cov.symmetric_eigen();
    let axis = eig.eigenvectors.column(eig.eigenvalues.imax()).into_owned();
    let t: Vec<f64> = points.iter().map(|p| (p - mean).dot(&axis)).collect();
    let (lo, hi) = t
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| {
            (a.min(x), b.max(x))
        });
    let slices = (((hi - lo) / SPHERE_SPAN_M).ceil() as usize).max(1);
    let width = (hi - lo) / slices as f64;
    let mut out = Vec::new();
    for s in 0..slices {
        let (a, b) = (lo + s as f64 * width, lo + (s + 1) as f64 * width);
        let members: Vec<&Vector3<f64>> = points
            .iter()
            .zip(&t)
            .filter(|(_, x)| **x >= a - 1e-9 && **x <= b + 1e-9)
            .map(|(p, _)| p)
            .collect();
        if members.is_empty() {
            continue;
        }
        // Centre: on the slice's middle plane, at the members' mean across the axis.
        let m = members.iter().copied().sum::<Vector3<f64>>() / members.len() as f64;
        let mid = 0.5 * (a + b);
        let centre = m + axis * (mid - (m - mean).dot(&axis));
        let radius = members
            .iter()
            .map(|p| (*p - centre).norm())
            .fold(0.0, f64::max);
        out.push((centre, radius));
    }
    out
}

/// World positions and position Jacobians (3 x 7, arm joints) of the spheres at `q`.
pub struct SpheresAt {
    pub centres: Vec<Vector3<f64>>,
    pub jacobians: Vec<SMatrix<f64, 3, ARM_JOINTS>>,
}

/// Sphere centres at `q`, with Jacobians when `jacobians` is set.
pub fn spheres_at<M: ModelType>(
    scratch: &mut MjData<M>,
    ids: &RobotIds,
    spheres: &[ArmSphere],
    q: &[f64; ARM_JOINTS],
    jacobians: bool,
    out: &mut SpheresAt,
) {
    pose_arm(scratch, ids, q);
    let nv = scratch.model().ffi().nv as usize;
    let mut jacp = vec![0.0; 3 * nv];
    out.centres.clear();
    out.jacobians.clear();
    for s in spheres {
        let p = scratch.xpos()[s.body];
        let r = scratch.xmat()[s.body];
        let rot = Matrix3::new(r[0], r[1], r[2], r[3], r[4], r[5], r[6], r[7], r[8]);
        let c = Vector3::new(p[0], p[1], p[2]) + rot * s.centre_in_body_m;
        out.centres.push(c);
        if jacobians {
            let point = [c.x, c.y, c.z];
            // SAFETY: jacp is 3 x nv; jacr may be null; the data was posed above.
            unsafe {
                mj_jac(
                    scratch.model().ffi(),
                    scratch.ffi(),
                    jacp.as_mut_ptr(),
                    std::ptr::null_mut(),
                    &point,
                    s.body as i32,
                );
            }
            let mut jac = SMatrix::<f64, 3, ARM_JOINTS>::zeros();
            for (col, &dof) in ids.arm_dof.iter().enumerate() {
                for row in 0..3 {
                    jac[(row, col)] = jacp[row * nv + dof];
                }
            }
            out.jacobians.push(jac);
        }
    }
}
