//! Object sets: what can stand on the table, each set with a train/test split.
//!
//! Owns the shapes and sizes of objects; knows nothing of placement or MuJoCo.
//! `procedural`: boxes, cylinders, capsules, ellipsoids and random convex hulls drawn from a
//! fixed catalogue seed (100 objects: 80 train, 20 test), sized so that their narrow horizontal
//! side fits the Panda's 8 cm opening. The train objects split again into fit (the first 64:
//! what protocol 2.0 trains on) and validation (the last 16: held out for tuning decisions). `household`: real meshes from a pinned registry package
//! (bottle, bread, can, cereal, lemon, milk), held out from training by default.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::CoreError;
use crate::rng::Rng;

/// Which family of objects a scene draws from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ObjectSet {
    Procedural,
    Household,
}

/// Which part of a set.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Split {
    Train,
    Test,
    /// Every object of the set.
    All,
    /// Train objects held out for validation (procedural only: the last
    /// `PROCEDURAL_VALIDATION` of the train objects; the household set has none).
    Validation,
    /// The train objects less the validation ones (household: its train split).
    Fit,
}

/// Geometry of one object, in its own body frame (z up when resting).
#[derive(Clone, Debug, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Shape {
    Box {
        half_m: [f64; 3],
    },
    Cylinder {
        radius_m: f64,
        half_height_m: f64,
    },
    /// Lying on its side: the axis is the body's x axis.
    Capsule {
        radius_m: f64,
        half_length_m: f64,
    },
    Ellipsoid {
        radii_m: [f64; 3],
    },
    /// Convex hull of these points (MuJoCo computes the hull).
    Hull {
        points_m: Vec<[f64; 3]>,
    },
    Mesh {
        file: PathBuf,
        scale: [f64; 3],
    },
}

/// One object model of a set.
#[derive(Clone, Debug, Serialize)]
pub struct ObjectModel {
    pub name: String,
    pub shape: Shape,
    pub rgba: [f32; 4],
    pub density_kg_m3: f64,
    /// Axis-aligned bounds in the body frame: (min, max).
    pub bounds_m: ([f64; 3], [f64; 3]),
}

impl ObjectModel {
    /// Height of the body origin above the table when the object rests upright.
    pub fn rest_height_m(&self) -> f64 {
        -self.bounds_m.0[2]
    }

    /// Radius of a circle around the origin that covers the footprint.
    pub fn footprint_radius_m(&self) -> f64 {
        let (lo, hi) = self.bounds_m;
        let x = lo[0].abs().max(hi[0].abs());
        let y = lo[1].abs().max(hi[1].abs());
        (x * x + y * y).sqrt()
    }

    /// Yaw (in the body frame) of the narrow horizontal axis: the direction fingers close along.
    pub fn grasp_axis_yaw(&self) -> f64 {
        let (lo, hi) = self.bounds_m;
        if hi[0] - lo[0] <= hi[1] - lo[1] {
            0.0
        } else {
            std::f64::consts::FRAC_PI_2
        }
    }
}

/// Seed of the procedural catalogue: changing it changes every procedural object.
const CATALOGUE_SEED: u64 = 0x4843_475f_6f62_6a73;
const PROCEDURAL_COUNT: usize = 100;
const PROCEDURAL_TRAIN: usize = 80;
/// Of the procedural train objects, the last this many are the validation split.
const PROCEDURAL_VALIDATION: usize = 16;
const HOUSEHOLD: [(&str, [f64; 3], [f32; 4]); 6] = [
    ("can", [1.0, 1.0, 1.0], [0.75, 0.2, 0.2, 1.0]),
    ("cereal", [1.0, 1.0, 1.0], [0.9, 0.75, 0.3, 1.0]),
    ("bread", [0.8, 0.8, 0.8], [0.8, 0.6, 0.35, 1.0]),
    ("bottle", [1.0, 1.0, 1.0], [0.3, 0.6, 0.45, 1.0]),
    ("lemon", [1.5, 1.0, 1.0], [0.95, 0.9, 0.2, 1.0]),
    ("milk", [0.9, 0.9, 0.9], [0.92, 0.92, 0.95, 1.0]),
];
const HOUSEHOLD_TRAIN: usize = 3;

/// The objects of `set` in `split`.
pub fn catalogue(
    set: ObjectSet,
    split: Split,
    deps_dir: &Path,
) -> Result<Vec<ObjectModel>, CoreError> {
    if !has_split(set, split) {
        return Err(no_validation_split(set));
    }
    let all = match set {
        ObjectSet::Procedural => procedural_catalogue(),
        ObjectSet::Household => household_catalogue(deps_dir)?,
    };
    let (train, validation) = match set {
        ObjectSet::Procedural => (PROCEDURAL_TRAIN, PROCEDURAL_VALIDATION),
        ObjectSet::Household => (HOUSEHOLD_TRAIN, 0),
    };
    let fit = train - validation;
    Ok(match split {
        Split::Train => all.into_iter().take(train).collect(),
        Split::Test => all.into_iter().skip(train).collect(),
        Split::All => all,
        Split::Fit => all.into_iter().take(fit).collect(),
        Split::Validation => all.into_iter().take(train).skip(fit).collect(),
    })
}

/// The error for a set without a validation split (the household set: its 3 train meshes are
/// too few to hold any out).
pub fn no_validation_split(set: ObjectSet) -> CoreError {
    CoreError::Config {
        field: "split",
        value: "validation".into(),
        reason: format!(
            "the {} object set has no validation split (only procedural objects do); \
             use fit, train or test",
            match set {
                ObjectSet::Procedural => "procedural",
                ObjectSet::Household => "household",
            }
        ),
    }
}

/// Whether `set` has objects in `split` (the household set has no validation split).
pub fn has_split(set: ObjectSet, split: Split) -> bool {
    !(set == ObjectSet::Household && split == Split::Validation)
}

fn procedural_catalogue() -> Vec<ObjectModel> {
    let mut rng = Rng::new(CATALOGUE_SEED);
    (0..PROCEDURAL_COUNT)
        .map(|i| procedural_object(i, &mut rng))
        .collect()
}

fn procedural_object(index: usize, rng: &mut Rng) -> ObjectModel {
    // The narrow side w fits between the fingers (8 cm) with room to spare.
    let w = rng.uniform(0.025, 0.06);
    let rgba = [
        rng.uniform(0.2, 0.95) as f32,
        rng.uniform(0.2, 0.95) as f32,
        rng.uniform(0.2, 0.95) as f32,
        1.0,
    ];
    let density = rng.uniform(300.0, 900.0);
    let kind = index % 5;
    let (name, shape) = match kind {
        0 => {
            let half = [
                w / 2.0,
                rng.uniform(w, 0.1) / 2.0,
                rng.uniform(0.04, 0.14) / 2.0,
            ];
            ("box", Shape::Box { half_m: half })
        }
        1 => (
            "cylinder",
            Shape::Cylinder {
                radius_m: w / 2.0,
                half_height_m: rng.uniform(0.025, 0.07),
            },
        ),
        2 => (
            "capsule",
            Shape::Capsule {
                radius_m: (w / 2.0).min(0.025),
                half_length_m: rng.uniform(0.02, 0.05),
            },
        ),
        3 => {
            // Resting on its shortest axis, the only stable pose of an ellipsoid.
            let rx = (w / 2.0).max(0.017);
            let r = [
                rx,
                rng.uniform(2.0 * rx, 0.09) / 2.0,
                rx * rng.uniform(0.7, 0.9),
            ];
            ("ellipsoid", Shape::Ellipsoid { radii_m: r })
        }
        _ => {
            let (hx, hy, hz) = (w / 2.0, rng.uniform(w, 0.09) / 2.0, rng.uniform(0.02, 0.06));
            let n = 10 + rng.below(8);
            let mut pts: Vec<[f64; 3]> = (0..n)
                .map(|_| {
                    [
                        rng.uniform(-hx, hx),
                        rng.uniform(-hy, hy),
                        rng.uniform(-hz, hz),
                    ]
                })
                .collect();
            // A flat base (four points on the bottom face) makes the hull rest stably upright.
            for (sx, sy) in [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)] {
                pts.push([
                    sx * hx * rng.uniform(0.6, 0.9),
                    sy * hy * rng.uniform(0.6, 0.9),
                    -hz,
                ]);
            }
            ("hull", Shape::Hull { points_m: pts })
        }
    };
    let bounds = shape_bounds(&shape);
    ObjectModel {
        name: format!("{name}_{index:03}"),
        shape,
        rgba,
        density_kg_m3: density,
        bounds_m: bounds,
    }
}

fn household_catalogue(deps_dir: &Path) -> Result<Vec<ObjectModel>, CoreError> {
    HOUSEHOLD
        .iter()
        .map(|&(name, scale, rgba)| {
            let file = deps_dir
                .join("assets/household")
                .join(format!("{name}.stl"));
            let (lo, hi) = stl_bounds(&file)?;
            let s = |v: [f64; 3]| [v[0] * scale[0], v[1] * scale[1], v[2] * scale[2]];
            Ok(ObjectModel {
                name: name.to_string(),
                shape: Shape::Mesh { file, scale },
                rgba,
                density_kg_m3: 300.0,
                bounds_m: (s(lo), s(hi)),
            })
        })
        .collect()
}

fn shape_bounds(shape: &Shape) -> ([f64; 3], [f64; 3]) {
    let sym = |h: [f64; 3]| ([-h[0], -h[1], -h[2]], h);
    match shape {
        Shape::Box { half_m } => sym(*half_m),
        Shape::Cylinder {
            radius_m,
            half_height_m,
        } => sym([*radius_m, *radius_m, *half_height_m]),
        Shape::Capsule {
            radius_m,
            half_length_m,
        } => sym([half_length_m + radius_m, *radius_m, *radius_m]),
        Shape::Ellipsoid { radii_m } => sym(*radii_m),
        Shape::Hull { points_m } => points_bounds(points_m.iter().copied()),
        Shape::Mesh { .. } => unreachable!("mesh bounds come from the file"),
    }
}

fn points_bounds(points: impl Iterator<Item = [f64; 3]>) -> ([f64; 3], [f64; 3]) {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in points {
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    (lo, hi)
}

/// Bounds of a binary STL file's vertices.
fn stl_bounds(path: &Path) -> Result<([f64; 3], [f64; 3]), CoreError> {
    Ok(points_bounds(stl_vertices(path)?.into_iter()))
}

/// The vertices of a binary STL file (three per triangle, repeats included).
pub fn stl_vertices(path: &Path) -> Result<Vec<[f64; 3]>, CoreError> {
    let bytes = std::fs::read(path).map_err(|e| CoreError::Asset {
        path: path.to_path_buf(),
        reason: format!("{e} (run scripts/setup.sh)"),
    })?;
    let bad = |reason: &str| CoreError::Asset {
        path: path.to_path_buf(),
        reason: reason.to_string(),
    };
    if bytes.len() < 84 {
        return Err(bad("too short for a binary STL"));
    }
    let n = u32::from_le_bytes(bytes[80..84].try_into().unwrap()) as usize;
    if bytes.len() < 84 + 50 * n || n == 0 {
        return Err(bad("truncated binary STL"));
    }
    let vertex = |tri: usize, k: usize| {
        let o = 84 + 50 * tri + 12 + 12 * k;
        let f = |j: usize| {
            f32::from_le_bytes(bytes[o + 4 * j..o + 4 * j + 4].try_into().unwrap()) as f64
        };
        [f(0), f(1), f(2)]
    };
    Ok((0..n)
        .flat_map(|t| (0..3).map(move |k| (t, k)))
        .map(|(t, k)| vertex(t, k))
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn procedural_catalogue_is_fixed_and_graspable() {
        let a = procedural_catalogue();
        let b = procedural_catalogue();
        assert_eq!(a.len(), PROCEDURAL_COUNT);
        for (x, y) in a.iter().zip(&b) {
            assert_eq!(x.name, y.name);
            assert_eq!(x.bounds_m, y.bounds_m);
            let (lo, hi) = x.bounds_m;
            let narrow = (hi[0] - lo[0]).min(hi[1] - lo[1]);
            assert!(
                narrow < 0.075,
                "{} is {narrow} m across its narrow side",
                x.name
            );
            assert!(hi[2] - lo[2] > 0.02, "{} is too flat", x.name);
        }
    }

    #[test]
    fn splits_are_disjoint() {
        let dir = Path::new("/nonexistent");
        let train = catalogue(ObjectSet::Procedural, Split::Train, dir).unwrap();
        let test = catalogue(ObjectSet::Procedural, Split::Test, dir).unwrap();
        assert_eq!(train.len() + test.len(), PROCEDURAL_COUNT);
        assert!(train.iter().all(|t| test.iter().all(|s| s.name != t.name)));
    }

    #[test]
    fn fit_and_validation_split_the_train_objects() {
        let dir = Path::new("/nonexistent");
        let names = |split| -> Vec<String> {
            catalogue(ObjectSet::Procedural, split, dir)
                .unwrap()
                .into_iter()
                .map(|o| o.name)
                .collect()
        };
        let (all, train, test) = (names(Split::All), names(Split::Train), names(Split::Test));
        let (fit, validation) = (names(Split::Fit), names(Split::Validation));
        // Train and test are protocol 1.0's: objects 0..80 and 80..100 of the catalogue.
        assert_eq!(train, all[..PROCEDURAL_TRAIN]);
        assert_eq!(test, all[PROCEDURAL_TRAIN..]);
        // Fit then validation is train, in order: the first 64 and the last 16.
        assert_eq!(fit.len(), PROCEDURAL_TRAIN - PROCEDURAL_VALIDATION);
        assert_eq!(validation.len(), PROCEDURAL_VALIDATION);
        assert_eq!([fit.clone(), validation.clone()].concat(), train);
        for v in &validation {
            assert!(
                !fit.contains(v) && !test.contains(v),
                "{v} is in two splits"
            );
        }
        assert!(fit.iter().all(|f| !test.contains(f)));
    }

    #[test]
    fn household_has_no_validation_split() {
        let err = catalogue(
            ObjectSet::Household,
            Split::Validation,
            Path::new("/nonexistent"),
        )
        .unwrap_err();
        assert!(err.to_string().contains("household"), "{err}");
        assert!(!has_split(ObjectSet::Household, Split::Validation));
        assert!(has_split(ObjectSet::Procedural, Split::Validation));
    }

    #[test]
    fn missing_household_mesh_is_a_clear_error() {
        let err =
            catalogue(ObjectSet::Household, Split::All, Path::new("/nonexistent")).unwrap_err();
        assert!(err.to_string().contains("setup.sh"), "{err}");
    }
}
