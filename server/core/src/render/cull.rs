//! Which geoms of an updated scene the depth + labels pass may leave out without changing a
//! single pixel: geoms wholly outside the view frustum, and planes (the floor) that an opaque
//! box top (the table) hides from every ray of the view; and the scene's view (`View`) and
//! in-place filter (`retain`) that the cloud-only pass (`cloud_only`) shares. Works on MuJoCo's
//! `mjvScene` between `mjv_updateScene` and `mjr_render`; knows nothing of the scene's layout.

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
pub(super) struct View {
    pub(super) pos: V3,
    pub(super) right: V3,
    pub(super) up: V3,
    pub(super) forward: V3,
    pub(super) near: f32,
    pub(super) far: f32,
    pub(super) x: [f32; 2],
    pub(super) y: [f32; 2],
}

impl View {
    /// The view `mjr_render` draws a mono frame from: the average of the scene's two eye
    /// cameras, which `mjv_updateScene` sets half the camera's interpupillary distance (3.4 cm
    /// by default) left and right of the camera itself.
    pub(super) fn of(scene: &mjvScene) -> Option<Self> {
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
pub(super) fn retain(scene: &mut mjvScene, mut keep: impl FnMut(&mjvGeom) -> bool) {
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
