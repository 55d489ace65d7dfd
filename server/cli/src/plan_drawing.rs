//! Draws an expert plan into camera pictures: the grasp point's path, an outline of the open
//! gripper at every step's pose (blue to green along the plan) and at the grasp (red).

use hcg_core::camera::Intrinsics;
use hcg_core::hand::{FINGER_OPEN_M, FINGER_ROOT_Z_M, FINGER_TIP_Z_M, TCP_IN_HAND_M};
use nalgebra::{Isometry3, Point3};

/// The open gripper as line segments in the hand frame: stem, palm bar, two fingers (along the
/// pads' inner faces).
const GRIPPER_LINES: [([f64; 3], [f64; 3]); 4] = {
    let (y, root, tip) = (FINGER_OPEN_M, FINGER_ROOT_Z_M, FINGER_TIP_Z_M);
    [
        ([0.0, 0.0, 0.0], [0.0, 0.0, root]),
        ([0.0, -y, root], [0.0, y, root]),
        ([0.0, -y, root], [0.0, -y, tip]),
        ([0.0, y, root], [0.0, y, tip]),
    ]
};

pub struct Canvas<'a> {
    pub rgb: &'a mut [u8],
    pub size: u32,
    pub world_from_camera: Isometry3<f64>,
    pub intrinsics: Intrinsics,
}

impl Canvas<'_> {
    fn pixel(&mut self, x: i64, y: i64, colour: [u8; 3]) {
        let s = self.size as i64;
        if (0..s).contains(&x) && (0..s).contains(&y) {
            let o = 3 * (y * s + x) as usize;
            self.rgb[o..o + 3].copy_from_slice(&colour);
        }
    }

    /// A world-frame segment, clipped at the near plane, two pixels wide.
    pub fn line(&mut self, a: &Point3<f64>, b: &Point3<f64>, colour: [u8; 3]) {
        let cam_from_world = self.world_from_camera.inverse();
        let (pa, pb) = (cam_from_world * a, cam_from_world * b);
        let (Some((ua, va, _)), Some((ub, vb, _))) = (
            self.intrinsics.project(&pa.coords),
            self.intrinsics.project(&pb.coords),
        ) else {
            return;
        };
        let steps = ((ub - ua).abs().max((vb - va).abs()).ceil() as usize).clamp(1, 4096);
        for i in 0..=steps {
            let s = i as f64 / steps as f64;
            let (x, y) = (ua + s * (ub - ua), va + s * (vb - va));
            for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                self.pixel(x.round() as i64 + dx, y.round() as i64 + dy, colour);
            }
        }
    }

    pub fn gripper(&mut self, world_from_hand: &Isometry3<f64>, colour: [u8; 3]) {
        for (a, b) in GRIPPER_LINES {
            let (a, b) = (
                world_from_hand * Point3::from(a),
                world_from_hand * Point3::from(b),
            );
            self.line(&a, &b, colour);
        }
    }

    /// The plan: grasp-point path in yellow, gripper outlines blue to green, the grasp in red.
    pub fn plan(
        &mut self,
        start: &Isometry3<f64>,
        poses: &[Isometry3<f64>],
        grasp: &Isometry3<f64>,
    ) {
        let tcp = |p: &Isometry3<f64>| p * Point3::from(TCP_IN_HAND_M);
        let mut last = tcp(start);
        for p in poses {
            let next = tcp(p);
            self.line(&last, &next, [250, 220, 40]);
            last = next;
        }
        let n = poses.len().max(1) as f64;
        for (k, p) in poses.iter().enumerate() {
            let s = k as f64 / n;
            self.gripper(
                p,
                [40, (120.0 + 120.0 * s) as u8, (230.0 * (1.0 - s)) as u8],
            );
        }
        self.gripper(grasp, [230, 40, 40]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    #[test]
    fn a_plan_in_front_of_the_camera_is_drawn_and_one_behind_is_not() {
        let size = 64;
        let mut rgb = vec![0u8; 3 * size * size];
        let mut canvas = Canvas {
            rgb: &mut rgb,
            size: size as u32,
            world_from_camera: Isometry3::identity(),
            intrinsics: Intrinsics::from_fov(size as u32, 90.0),
        };
        // Hand poses 0.5 m in front of the camera (camera z forward).
        let pose = |x: f64| {
            Isometry3::from_parts(Translation3::new(x, 0.0, 0.5), UnitQuaternion::identity())
        };
        canvas.plan(&pose(-0.1), &[pose(0.0), pose(0.05)], &pose(0.05));
        let red = rgb.chunks(3).filter(|p| p == &[230, 40, 40]).count();
        let yellow = rgb.chunks(3).filter(|p| p == &[250, 220, 40]).count();
        assert!(red > 10 && yellow > 10, "red {red}, yellow {yellow}");
        let mut blank = vec![0u8; 3 * size * size];
        let mut behind = Canvas {
            rgb: &mut blank,
            size: size as u32,
            world_from_camera: Isometry3::identity(),
            intrinsics: Intrinsics::from_fov(size as u32, 90.0),
        };
        let back = Isometry3::from_parts(
            Translation3::from(Vector3::new(0.0, 0.0, -0.5)),
            UnitQuaternion::identity(),
        );
        behind.gripper(&back, [230, 40, 40]);
        assert!(blank.iter().all(|&v| v == 0));
    }
}
