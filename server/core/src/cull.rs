//! Which geoms of an updated scene the depth + labels pass may leave out without changing a
//! single pixel: geoms wholly outside the view frustum, and planes (the floor) that an opaque
//! box top (the table) hides from every ray of the view; and, for frames that feed only the
//! cloud, the background boxes and planes themselves (`drop_background`), with the foreground
//! pixels they would have hidden relabelled afterwards (`relabel_hidden`). Works on MuJoCo's
//! `mjvScene` between `mjv_updateScene` and `mjr_render`; knows which geoms are background
//! only from the labels it is given, and nothing of the scene's layout.

use mujoco_rs::mujoco_c::{mjtGeom, mjtObj, mjv_averageCamera, mjvGLCamera, mjvGeom, mjvScene};

type V3 = [f32; 3];

fn dot(a: V3, b: V3) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn normalize(v: V3) -> V3 {
    let n = dot(v, v).sqrt();
    [v[0] / n, v[1] / n, v[2] / n]
}

/// The scene camera's orthonormal-ish basis (right, up, forward) and its frustum extents on the
/// near plane, bounded by the largest half extent (mjr_render takes the width from the
/// viewport's aspect when the camera leaves it 0; views are square here). None for an
/// orthographic or degenerate camera, which the culls then leave alone.
struct View {
    pos: V3,
    right: V3,
    up: V3,
    forward: V3,
    near: f32,
    far: f32,
    x: [f32; 2],
    y: [f32; 2],
}

impl View {
    /// The view `mjr_render` draws a mono frame from: the average of the scene's two eye
    /// cameras, which `mjv_updateScene` sets half the camera's interpupillary distance (3.4 cm
    /// by default) left and right of the camera itself.
    fn of(scene: &mjvScene) -> Option<Self> {
        // SAFETY: both point to initialized cameras of the scene; the call only reads them.
        let cam = unsafe { mjv_averageCamera(&scene.camera[0], &scene.camera[1]) };
        Self::of_camera(&cam)
    }

    fn of_camera(cam: &mjvGLCamera) -> Option<Self> {
        if cam.orthographic != 0 || cam.frustum_near <= 0.0 {
            return None;
        }
        let (f, up) = (cam.forward, cam.up);
        let right = [
            f[1] * up[2] - f[2] * up[1],
            f[2] * up[0] - f[0] * up[2],
            f[0] * up[1] - f[1] * up[0],
        ];
        let half = cam
            .frustum_width
            .abs()
            .max(cam.frustum_bottom.abs())
            .max(cam.frustum_top.abs());
        Some(Self {
            pos: cam.pos,
            right,
            up,
            forward: f,
            near: cam.frustum_near,
            far: cam.frustum_far,
            x: [cam.frustum_center - half, cam.frustum_center + half],
            y: [cam.frustum_bottom.min(-half), cam.frustum_top.max(half)],
        })
    }

    /// World directions of the four corner rays, through the near-plane rectangle grown by 2%
    /// so that every pixel's ray lies strictly inside their cone.
    fn corner_rays(&self) -> [V3; 4] {
        let grow = 1.02;
        let ray = |x: f32, y: f32| -> V3 {
            std::array::from_fn(|k| {
                self.near * self.forward[k] + grow * (x * self.right[k] + y * self.up[k])
            })
        };
        [
            ray(self.x[0], self.y[0]),
            ray(self.x[1], self.y[0]),
            ray(self.x[1], self.y[1]),
            ray(self.x[0], self.y[1]),
        ]
    }
}

/// Keeps the scene geoms for which `keep` holds, in order.
fn retain(scene: &mut mjvScene, mut keep: impl FnMut(&mjvGeom) -> bool) {
    let mut kept = 0usize;
    for i in 0..scene.ngeom as usize {
        // SAFETY: i < ngeom <= maxgeom, geoms points to maxgeom entries.
        let g = unsafe { &*scene.geoms.add(i) };
        if keep(g) {
            if kept != i {
                // SAFETY: kept < i < ngeom, distinct entries of the geoms array.
                unsafe {
                    std::ptr::copy_nonoverlapping(scene.geoms.add(i), scene.geoms.add(kept), 1)
                };
            }
            kept += 1;
        }
    }
    scene.ngeom = kept as i32;
}

/// Removes from the scene every model geom whose bounding sphere lies wholly outside the
/// camera's view frustum (behind a side, the near or the far plane, with a margin), keeping the
/// order of the rest. GL would clip all of such a geom's triangles anyway, so no pixel changes;
/// what is saved is the vertex work, clipping and binning of the arm links behind the camera
/// and of objects out of view. Planes (infinite) and decor are kept.
pub fn cull_outside_frustum(scene: &mut mjvScene, geom_rbound: &[f32]) {
    let Some(view) = View::of(scene) else {
        return;
    };
    let near = view.near;
    // Inward side planes through the eye, (x, y, z) in (right, up, forward) coordinates.
    let planes = [
        normalize([-near, 0.0, view.x[1]]),
        normalize([near, 0.0, -view.x[0]]),
        normalize([0.0, -near, view.y[1]]),
        normalize([0.0, near, -view.y[0]]),
    ];
    retain(scene, |g| {
        let rbound = (g.objtype == mjtObj::mjOBJ_GEOM as i32
            && g.type_ != mjtGeom::mjGEOM_PLANE as i32)
            .then(|| geom_rbound.get(g.objid as usize).copied())
            .flatten()
            .filter(|r| r.is_finite() && *r > 0.0);
        rbound.is_none_or(|r| {
            let r = 1.05 * r + 0.01;
            let v = sub(g.pos, view.pos);
            let p = [dot(v, view.right), dot(v, view.up), dot(v, view.forward)];
            p[2] + r >= near && p[2] - r <= view.far && planes.iter().all(|n| dot(*n, p) >= -r)
        })
    });
}

/// Removes every upward-facing plane (the floor) that lies below the top face of an opaque box
/// in the scene (the table) which covers the whole view: each corner ray of the frustum goes
/// down and meets the top face's plane inside the face (shrunk by a margin) and beyond the
/// near plane. The rays of all pixels lie in the cone of the corner rays, and a cone's rays
/// meet a plane in the convex hull of its corner rays' points (camera depth is affine on the
/// plane, so its least value is at a corner too); so every pixel's ray reaches the box top,
/// unclipped, before it could reach the plane below, and the plane's fragments would all fail
/// the depth test: no pixel changes. The table hides the floor in most frames of an episode,
/// and rasterizing the hidden floor cost about a sixth of the depth + labels frame.
pub fn cull_hidden_planes(scene: &mut mjvScene) {
    let Some(view) = View::of(scene) else {
        return;
    };
    let rays = view.corner_rays();
    let covers_view = |b: &mjvGeom| -> Option<f32> {
        // Box axes are the columns of its row-major rotation; the top face's normal must be
        // world up.
        let (ax, ay, az) = (
            [b.mat[0], b.mat[3], b.mat[6]],
            [b.mat[1], b.mat[4], b.mat[7]],
            [b.mat[2], b.mat[5], b.mat[8]],
        );
        if b.type_ != mjtGeom::mjGEOM_BOX as i32 || b.segid < 0 || az[2] < 0.999_999 {
            return None;
        }
        let top: V3 = std::array::from_fn(|k| b.pos[k] + b.size[2] * az[k]);
        let height = view.pos[2] - top[2];
        if height <= 0.0 {
            return None;
        }
        let margin = 1e-3;
        let inside = rays.iter().all(|d| {
            if d[2] >= -1e-6 {
                return false; // level or upward: may miss the face
            }
            // Where the ray meets the top face's plane (z only, the face is level).
            let t = height / -d[2];
            let hit: V3 = std::array::from_fn(|k| view.pos[k] + t * d[k]);
            let r = sub(hit, top);
            let depth = dot(sub(hit, view.pos), view.forward);
            dot(r, ax).abs() <= b.size[0] - margin
                && dot(r, ay).abs() <= b.size[1] - margin
                && depth >= 1.01 * view.near
        });
        inside.then_some(top[2])
    };
    // The highest box top that covers the view, if any.
    let mut cover_z: Option<f32> = None;
    for i in 0..scene.ngeom as usize {
        // SAFETY: i < ngeom <= maxgeom.
        let g = unsafe { &*scene.geoms.add(i) };
        if let Some(z) = covers_view(g) {
            cover_z = Some(cover_z.map_or(z, |c| c.max(z)));
        }
    }
    let Some(cover_z) = cover_z else {
        return;
    };
    retain(scene, |g| {
        let hidden = g.type_ == mjtGeom::mjGEOM_PLANE as i32
            && g.mat[8] >= 0.999_999
            && g.pos[2] < cover_z - 1e-3;
        !hidden
    });
}

/// Lowest world z of a box geom (its half sizes along the rows of its rotation).
fn box_bottom_z(b: &mjvGeom) -> f32 {
    let reach =
        b.size[0] * b.mat[6].abs() + b.size[1] * b.mat[7].abs() + b.size[2] * b.mat[8].abs();
    b.pos[2] - reach
}

/// Moves each upward-facing plane (the floor) past the run of boxes right after it in the
/// scene that lie wholly above it (the table), more than 1 cm: GL then rasterizes the box
/// first and the plane's fragments behind it fail the early depth test instead of being
/// written and overwritten. Only the order of the plane and those boxes changes, and a plane
/// and a box 1 cm above it never meet at a depth, so no depth test can resolve differently:
/// no pixel changes. About 0.05 ms a frame where the floor is in view.
pub fn draw_planes_after_boxes_above(scene: &mut mjvScene) {
    let n = scene.ngeom as usize;
    let mut i = 0;
    while i < n {
        // SAFETY: i < ngeom <= maxgeom.
        let p = unsafe { &*scene.geoms.add(i) };
        let is_floor = p.type_ == mjtGeom::mjGEOM_PLANE as i32 && p.mat[8] >= 0.999_999;
        if !is_floor {
            i += 1;
            continue;
        }
        let z = p.pos[2];
        let mut end = i + 1;
        while end < n {
            // SAFETY: end < ngeom.
            let b = unsafe { &*scene.geoms.add(end) };
            if b.type_ != mjtGeom::mjGEOM_BOX as i32 || box_bottom_z(b) <= z + 0.01 {
                break;
            }
            end += 1;
        }
        if end > i + 1 {
            // SAFETY: i < end <= ngeom: rotate the plane from i to end - 1 within the array.
            let run = unsafe { std::slice::from_raw_parts_mut(scene.geoms.add(i), end - i) };
            run.rotate_left(1);
        }
        i = end;
    }
}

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

#[cfg(test)]
mod tests {
    use super::*;

    /// A floor, a 1 m x 1.2 m table top at z = 0 and a camera at `cam_pos` looking straight
    /// down (90 degree view, near 0.035 m).
    fn scene_with(cam_pos: V3, geoms: &mut Vec<mjvGeom>) -> mjvScene {
        // SAFETY: mjvScene and mjvGeom are plain C structs of numbers and pointers, for which
        // all-zero bytes are valid values.
        let mut floor: mjvGeom = unsafe { std::mem::zeroed() };
        floor.type_ = mjtGeom::mjGEOM_PLANE as i32;
        floor.pos = [0.0, 0.0, -0.75];
        floor.mat = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
        floor.size = [3.0, 3.0, 0.5];
        let mut table: mjvGeom = unsafe { std::mem::zeroed() };
        table.type_ = mjtGeom::mjGEOM_BOX as i32;
        table.pos = [0.5, 0.0, -0.025];
        table.mat = floor.mat;
        table.size = [0.5, 0.6, 0.025];
        table.segid = 1;
        *geoms = vec![floor, table];
        let mut scene: mjvScene = unsafe { std::mem::zeroed() };
        scene.geoms = geoms.as_mut_ptr();
        scene.ngeom = 2;
        scene.maxgeom = 2;
        // The two eyes, as mjv_updateScene sets them: 3.4 cm either side along the camera's
        // right, which is -y here.
        for (cam, side) in scene.camera.iter_mut().zip([-1.0f32, 1.0]) {
            cam.pos = [cam_pos[0], cam_pos[1] - side * 0.034, cam_pos[2]];
            cam.forward = [0.0, 0.0, -1.0];
            cam.up = [1.0, 0.0, 0.0];
            cam.frustum_near = 0.035;
            cam.frustum_far = 2.0;
            cam.frustum_bottom = -0.035;
            cam.frustum_top = 0.035;
        }
        scene
    }

    #[test]
    fn frustum_is_the_mono_view_between_the_eyes() {
        // A 1 cm sphere on the table 0.30 m to the side of a camera 0.30 m above it: at the
        // edge of the 90 degree view from between the eyes, so drawn, and 2.4 cm beyond the
        // margin of the left eye's view.
        let mut geoms = Vec::new();
        let mut scene = scene_with([0.5, 0.0, 0.3], &mut geoms);
        // SAFETY: see scene_with.
        let mut ball: mjvGeom = unsafe { std::mem::zeroed() };
        ball.type_ = mjtGeom::mjGEOM_SPHERE as i32;
        ball.objtype = mjtObj::mjOBJ_GEOM as i32;
        ball.objid = 0;
        ball.pos = [0.5, -0.30, 0.0];
        ball.mat = geoms[0].mat;
        geoms.push(ball.clone());
        scene.geoms = geoms.as_mut_ptr();
        scene.ngeom = 3;
        scene.maxgeom = 3;
        cull_outside_frustum(&mut scene, &[0.01]);
        assert_eq!(scene.ngeom, 3, "a geom at the view's edge was culled");
        // Twice as far out it is wholly outside: culled.
        geoms.truncate(2);
        geoms.push(ball);
        geoms[2].pos[1] = -0.60;
        scene.geoms = geoms.as_mut_ptr();
        scene.ngeom = 3;
        cull_outside_frustum(&mut scene, &[0.01]);
        assert_eq!(scene.ngeom, 2);
    }

    fn types(scene: &mjvScene) -> Vec<i32> {
        // SAFETY: ngeom entries of the test's own array.
        (0..scene.ngeom as usize)
            .map(|i| unsafe { (*scene.geoms.add(i)).type_ })
            .collect()
    }

    #[test]
    fn floor_is_culled_only_when_the_table_covers_the_view() {
        let mut geoms = Vec::new();
        // 0.3 m above the table centre: the view's footprint is 0.6 m wide, inside the top.
        let mut scene = scene_with([0.5, 0.0, 0.3], &mut geoms);
        cull_hidden_planes(&mut scene);
        assert_eq!(types(&scene), vec![mjtGeom::mjGEOM_BOX as i32]);
        // Near the table's edge the floor shows beyond it: kept.
        let mut scene = scene_with([0.9, 0.0, 0.3], &mut geoms);
        cull_hidden_planes(&mut scene);
        assert_eq!(scene.ngeom, 2);
        // Too high: the footprint passes the edges.
        let mut scene = scene_with([0.5, 0.0, 0.7], &mut geoms);
        cull_hidden_planes(&mut scene);
        assert_eq!(scene.ngeom, 2);
        // Closer to the top than the near plane (along the corner rays): kept.
        let mut scene = scene_with([0.5, 0.0, 0.02], &mut geoms);
        cull_hidden_planes(&mut scene);
        assert_eq!(scene.ngeom, 2);
    }

    #[test]
    fn floor_is_drawn_right_after_the_boxes_above_it() {
        let mut geoms = Vec::new();
        let mut scene = scene_with([0.9, 0.0, 0.3], &mut geoms);
        draw_planes_after_boxes_above(&mut scene);
        assert_eq!(
            types(&scene),
            vec![mjtGeom::mjGEOM_BOX as i32, mjtGeom::mjGEOM_PLANE as i32]
        );
        // A box reaching down to the floor could tie with it on depth: order kept.
        let mut scene = scene_with([0.9, 0.0, 0.3], &mut geoms);
        // SAFETY: entry 1 of the test's own array.
        unsafe { (*scene.geoms.add(1)).size[2] = 0.75 };
        draw_planes_after_boxes_above(&mut scene);
        assert_eq!(
            types(&scene),
            vec![mjtGeom::mjGEOM_PLANE as i32, mjtGeom::mjGEOM_BOX as i32]
        );
    }
}
