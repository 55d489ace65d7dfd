//! The wrist camera's geometry: pinhole intrinsics and poses, both in the OpenCV convention
//! (z forward, x right, y down). Drawing and reading frames back is `render`'s.

use mujoco_rs::prelude::*;
use mujoco_rs::wrappers::mj_model::traits::ModelType;
use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};

/// Pinhole intrinsics in the OpenCV convention (pixel centres at integer coordinates,
/// u right, v down).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Intrinsics {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl Intrinsics {
    pub fn from_fov(size: u32, fov_deg: f64) -> Self {
        let f = size as f64 / 2.0 / (fov_deg.to_radians() / 2.0).tan();
        let c = (size as f64 - 1.0) / 2.0;
        Self {
            width: size,
            height: size,
            fx: f,
            fy: f,
            cx: c,
            cy: c,
        }
    }

    /// The camera-frame point at depth `z_m` along pixel (u, v).
    pub fn back_project(&self, u: f64, v: f64, z_m: f64) -> Vector3<f64> {
        Vector3::new(
            (u - self.cx) / self.fx * z_m,
            (v - self.cy) / self.fy * z_m,
            z_m,
        )
    }

    /// Pixel (u, v) and depth of a camera-frame point, if it is in front of the camera.
    pub fn project(&self, p: &Vector3<f64>) -> Option<(f64, f64, f64)> {
        (p.z > 1e-9).then(|| {
            (
                self.fx * p.x / p.z + self.cx,
                self.fy * p.y / p.z + self.cy,
                p.z,
            )
        })
    }
}

/// The OpenCV camera frame's pose in the world from MuJoCo's camera (which looks along -z,
/// y up): OpenCV's x, y, z are MuJoCo's x, -y, -z.
pub fn world_from_camera(data: &MjData<impl ModelType>, cam_id: usize) -> Isometry3<f64> {
    let p = data.cam_xpos()[cam_id];
    let m = data.cam_xmat()[cam_id];
    let r_mj = Matrix3::new(m[0], m[1], m[2], m[3], m[4], m[5], m[6], m[7], m[8]);
    let flip = Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, -1.0));
    let rot = Rotation3::from_matrix_unchecked(r_mj * flip);
    Isometry3::from_parts(
        Translation3::new(p[0], p[1], p[2]),
        UnitQuaternion::from_rotation_matrix(&rot),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn projection_round_trips() {
        let k = Intrinsics::from_fov(224, 90.0);
        assert!((k.fx - 112.0).abs() < 1e-9);
        assert!((k.cx - 111.5).abs() < 1e-9);
        let p = k.back_project(30.0, 200.0, 0.7);
        let (u, v, z) = k.project(&p).unwrap();
        assert!((u - 30.0).abs() < 1e-9 && (v - 200.0).abs() < 1e-9 && (z - 0.7).abs() < 1e-12);
    }
}
