//! The scene's collision geometry as parry shapes, for the expert: signed distances from points
//! (on the arm) to each object and to the table, and overlap tests of the open gripper. Shapes
//! match what MuJoCo collides: primitives as they are, meshes and hulls as convex hulls (MuJoCo
//! collides a mesh through its convex hull too), ellipsoids as a dense hull.

use nalgebra::{Isometry3, Point3, UnitQuaternion, Vector3};
use parry3d_f64::math::{Pose, Rotation, Vector};
use parry3d_f64::shape::{ConvexPolyhedron, Cuboid, SharedShape};

use crate::error::CoreError;
use crate::hand::{FINGER_HALF_M, PALM_CENTRE_Z_M, PALM_HALF_M, open_finger_centre};
use crate::objects::{ObjectModel, Shape, stl_vertices};

pub fn to_pose(iso: &Isometry3<f64>) -> Pose {
    let t = iso.translation.vector;
    let q = iso.rotation.quaternion();
    Pose::from_parts(
        Vector::new(t.x, t.y, t.z),
        Rotation::from_xyzw(q.i, q.j, q.k, q.w),
    )
}

pub fn vec(p: &Vector3<f64>) -> Vector {
    Vector::new(p.x, p.y, p.z)
}

pub fn from_vec(v: Vector) -> Vector3<f64> {
    Vector3::new(v.x, v.y, v.z)
}

/// An object's collision shape and where it sits in its own body frame.
#[derive(Clone)]
pub struct ObjectShape {
    pub shape: SharedShape,
    /// Body frame from shape frame (parry's cylinders run along y, MuJoCo's along z).
    pub body_from_shape: Isometry3<f64>,
}

impl ObjectShape {
    pub fn new(model: &ObjectModel) -> Result<Self, CoreError> {
        let hull = |points: Vec<Vector>, what: &str| {
            ConvexPolyhedron::from_convex_hull(&points)
                .map(SharedShape::new)
                .ok_or_else(|| CoreError::Config {
                    field: "object",
                    value: model.name.clone(),
                    reason: format!("degenerate {what}: no convex hull"),
                })
        };
        let none = Isometry3::identity();
        Ok(match &model.shape {
            Shape::Box { half_m: h } => Self {
                shape: SharedShape::cuboid(h[0], h[1], h[2]),
                body_from_shape: none,
            },
            Shape::Cylinder {
                radius_m,
                half_height_m,
            } => Self {
                shape: SharedShape::cylinder(*half_height_m, *radius_m),
                body_from_shape: Isometry3::from_parts(
                    Default::default(),
                    UnitQuaternion::from_axis_angle(
                        &Vector3::x_axis(),
                        std::f64::consts::FRAC_PI_2,
                    ),
                ),
            },
            Shape::Capsule {
                radius_m,
                half_length_m,
            } => Self {
                shape: SharedShape::capsule_x(*half_length_m, *radius_m),
                body_from_shape: none,
            },
            Shape::Ellipsoid { radii_m: r } => {
                let mut points = Vec::new();
                for i in 0..=12 {
                    let theta = std::f64::consts::PI * i as f64 / 12.0;
                    for j in 0..24 {
                        let phi = std::f64::consts::TAU * j as f64 / 24.0;
                        points.push(Vector::new(
                            r[0] * theta.sin() * phi.cos(),
                            r[1] * theta.sin() * phi.sin(),
                            r[2] * theta.cos(),
                        ));
                    }
                }
                Self {
                    shape: hull(points, "ellipsoid")?,
                    body_from_shape: none,
                }
            }
            Shape::Hull { points_m } => Self {
                shape: hull(
                    points_m
                        .iter()
                        .map(|p| Vector::new(p[0], p[1], p[2]))
                        .collect(),
                    "hull",
                )?,
                body_from_shape: none,
            },
            Shape::Mesh { file, scale } => {
                let points = stl_vertices(file)?
                    .into_iter()
                    .map(|p| Vector::new(p[0] * scale[0], p[1] * scale[1], p[2] * scale[2]))
                    .collect();
                Self {
                    shape: hull(points, "mesh")?,
                    body_from_shape: none,
                }
            }
        })
    }
}

/// One object of the scene, placed.
#[derive(Clone)]
pub struct PlacedShape {
    pub name: String,
    pub is_target: bool,
    pub shape: SharedShape,
    /// World from shape frame, as parry wants it.
    pub pose: Pose,
    pub world_from_object: Isometry3<f64>,
}

/// Signed distance (negative inside) from `p` to a placed shape, and the unit direction that
/// increases it.
pub fn signed_distance(obj: &PlacedShape, p: &Vector3<f64>) -> (f64, Vector3<f64>) {
    let q = vec(p);
    let proj = obj.shape.project_point(&obj.pose, q, false);
    let delta = from_vec(q - proj.point);
    let d = delta.norm();
    if d < 1e-12 {
        return (0.0, Vector3::z());
    }
    if proj.is_inside {
        (-d, -delta / d)
    } else {
        (d, delta / d)
    }
}

/// The scene as the expert sees it: objects where they are now, and the table top at z = 0.
#[derive(Clone)]
pub struct SceneGeometry {
    pub objects: Vec<PlacedShape>,
}

impl SceneGeometry {
    pub fn target(&self) -> Option<&PlacedShape> {
        self.objects.iter().find(|o| o.is_target)
    }

    pub fn obstacles(&self) -> impl Iterator<Item = &PlacedShape> {
        self.objects.iter().filter(|o| !o.is_target)
    }
}

/// The open Panda gripper as boxes in the hand frame: palm and the two fingers (pads included).
/// Slightly larger than the collision geoms, so a grasp that passes keeps a margin.
pub fn gripper_boxes(margin_m: f64) -> Vec<(Cuboid, Isometry3<f64>)> {
    let m = margin_m;
    let at = |x: f64, y: f64, z: f64| Isometry3::translation(x, y, z);
    let (palm, f) = (PALM_HALF_M, FINGER_HALF_M);
    let finger = || Cuboid::new(Vector::new(f[0] + m, f[1] + m, f[2] + m));
    let (plus_y, minus_y) = (open_finger_centre(1.0), open_finger_centre(-1.0));
    vec![
        // Palm: the hand body between the finger roots and the flange.
        (
            Cuboid::new(Vector::new(palm[0] + m, palm[1] + m, palm[2] + m)),
            at(0.0, 0.0, PALM_CENTRE_Z_M),
        ),
        // The open fingers, pad and finger body each (`hand`): y 0.04-0.07 m and z
        // 0.0584-0.113 m from the hand origin.
        (finger(), at(plus_y[0], plus_y[1], plus_y[2])),
        (finger(), at(minus_y[0], minus_y[1], minus_y[2])),
    ]
}

/// Does the open gripper at `world_from_hand` overlap `obj`?
pub fn gripper_hits(world_from_hand: &Isometry3<f64>, obj: &PlacedShape, margin_m: f64) -> bool {
    gripper_boxes(margin_m).iter().any(|(b, hand_from_box)| {
        let pose = to_pose(&(world_from_hand * hand_from_box));
        parry3d_f64::query::intersection_test(&pose, b, &obj.pose, obj.shape.as_ref())
            .map(|r| r.intersecting)
            .unwrap_or(true)
    })
}

/// Lowest z of the open gripper's boxes at `world_from_hand` (the table top is z = 0).
pub fn gripper_lowest_z(world_from_hand: &Isometry3<f64>, margin_m: f64) -> f64 {
    let mut lowest = f64::INFINITY;
    for (b, hand_from_box) in gripper_boxes(margin_m) {
        let h = b.half_extents;
        for corner in 0..8 {
            let local = Point3::new(
                if corner & 1 == 0 { -h.x } else { h.x },
                if corner & 2 == 0 { -h.y } else { h.y },
                if corner & 4 == 0 { -h.z } else { h.z },
            );
            lowest = lowest.min((world_from_hand * hand_from_box * local).z);
        }
    }
    lowest
}
