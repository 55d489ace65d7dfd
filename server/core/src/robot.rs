//! The Panda in a compiled scene: where its joints, actuators, bodies and camera live, its
//! hand pose, and workspace control through damped-least-squares IK on MuJoCo's Jacobians.
//! Owns no episode rules and no rendering.

use mujoco_rs::mujoco_c::{mj_comPos, mj_jacBody, mj_kinematics};
use mujoco_rs::prelude::*;
use mujoco_rs::wrappers::mj_model::MjtObjBase as mjtObj;
use mujoco_rs::wrappers::mj_model::traits::ModelType;
use std::path::Path;

use nalgebra::{Isometry3, Matrix6, SMatrix, Translation3, UnitQuaternion, Vector3, Vector6};

use crate::config::EnvConfig;
use crate::error::CoreError;
use crate::hand::FINGER_OPEN_M;
use crate::mjcf::scene_xml;

pub const ARM_JOINTS: usize = 7;
/// The method's default arm pose (radians); fingers open (`hand::FINGER_OPEN_M`).
pub const HOME_Q: [f64; ARM_JOINTS] = [0.0, -1.285, 0.0, -2.356, 0.0, 1.571, 0.785];

/// The joints an observation reports (`Env::joints`): the arm's seven, then the left and right
/// finger.
pub const OBSERVED_JOINTS: usize = ARM_JOINTS + 2;
const OBSERVED_JOINT_NAMES: [&str; OBSERVED_JOINTS] = [
    "joint1",
    "joint2",
    "joint3",
    "joint4",
    "joint5",
    "joint6",
    "joint7",
    "finger_left",
    "finger_right",
];

/// `[lower, upper]` of each observed joint as `model` limits it, in the observation's order and
/// units (radians for the arm, metres for the fingers); a joint the model leaves unlimited
/// spans `(-inf, inf)`. MuJoCo's limits are soft: a joint pushed against one passes it by a
/// little.
pub fn observed_joint_ranges(model: &MjModel) -> Result<[[f64; 2]; OBSERVED_JOINTS], CoreError> {
    let mut out = [[f64::NEG_INFINITY, f64::INFINITY]; OBSERVED_JOINTS];
    for (range, name) in out.iter_mut().zip(OBSERVED_JOINT_NAMES) {
        let jid =
            model
                .name_to_id(mjtObj::mjOBJ_JOINT, name)
                .ok_or_else(|| CoreError::Compile {
                    seed: 0,
                    message: format!("robot part {name} not in the model"),
                })?;
        if model.jnt_limited()[jid] {
            *range = model.jnt_range()[jid];
        }
    }
    Ok(out)
}

/// The observed joints' ranges (`observed_joint_ranges`) of the robot an env of `cfg` builds:
/// the scene's MJCF without objects, compiled.
pub fn robot_joint_ranges(
    cfg: &EnvConfig,
    deps_dir: &Path,
) -> Result<[[f64; 2]; OBSERVED_JOINTS], CoreError> {
    let model = MjModel::from_xml_string(&scene_xml(cfg, deps_dir, &[])).map_err(|e| {
        CoreError::Compile {
            seed: 0,
            message: e.to_string(),
        }
    })?;
    observed_joint_ranges(&model)
}

/// Robot indices of one compiled model.
#[derive(Clone, Debug)]
pub struct RobotIds {
    pub arm_qpos: [usize; ARM_JOINTS],
    pub arm_dof: [usize; ARM_JOINTS],
    pub arm_range: [[f64; 2]; ARM_JOINTS],
    pub finger_qpos: [usize; 2],
    pub arm_actuators: [usize; ARM_JOINTS],
    pub finger_actuator: usize,
    pub hand_body: usize,
    pub camera: usize,
    /// Bodies `robot_bodies.0 .. robot_bodies.1` are the robot's (link0 .. right finger).
    pub robot_bodies: (usize, usize),
}

impl RobotIds {
    pub fn find(model: &MjModel) -> Result<Self, CoreError> {
        let missing = |what: &str| CoreError::Compile {
            seed: 0,
            message: format!("robot part {what} not in the model"),
        };
        let id =
            |kind: mjtObj, name: &str| model.name_to_id(kind, name).ok_or_else(|| missing(name));
        let mut arm_qpos = [0; ARM_JOINTS];
        let mut arm_dof = [0; ARM_JOINTS];
        let mut arm_range = [[0.0; 2]; ARM_JOINTS];
        let mut arm_actuators = [0; ARM_JOINTS];
        for j in 0..ARM_JOINTS {
            let jid = id(mjtObj::mjOBJ_JOINT, &format!("joint{}", j + 1))?;
            arm_qpos[j] = model.jnt_qposadr()[jid] as usize;
            arm_dof[j] = model.jnt_dofadr()[jid] as usize;
            arm_range[j] = model.jnt_range()[jid];
            arm_actuators[j] = id(mjtObj::mjOBJ_ACTUATOR, &format!("act_joint{}", j + 1))?;
        }
        let left = id(mjtObj::mjOBJ_JOINT, "finger_left")?;
        let right = id(mjtObj::mjOBJ_JOINT, "finger_right")?;
        let first = id(mjtObj::mjOBJ_BODY, "link0")?;
        let last = id(mjtObj::mjOBJ_BODY, "right_finger")?;
        Ok(Self {
            arm_qpos,
            arm_dof,
            arm_range,
            finger_qpos: [
                model.jnt_qposadr()[left] as usize,
                model.jnt_qposadr()[right] as usize,
            ],
            arm_actuators,
            finger_actuator: id(mjtObj::mjOBJ_ACTUATOR, "act_fingers")?,
            hand_body: id(mjtObj::mjOBJ_BODY, "hand")?,
            camera: id(mjtObj::mjOBJ_CAMERA, "wrist")?,
            robot_bodies: (first, last + 1),
        })
    }

    pub fn is_robot_body(&self, body: usize) -> bool {
        (self.robot_bodies.0..self.robot_bodies.1).contains(&body)
    }

    pub fn arm_q<M: ModelType>(&self, data: &MjData<M>) -> [f64; ARM_JOINTS] {
        let qpos = data.qpos();
        std::array::from_fn(|j| qpos[self.arm_qpos[j]])
    }

    pub fn finger_q<M: ModelType>(&self, data: &MjData<M>) -> [f64; 2] {
        let qpos = data.qpos();
        [qpos[self.finger_qpos[0]], qpos[self.finger_qpos[1]]]
    }

    /// Teleports the arm (and fingers) and sets the actuators to hold the pose.
    pub fn set_configuration<M: ModelType>(
        &self,
        data: &mut MjData<M>,
        q: &[f64; ARM_JOINTS],
        finger_m: f64,
    ) {
        for j in 0..ARM_JOINTS {
            data.qpos_mut()[self.arm_qpos[j]] = q[j];
            data.qvel_mut()[self.arm_dof[j]] = 0.0;
            data.ctrl_mut()[self.arm_actuators[j]] = q[j];
        }
        for &a in &self.finger_qpos {
            data.qpos_mut()[a] = finger_m;
        }
        data.ctrl_mut()[self.finger_actuator] = finger_m;
    }

    pub fn set_arm_ctrl<M: ModelType>(&self, data: &mut MjData<M>, q: &[f64; ARM_JOINTS]) {
        for j in 0..ARM_JOINTS {
            data.ctrl_mut()[self.arm_actuators[j]] = q[j];
        }
    }
}

/// Poses the scratch data at arm configuration `q` (fingers open) and runs forward kinematics.
pub fn pose_arm<M: ModelType>(scratch: &mut MjData<M>, ids: &RobotIds, q: &[f64; ARM_JOINTS]) {
    for j in 0..ARM_JOINTS {
        scratch.qpos_mut()[ids.arm_qpos[j]] = q[j];
    }
    for &a in &ids.finger_qpos {
        scratch.qpos_mut()[a] = FINGER_OPEN_M;
    }
    // SAFETY: model and data belong together.
    unsafe {
        let m = scratch.model().ffi() as *const _;
        let d = scratch.ffi_mut() as *mut _;
        mj_kinematics(m, d);
        mj_comPos(m, d);
    }
}

/// World pose of a body.
pub fn body_pose<M: ModelType>(data: &MjData<M>, body: usize) -> Isometry3<f64> {
    let p = data.xpos()[body];
    let q = data.xquat()[body];
    Isometry3::from_parts(
        Translation3::new(p[0], p[1], p[2]),
        UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[0], q[1], q[2], q[3])),
    )
}

/// Tuning of the IK solver.
#[derive(Clone, Copy, Debug)]
pub struct IkParams {
    pub max_iterations: usize,
    pub damping: f64,
    /// Largest joint change per iteration, radians.
    pub max_step_rad: f64,
    pub tolerance_m: f64,
    pub tolerance_rad: f64,
    /// Pull of the null space toward `HOME_Q`.
    pub posture_gain: f64,
}

impl Default for IkParams {
    fn default() -> Self {
        Self {
            max_iterations: 60,
            damping: 0.05,
            max_step_rad: 0.2,
            tolerance_m: 5e-4,
            tolerance_rad: 2e-3,
            posture_gain: 0.05,
        }
    }
}

#[derive(Clone, Copy, Debug)]
pub struct IkSolution {
    pub q: [f64; ARM_JOINTS],
    pub position_error_m: f64,
    pub rotation_error_rad: f64,
}

impl IkSolution {
    pub fn converged(&self, params: &IkParams) -> bool {
        self.position_error_m < params.tolerance_m * 10.0
            && self.rotation_error_rad < params.tolerance_rad * 10.0
    }
}

/// Degrees of freedom whose Jacobians `solve_ik` keeps on the stack: the arm, the fingers and
/// nine free objects (the target and at most 8 obstacles) need 63; a larger model falls back to
/// the heap.
const STACK_NV: usize = 128;

/// Joint angles that bring the hand to `world_from_hand_target`, by damped least squares from
/// `q_start`, within the joint limits. Uses `scratch` (a second MjData of the same model) for
/// forward kinematics, so the simulated state is untouched.
pub fn solve_ik<M: ModelType>(
    scratch: &mut MjData<M>,
    ids: &RobotIds,
    q_start: &[f64; ARM_JOINTS],
    world_from_hand_target: &Isometry3<f64>,
    params: &IkParams,
) -> IkSolution {
    let nv = scratch.model().ffi().nv as usize;
    // The Jacobians on the stack when they fit (IK runs on every env step: no allocation).
    let mut on_stack = [[0.0; 3 * STACK_NV]; 2];
    let mut on_heap = Vec::new();
    let (jacp, jacr) = if nv <= STACK_NV {
        let [p, r] = &mut on_stack;
        (&mut p[..3 * nv], &mut r[..3 * nv])
    } else {
        on_heap.resize(6 * nv, 0.0);
        on_heap.split_at_mut(3 * nv)
    };
    let mut q = *q_start;
    let mut solution = IkSolution {
        q,
        position_error_m: f64::INFINITY,
        rotation_error_rad: f64::INFINITY,
    };
    for _ in 0..params.max_iterations {
        for j in 0..ARM_JOINTS {
            scratch.qpos_mut()[ids.arm_qpos[j]] = q[j];
        }
        // SAFETY: model and data belong together; buffers are 3 x nv as mj_jacBody requires.
        unsafe {
            let m = scratch.model().ffi() as *const _;
            let d = scratch.ffi_mut() as *mut _;
            mj_kinematics(m, d);
            mj_comPos(m, d);
            mj_jacBody(
                m,
                d,
                jacp.as_mut_ptr(),
                jacr.as_mut_ptr(),
                ids.hand_body as i32,
            );
        }
        let pose = body_pose(scratch, ids.hand_body);
        let dp = world_from_hand_target.translation.vector - pose.translation.vector;
        let dr = (world_from_hand_target.rotation * pose.rotation.inverse()).scaled_axis();
        solution = IkSolution {
            q,
            position_error_m: dp.norm(),
            rotation_error_rad: dr.norm(),
        };
        if dp.norm() < params.tolerance_m && dr.norm() < params.tolerance_rad {
            break;
        }
        let mut jac = SMatrix::<f64, 6, ARM_JOINTS>::zeros();
        for (c, &dof) in ids.arm_dof.iter().enumerate() {
            for r in 0..3 {
                jac[(r, c)] = jacp[r * nv + dof];
                jac[(r + 3, c)] = jacr[r * nv + dof];
            }
        }
        let err = Vector6::new(dp.x, dp.y, dp.z, dr.x, dr.y, dr.z);
        let jjt = jac * jac.transpose() + Matrix6::identity() * params.damping.powi(2);
        let Some(chol) = jjt.cholesky() else { break };
        let pinv = jac.transpose() * chol.inverse();
        let mut dq = pinv * err;
        // Secondary task in the null space: stay near the home posture.
        let posture = nalgebra::SVector::<f64, ARM_JOINTS>::from_fn(|j, _| HOME_Q[j] - q[j])
            * params.posture_gain;
        dq += (SMatrix::<f64, ARM_JOINTS, ARM_JOINTS>::identity() - pinv * jac) * posture;
        let biggest = dq.amax();
        if biggest > params.max_step_rad {
            dq *= params.max_step_rad / biggest;
        }
        for j in 0..ARM_JOINTS {
            let [lo, hi] = ids.arm_range[j];
            q[j] = (q[j] + dq[j]).clamp(lo + 1e-3, hi - 1e-3);
        }
    }
    solution
}

/// The hand pose reached by composing `delta` (translation, rotation vector; hand frame).
pub fn apply_delta(world_from_hand: &Isometry3<f64>, delta: &[f64; 6]) -> Isometry3<f64> {
    let step = Isometry3::from_parts(
        Translation3::new(delta[0], delta[1], delta[2]),
        UnitQuaternion::from_scaled_axis(Vector3::new(delta[3], delta[4], delta[5])),
    );
    world_from_hand * step
}

/// The action that moves the hand from `from` to `to` (relative transform in the `from` frame).
pub fn delta_between(from: &Isometry3<f64>, to: &Isometry3<f64>) -> [f64; 6] {
    let rel = from.inverse() * to;
    let t = rel.translation.vector;
    let r = rel.rotation.scaled_axis();
    [t.x, t.y, t.z, r.x, r.y, r.z]
}
