//! The cloud-only pass: for a frame whose background pixels nobody reads (the cloud uses only
//! target and obstacle pixels), the background boxes and planes (table, floor) are left out of
//! the scene (`drop_background`) and the foreground pixels they would have hidden relabelled
//! afterwards (`relabel_hidden`), so that every target, obstacle and robot pixel equals the
//! whole frame's. Knows which geoms are background only from the labels it is given.

use mujoco_rs::mujoco_c::{mjtGeom, mjtObj, mjvGeom, mjvScene};

use super::cull::{View, retain};

/// A background box or plane left out of a cloud-only frame, kept to relabel the foreground
/// pixels it would have hidden (`relabel_hidden`).
#[derive(Clone, Copy, Debug)]
pub enum Dropped {
    /// Centre, row-major rotation (columns are the box axes), half sizes.
    Box {
        pos: [f64; 3],
        mat: [f64; 9],
        size: [f64; 3],
    },
    /// An upward plane through `pos`; `half` its half extents in x and y (0: unbounded).
    Plane { pos: [f64; 3], half: [f64; 2] },
}

/// The wrist camera as `mjr_render` drew the frame: what `relabel_hidden` needs to rebuild each
/// pixel's ray.
#[derive(Clone, Copy, Debug)]
pub struct FrameCamera {
    pos: [f64; 3],
    right: [f64; 3],
    up: [f64; 3],
    forward: [f64; 3],
    near: f64,
    centre: f64,
    half: f64,
}

/// For a frame whose background pixels nobody reads (the cloud uses only target and obstacle
/// pixels): removes every background-labelled box (the table) and upward plane (the floor)
/// from the scene, recording them in `dropped`, and returns the camera to relabel with. Leaves
/// the scene whole (and returns None) when the camera is not strictly above every dropped
/// shape by more than twice the near distance, so that every hidden pixel is one the shape
/// covers from in front (`relabel_hidden`'s premise).
pub fn drop_background(
    scene: &mut mjvScene,
    geom_labels: &[u8],
    background: u8,
    dropped: &mut Vec<Dropped>,
) -> Option<FrameCamera> {
    dropped.clear();
    let view = View::of(scene)?;
    let is_background = |g: &mjvGeom| {
        g.objtype == mjtObj::mjOBJ_GEOM as i32
            && geom_labels.get(g.objid as usize) == Some(&background)
    };
    let clearance = 2.0 * view.near as f64;
    let cam = view.pos.map(f64::from);
    for i in 0..scene.ngeom as usize {
        // SAFETY: i < ngeom <= maxgeom.
        let g = unsafe { &*scene.geoms.add(i) };
        if !is_background(g) {
            continue;
        }
        let (pos, mat, size) = (
            g.pos.map(f64::from),
            g.mat.map(f64::from),
            g.size.map(f64::from),
        );
        if g.type_ == mjtGeom::mjGEOM_BOX as i32 {
            // The box's top face must be level and the camera above it, clear of the near plane.
            if mat[8] < 0.999_999 || cam[2] - (pos[2] + size[2]) <= clearance {
                return None;
            }
            dropped.push(Dropped::Box { pos, mat, size });
        } else if g.type_ == mjtGeom::mjGEOM_PLANE as i32 {
            if mat[8] < 0.999_999 || cam[2] - pos[2] <= clearance {
                return None;
            }
            dropped.push(Dropped::Plane {
                pos,
                half: [size[0], size[1]],
            });
        }
    }
    if dropped.is_empty() {
        return None;
    }
    retain(scene, |g| {
        !(is_background(g)
            && (g.type_ == mjtGeom::mjGEOM_BOX as i32 || g.type_ == mjtGeom::mjGEOM_PLANE as i32))
    });
    Some(FrameCamera {
        pos: cam,
        right: view.right.map(f64::from),
        up: view.up.map(f64::from),
        forward: view.forward.map(f64::from),
        near: view.near as f64,
        centre: (view.x[0] as f64 + view.x[1] as f64) / 2.0,
        half: (view.x[1] as f64 - view.x[0] as f64) / 2.0,
    })
}

impl FrameCamera {
    /// The same frustum at the pose of an OpenCV camera frame (x right, y down, z forward).
    pub fn posed(self, world_from_camera: &nalgebra::Isometry3<f64>) -> Self {
        let r = world_from_camera.rotation.to_rotation_matrix();
        let col = |k: usize, sign: f64| -> [f64; 3] { std::array::from_fn(|j| sign * r[(j, k)]) };
        let t = world_from_camera.translation.vector;
        Self {
            pos: [t.x, t.y, t.z],
            right: col(0, 1.0),
            up: col(1, -1.0),
            forward: col(2, 1.0),
            ..self
        }
    }
}

/// Where the segment from `from` to `to` first enters the box, as a fraction of the segment
/// (slab test in the box's frame), if it does before `to`.
fn box_entry(
    from: [f64; 3],
    to: [f64; 3],
    pos: [f64; 3],
    mat: [f64; 9],
    size: [f64; 3],
) -> Option<f64> {
    let (mut t0, mut t1) = (0.0f64, 1.0f64);
    for k in 0..3 {
        let axis = [mat[k], mat[3 + k], mat[6 + k]];
        let o: f64 = (0..3).map(|j| (from[j] - pos[j]) * axis[j]).sum();
        let e: f64 = (0..3).map(|j| (to[j] - from[j]) * axis[j]).sum();
        if e.abs() < 1e-15 {
            if o.abs() > size[k] {
                return None;
            }
            continue;
        }
        let (a, b) = ((-size[k] - o) / e, (size[k] - o) / e);
        t0 = t0.max(a.min(b));
        t1 = t1.min(a.max(b));
        if t0 > t1 {
            return None;
        }
    }
    (t0 < 1.0).then_some(t0)
}

/// Relative depth within which a left-out shape and a drawn pixel tie: GL's depth test on f32
/// vertices and the depth buffer's rounding may have resolved such a pair either way (an
/// object's pixels along the line where it rests on the table). GL's table depths against the
/// exact ray's, on 28 million table pixels of 60 scripted episodes: 99.9% within 1.7e-6 of the
/// depth, 4 beyond 1e-5 (at most 5.4e-5). About 5% of frames then hold a tie and are drawn whole.
const DEPTH_TIE: f64 = 1e-5;

/// Relabels as background every foreground pixel of `labels` / `depth_m` (rows top-down,
/// `size` square, depth the camera-axis distance in metres) that a `dropped` shape would have
/// hidden: the pixel centre's ray meets the shape beyond the near plane and before the pixel's
/// own depth. Such a pixel gets the shape's depth along the ray. Returns how many changed, or
/// None when some pixel's depth ties with a shape's (within `DEPTH_TIE`): which of the two the
/// whole frame would show is then not known, and the caller draws the frame whole.
pub fn relabel_hidden(
    cam: &FrameCamera,
    dropped: &[Dropped],
    size: usize,
    background: u8,
    labels: &mut [u8],
    depth_m: &mut [f32],
) -> Option<usize> {
    let mut changed = 0;
    // A point above every dropped shape's top (the camera is above them all, `drop_background`)
    // is seen along a segment that stays above them: most pixels end at this test.
    let top = dropped
        .iter()
        .map(|s| match *s {
            Dropped::Box { pos, mat, size } => {
                pos[2] + (0..3).map(|k| (mat[6 + k] * size[k]).abs()).sum::<f64>()
            }
            Dropped::Plane { pos, .. } => pos[2],
        })
        .fold(f64::NEG_INFINITY, f64::max);
    for row in 0..size {
        // GL's window y grows upward; the frame's rows run top-down.
        let y = cam.half * (2.0 * ((size - 1 - row) as f64 + 0.5) / size as f64 - 1.0);
        for col in 0..size {
            let i = row * size + col;
            let d = depth_m[i] as f64;
            if labels[i] == background || d <= 0.0 {
                continue;
            }
            // The ray is followed a tie's width past the pixel's depth.
            let reach = d * (1.0 + DEPTH_TIE);
            let x = cam.centre + cam.half * (2.0 * (col as f64 + 0.5) / size as f64 - 1.0);
            let dir_z = cam.forward[2] + (x * cam.right[2] + y * cam.up[2]) / cam.near;
            if cam.pos[2] + reach * dir_z > top {
                continue;
            }
            // The ray through the pixel centre, scaled so its forward component is 1.
            let dir: [f64; 3] = std::array::from_fn(|k| {
                cam.forward[k] + (x * cam.right[k] + y * cam.up[k]) / cam.near
            });
            let end: [f64; 3] = std::array::from_fn(|k| cam.pos[k] + reach * dir[k]);
            // The camera-axis depth at which the ray enters each shape.
            let hit = dropped.iter().filter_map(|s| match *s {
                Dropped::Box { pos, mat, size } => {
                    box_entry(cam.pos, end, pos, mat, size).map(|t| t * reach)
                }
                Dropped::Plane { pos, half } => {
                    if dir_z >= 0.0 {
                        return None;
                    }
                    let h = (pos[2] - cam.pos[2]) / dir_z;
                    let at: [f64; 3] = std::array::from_fn(|k| cam.pos[k] + h * dir[k]);
                    let inside =
                        (0..2).all(|k| half[k] <= 0.0 || (at[k] - pos[k]).abs() <= half[k]);
                    (inside && h < reach).then_some(h)
                }
            });
            let Some(h) = hit.filter(|h| *h >= cam.near).reduce(f64::min) else {
                continue;
            };
            if h > d * (1.0 - DEPTH_TIE) {
                return None;
            }
            labels[i] = background;
            depth_m[i] = h as f32;
            changed += 1;
        }
    }
    Some(changed)
}
