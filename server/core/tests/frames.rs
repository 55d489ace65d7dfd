//! Every depth and label pixel the policy sees, on many seeded scenes, against a stored table of
//! digests of the frames the renderer produced before it was optimised
//! (`tests/fixtures/frame_digests.txt`). Any change to the renderer that moves a single pixel
//! or label fails here. Regenerate the table only for a deliberate change of what the camera
//! sees: `HCG_WRITE_FRAME_DIGESTS=1 cargo test -p hcg-core --release --test frames`.
//!
//! The digests hold for the Mesa (llvmpipe) build this project pins through its setup
//! (Debian bookworm's libosmesa6 22.3.6); another rasterizer may round depth differently.

mod common;

use std::fmt::Write as _;

use common::env_with;
use hcg_core::EnvConfig;
use hcg_core::camera::{Frame, Label};
use hcg_core::scripted::TopDownGrasp;

const FIXTURE: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/tests/fixtures/frame_digests.txt"
);
const SEEDS: u64 = 24;
const STEPS: usize = 4;

/// FNV-1a over the depth bits (little-endian) and then the labels.
fn digest(frame: &Frame) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut eat = |b: u8| {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    };
    for d in &frame.depth_m {
        d.to_bits().to_le_bytes().into_iter().for_each(&mut eat);
    }
    frame.labels.iter().copied().for_each(&mut eat);
    h
}

fn line(cfg: &str, seed: u64, step: usize, frame: &Frame) -> String {
    format!(
        "{cfg} {seed} {step} {:016x} {} {} {}\n",
        digest(frame),
        frame.count(Label::Target),
        frame.count(Label::Obstacle),
        frame.count(Label::Robot),
    )
}

/// The frames of `SEEDS` scenes: after the reset and after each of the first `STEPS` steps of
/// the scripted policy (which moves the camera over the scene, arm and fingers in view).
fn table(name: &str, cfg: EnvConfig, out: &mut String) {
    // Grasps only on request, so the frames do not depend on the cloud's sampling.
    let mut env = env_with(EnvConfig {
        grasp_trigger_points: 0,
        ..cfg
    });
    for seed in 0..SEEDS {
        env.reset(1000 + seed).unwrap();
        out.push_str(&line(name, seed, 0, env.frame()));
        let mut policy = TopDownGrasp::new(0);
        for step in 1..=STEPS {
            let (a, g) = policy.act(&env);
            let info = *env.step(&a, g).unwrap();
            out.push_str(&line(name, seed, step, env.frame()));
            if info.done {
                break;
            }
        }
    }
}

#[test]
fn frames_match_the_stored_digests() {
    let mut got = String::from(
        "# config seed step fnv1a64(depth bits, labels) target_px obstacle_px robot_px\n",
    );
    table("default", EnvConfig::default(), &mut got);
    table(
        "crowded96",
        EnvConfig {
            image_size: 96,
            fov_deg: 70.0,
            min_obstacles: 8,
            max_obstacles: 8,
            ..Default::default()
        },
        &mut got,
    );
    if std::env::var_os("HCG_WRITE_FRAME_DIGESTS").is_some() {
        std::fs::create_dir_all(std::path::Path::new(FIXTURE).parent().unwrap()).unwrap();
        std::fs::write(FIXTURE, &got).unwrap();
        return;
    }
    let want = std::fs::read_to_string(FIXTURE).expect("fixture (see the module docs)");
    let mut diff = String::new();
    let (w, g): (Vec<&str>, Vec<&str>) = (want.lines().collect(), got.lines().collect());
    for (a, b) in w.iter().zip(&g) {
        if a != b {
            let _ = writeln!(diff, "want {a}\n got {b}");
        }
    }
    assert!(
        diff.is_empty() && w.len() == g.len(),
        "frames differ from the stored digests ({} vs {} lines):\n{diff}",
        w.len(),
        g.len()
    );
}
