//! Writes the MJCF of one scene: the project's Panda (assets/mjcf/panda.xml), the table and
//! the placed objects. Owns names and geom groups that other modules look up; knows nothing
//! of sampling or episode rules.

use std::fmt::Write;
use std::path::Path;

use crate::config::EnvConfig;
use crate::hand::{CAMERA_POS_IN_HAND_M, CAMERA_TILT_DEG};
use crate::objects::{ObjectModel, Shape};

const PANDA_TEMPLATE: &str = include_str!("../../../assets/mjcf/panda.xml");
const VISUAL_LINKS: [&str; 9] = [
    "link0", "link1", "link2", "link3", "link4", "link5", "link6", "link7", "hand",
];

/// Table top height (world z of its upper face) and its half extents.
pub const TABLE_TOP_Z_M: f64 = 0.0;
pub const TABLE_CENTER_XY_M: [f64; 2] = [0.5, 0.0];
pub const TABLE_HALF_XY_M: [f64; 2] = [0.5, 0.6];

/// Body name of object `i` of a scene (0 is the target).
pub fn object_body_name(i: usize) -> String {
    format!("object{i}")
}

/// One object where a scene puts it.
#[derive(Clone, Debug)]
pub struct PlacedObject {
    pub model: ObjectModel,
    pub pos_m: [f64; 3],
    /// (w, x, y, z)
    pub quat: [f64; 4],
}

fn section<'a>(text: &'a str, tag: &str) -> &'a str {
    let open = format!("<{tag}>");
    let close = format!("</{tag}>");
    let start = text.find(&open).expect("template section") + open.len();
    let end = text.rfind(&close).expect("template section end");
    &text[start..end]
}

/// MuJoCo camera orientation in the hand frame: MuJoCo cameras look along their -z, so the
/// camera is flipped about x, then tilted about the hand's y axis.
fn camera_quat() -> [f64; 4] {
    let half = -CAMERA_TILT_DEG.to_radians() / 2.0;
    // q_tilt (about y) * q_flip (180 deg about x)
    let (w1, y1) = (half.cos(), half.sin());
    [0.0, w1, 0.0, -y1]
}

/// The Panda's MJCF sections with mesh paths and camera filled in.
fn panda_sections(deps_dir: &Path, cfg: &EnvConfig) -> (String, String, String, String, String) {
    let panda_dir = deps_dir.join("assets/panda");
    let mut text = PANDA_TEMPLATE.replace("@PANDA@", &panda_dir.display().to_string());
    let q = camera_quat();
    text = text
        .replace(
            "@CAM_POS@",
            &format!(
                "{} {} {}",
                CAMERA_POS_IN_HAND_M[0], CAMERA_POS_IN_HAND_M[1], CAMERA_POS_IN_HAND_M[2]
            ),
        )
        .replace(
            "@CAM_QUAT@",
            &format!("{:.9} {:.9} {:.9} {:.9}", q[0], q[1], q[2], q[3]),
        );
    let mut assets = String::new();
    for link in VISUAL_LINKS {
        let placeholder = format!("@VIS_{link}@");
        if cfg.visual_meshes {
            let _ = writeln!(
                assets,
                r#"<mesh name="{link}_vis" file="{}/visual/{link}.stl"/>"#,
                panda_dir.display()
            );
            text = text.replace(
                &placeholder,
                &format!(r#"<geom class="panda_visual" mesh="{link}_vis"/>"#),
            );
        } else {
            text = text.replace(&placeholder, "");
        }
    }
    if cfg.visual_meshes {
        let _ = writeln!(
            assets,
            r#"<mesh name="finger_vis" file="{}/collision/finger.stl"/>"#,
            panda_dir.display()
        );
        text = text.replace(
            "@VIS_finger@",
            r#"<geom class="panda_visual" mesh="finger_vis"/>"#,
        );
    } else {
        text = text.replace("@VIS_finger@", "");
    }
    text = text.replace("@VISUAL_ASSETS@", &assets);
    (
        section(&text, "asset").to_string(),
        section(&text, "default").to_string(),
        section(&text, "worldbody").to_string(),
        section(&text, "equality").to_string(),
        section(&text, "actuator").to_string(),
    )
}

/// The whole scene as MJCF text.
pub fn scene_xml(cfg: &EnvConfig, deps_dir: &Path, objects: &[PlacedObject]) -> String {
    let (panda_assets, panda_defaults, panda_body, panda_equality, panda_actuators) =
        panda_sections(deps_dir, cfg);
    let mut assets = panda_assets;
    let mut bodies = String::new();
    for (i, obj) in objects.iter().enumerate() {
        let name = object_body_name(i);
        let [r, g, b, a] = obj.model.rgba;
        let common = format!(
            r#"group="1" rgba="{r} {g} {b} {a}" density="{}" friction="1.0 0.01 0.001" condim="4" solref="0.004 1""#,
            obj.model.density_kg_m3
        );
        let geom = match &obj.model.shape {
            Shape::Box { half_m: h } => format!(
                r#"<geom type="box" size="{} {} {}" {common}/>"#,
                h[0], h[1], h[2]
            ),
            Shape::Cylinder {
                radius_m,
                half_height_m,
            } => {
                format!(r#"<geom type="cylinder" size="{radius_m} {half_height_m}" {common}/>"#)
            }
            Shape::Capsule {
                radius_m,
                half_length_m,
            } => format!(
                r#"<geom type="capsule" size="{radius_m} {half_length_m}" quat="0.70710678 0 0.70710678 0" {common}/>"#
            ),
            Shape::Ellipsoid { radii_m: r } => format!(
                r#"<geom type="ellipsoid" size="{} {} {}" {common}/>"#,
                r[0], r[1], r[2]
            ),
            Shape::Hull { points_m } => {
                let verts: Vec<String> = points_m
                    .iter()
                    .map(|p| format!("{:.6} {:.6} {:.6}", p[0], p[1], p[2]))
                    .collect();
                let _ = writeln!(
                    assets,
                    r#"<mesh name="{name}_mesh" vertex="{}"/>"#,
                    verts.join(" ")
                );
                format!(r#"<geom type="mesh" mesh="{name}_mesh" {common}/>"#)
            }
            Shape::Mesh { file, scale } => {
                let _ = writeln!(
                    assets,
                    r#"<mesh name="{name}_mesh" file="{}" scale="{} {} {}"/>"#,
                    file.display(),
                    scale[0],
                    scale[1],
                    scale[2]
                );
                format!(r#"<geom type="mesh" mesh="{name}_mesh" {common}/>"#)
            }
        };
        let [x, y, z] = obj.pos_m;
        let [qw, qx, qy, qz] = obj.quat;
        let _ = writeln!(
            bodies,
            r#"<body name="{name}" pos="{x:.6} {y:.6} {z:.6}" quat="{qw:.9} {qx:.9} {qy:.9} {qz:.9}"><freejoint/>{geom}</body>"#
        );
    }
    let size = cfg.image_size;
    let [tx, ty] = TABLE_CENTER_XY_M;
    let [hx, hy] = TABLE_HALF_XY_M;
    let tz = TABLE_TOP_Z_M - 0.025;
    format!(
        r#"<mujoco model="hcg_scene">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{dt}" integrator="implicitfast" cone="elliptic" impratio="2"/>
  <size memory="24M"/>
  <statistic extent="1" center="0.4 0 0.2"/>
  <visual>
    <global offwidth="{size}" offheight="{size}"/>
    <map znear="{near}" zfar="{far}"/>
    <quality shadowsize="0" offsamples="0"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.55 0.55 0.55" specular="0.1 0.1 0.1"/>
  </visual>
  <asset>
{assets}
  </asset>
  <default>
{panda_defaults}
  </default>
  <worldbody>
    <!-- The floor's third size is its rendering grid: 0.5 m (144 quads) instead of 0.1 m (3600)
         saves llvmpipe ~0.3 ms a frame; physics ignores it (tests/frames.rs bounds the effect). -->
    <geom name="floor" type="plane" pos="0 0 -0.75" size="3 3 0.5" rgba="0.35 0.35 0.38 1" group="1"/>
    <camera name="overview" pos="1.25 -0.75 0.75" xyaxes="0.684 0.73 0 -0.372 0.349 0.863" fovy="55"/>
    <body name="table" pos="{tx} {ty} {tz}">
      <geom name="table_top" type="box" size="{hx} {hy} 0.025" rgba="0.62 0.5 0.38 1" group="1" friction="0.8 0.01 0.001"/>
    </body>
{panda_body}
{bodies}
  </worldbody>
  <contact>
    <exclude body1="link0" body2="table"/>
    <exclude body1="link1" body2="table"/>
  </contact>
  <equality>
{panda_equality}
  </equality>
  <actuator>
{panda_actuators}
  </actuator>
</mujoco>
"#,
        dt = cfg.timestep_s,
        near = cfg.near_m,
        far = cfg.far_m,
    )
}
