//! Every label, and every depth of a pixel that shows the robot, the target or an obstacle, on
//! many seeded scenes, against a stored table made by the renderer before it was optimised
//! (`tests/fixtures/frame_digests.txt`): any change that moves one such pixel fails here.
//! Those are all the pixels an observation is made of (the cloud back-projects target and
//! obstacle pixels; labels give the target pixel count and the occlusions).
//!
//! Background pixels (floor and table) are held to a bound instead: the floor is drawn as a
//! coarser grid than before (`mjcf.rs`, a 0.5 m grid instead of 0.1 m: 144 quads instead of
//! 3600, about 0.3 ms a frame on llvmpipe), which moves the rasterizer's rounding of the floor's
//! depth by at most 7 um (about one step of the 24-bit depth buffer at 2 m) on 0.06% of the
//! pixels, and flips 4 of 7.1 million pixels at the far plane between the floor and "nothing"
//! (measured over this table's frames). The check: the count of background pixels with a depth
//! within 16 of the table's, their depth sum within 10 um a pixel plus 2 m a flipped pixel.
//!
//! Frames that only feed the cloud (`EnvConfig::full_frames` false: the table and floor left out
//! and the foreground pixels they hide relabelled) are held to the same table on every field
//! but those two background ones.
//!
//! Regenerate the table only for a deliberate change of what the camera sees:
//! `HCG_WRITE_FRAME_DIGESTS=1 cargo test -p hcg-core --release --test frames`.
//!
//! The digests hold for the Mesa (llvmpipe) build this project pins through its setup
//! (Debian bookworm's libosmesa6 22.3.6); another rasterizer may round depth differently.

mod common;

use std::fmt::Write as _;

use common::env_with;
use hcg_core::objects::catalogue;
use hcg_core::render::{Frame, Label, loaded_render_copies};
use hcg_core::scripted::TopDownGrasp;
use hcg_core::{Env, EnvConfig};

const FIXTURE: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/tests/fixtures/frame_digests.txt"
);
const SEEDS: u64 = 24;
const STEPS: usize = 4;

/// FNV-1a over the depth bits (little-endian) of every pixel not labelled background (0 for
/// background pixels), then all the labels.
fn digest(frame: &Frame) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut eat = |b: u8| {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    };
    for (d, &l) in frame.depth_m.iter().zip(&frame.labels) {
        let d = if l == Label::Background as u8 {
            0.0
        } else {
            *d
        };
        d.to_bits().to_le_bytes().into_iter().for_each(&mut eat);
    }
    frame.labels.iter().copied().for_each(&mut eat);
    h
}

fn line(cfg: &str, seed: u64, step: usize, frame: &Frame) -> String {
    let background = frame
        .depth_m
        .iter()
        .zip(&frame.labels)
        .filter(|(d, l)| **l == Label::Background as u8 && **d > 0.0);
    let (n, sum) = background.fold((0usize, 0.0f64), |(n, s), (d, _)| (n + 1, s + *d as f64));
    format!(
        "{cfg} {seed} {step} {:016x} {} {} {} {n} {sum:.6}\n",
        digest(frame),
        frame.count(Label::Target),
        frame.count(Label::Obstacle),
        frame.count(Label::Robot),
    )
}

/// Exact on all but the last two fields; those (background pixels with a depth, their depth
/// sum) within the bound of the module docs.
fn matches(want: &str, got: &str) -> bool {
    let (w, g): (Vec<&str>, Vec<&str>) = (want.split(' ').collect(), got.split(' ').collect());
    if w.len() != 9 || g.len() != 9 || w[..7] != g[..7] {
        return false;
    }
    let num = |s: &str| s.parse::<f64>().unwrap_or(f64::NAN);
    let flips = (num(w[7]) - num(g[7])).abs();
    flips <= 16.0 && (num(w[8]) - num(g[8])).abs() <= 1e-5 * num(w[7]) + 2.0 * flips + 1e-5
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

/// The tables of both configurations (the default, and a crowded 96-pixel view), each passed
/// through `mode` first.
fn tables(mode: impl Fn(EnvConfig) -> EnvConfig) -> String {
    let mut out = String::new();
    table("default", mode(EnvConfig::default()), &mut out);
    let crowded = EnvConfig {
        image_size: 96,
        fov_deg: 70.0,
        min_obstacles: 8,
        max_obstacles: 8,
        ..Default::default()
    };
    table("crowded96", mode(crowded), &mut out);
    out
}

/// Asserts that `got` holds as many lines as `want` and that each pair is `same`.
fn assert_lines(want: &[&str], got: &[&str], same: impl Fn(&str, &str) -> bool, what: &str) {
    let mut diff = String::new();
    for (a, b) in want.iter().zip(got) {
        if !same(a, b) {
            let _ = writeln!(diff, "want {a}\n got {b}");
        }
    }
    assert!(
        diff.is_empty() && want.len() == got.len(),
        "{what} ({} vs {} lines):\n{diff}",
        want.len(),
        got.len()
    );
}

#[test]
fn frames_match_the_stored_digests() {
    let got = String::from(
        "# config seed step fnv1a64(depth bits off the background, labels) target_px obstacle_px \
         robot_px background_px_with_depth background_depth_sum_m\n",
    ) + &tables(|cfg| cfg);
    if std::env::var_os("HCG_WRITE_FRAME_DIGESTS").is_some() {
        // CI checks the digests; it never writes them (a rewrite would pass whatever changed).
        let ci = std::env::var_os("CI").is_some_and(|v| !v.is_empty());
        assert!(
            !ci,
            "HCG_WRITE_FRAME_DIGESTS is set under CI (CI is set): refusing to rewrite {FIXTURE}; \
             rewrite the digests on a development machine and commit them"
        );
        std::fs::create_dir_all(std::path::Path::new(FIXTURE).parent().unwrap()).unwrap();
        std::fs::write(FIXTURE, &got).unwrap();
        return;
    }
    let want = std::fs::read_to_string(FIXTURE).expect("fixture (see the module docs)");
    let (w, g): (Vec<&str>, Vec<&str>) = (want.lines().collect(), got.lines().collect());
    let same =
        |a: &str, b: &str| a == b || (a.starts_with('#') && b.starts_with('#')) || matches(a, b);
    assert_lines(&w, &g, same, "frames differ from the stored digests");
}

/// With `full_frames` off the table and floor are left out of the pass and the foreground
/// pixels they would hide relabelled: every target, obstacle and robot pixel (its depth bits
/// and label) and every label equal the stored digests of whole frames; only the background's
/// depths (the last two fields) are no longer kept.
#[test]
fn cloud_only_frames_keep_every_foreground_pixel() {
    let got = tables(|cfg| EnvConfig {
        full_frames: false,
        ..cfg
    });
    let want = std::fs::read_to_string(FIXTURE).expect("fixture (see the module docs)");
    let want: Vec<&str> = want.lines().filter(|l| !l.starts_with('#')).collect();
    let got: Vec<&str> = got.lines().collect();
    let same = |a: &str, b: &str| a.split(' ').take(7).eq(b.split(' ').take(7));
    assert_lines(
        &want,
        &got,
        same,
        "cloud-only frames differ on the foreground",
    );
}

/// An env in render slot 1 draws through a private copy of libOSMesa (its own llvmpipe screen,
/// so threads need not wait for each other's frames): every pixel's depth bits and label equal
/// those of the same scene drawn in slot 0, the linked library, on each frame of a few
/// scripted episodes.
#[test]
fn a_second_render_slot_draws_the_same_frames() {
    let cfg = EnvConfig {
        grasp_trigger_points: 0,
        ..Default::default()
    };
    let deps = hcg_core::deps_dir();
    let objects = std::sync::Arc::new(catalogue(cfg.object_set, cfg.split, &deps).unwrap());
    let mut envs: Vec<Env> = (0..2)
        .map(|slot| Env::with_catalogue(0, cfg.clone(), &deps, objects.clone(), slot).unwrap())
        .collect();
    assert!(
        loaded_render_copies() >= 1,
        "slot 1 fell back to the linked library (see the server's log for why)"
    );
    let same = |a: &Frame, b: &Frame| {
        a.labels == b.labels
            && a.depth_m
                .iter()
                .zip(&b.depth_m)
                .all(|(x, y)| x.to_bits() == y.to_bits())
    };
    for seed in 0..6 {
        let mut policies = [TopDownGrasp::new(0), TopDownGrasp::new(0)];
        for env in envs.iter_mut() {
            env.reset(2000 + seed).unwrap();
        }
        assert!(same(envs[0].frame(), envs[1].frame()), "seed {seed}, reset");
        for step in 1..=STEPS {
            let mut done = false;
            for (env, policy) in envs.iter_mut().zip(&mut policies) {
                let (a, g) = policy.act(env);
                done |= env.step(&a, g).unwrap().done;
            }
            assert!(
                same(envs[0].frame(), envs[1].frame()),
                "seed {seed}, step {step}"
            );
            if done {
                break;
            }
        }
    }
}

/// Cloud-only frames against whole frames of the same states, pixel by pixel, through whole
/// scripted episodes on 200 scenes (about 2500 frames): every label, and the depth bits of
/// every pixel not labelled background. Objects resting on the table tie with it in depth
/// along their contact line; where the left-out table's exact depth is that close to a
/// pixel's (`DEPTH_TIE` in `server/core/src/render/cloud_only.rs`), the frame is drawn whole, since only GL's own depth test knows
/// which of the two it shows (without that, 3 of 4940 frames of seeds 5000-5399 differed by
/// one obstacle pixel).
#[test]
fn cloud_only_frames_equal_whole_frames_through_episodes() {
    let cfg = EnvConfig {
        grasp_trigger_points: 0,
        ..Default::default()
    };
    let mut whole = env_with(cfg.clone());
    let mut cloud_only = env_with(EnvConfig {
        full_frames: false,
        ..cfg
    });
    let background = Label::Background as u8;
    let mut frames = 0;
    for seed in 5000..5200 {
        whole.reset(seed).unwrap();
        cloud_only.reset(seed).unwrap();
        let mut policy = TopDownGrasp::new(0);
        for step in 0.. {
            let (a, b) = (whole.frame(), cloud_only.frame());
            let differ = (0..a.labels.len())
                .filter(|&i| {
                    a.labels[i] != b.labels[i]
                        || (a.labels[i] != background
                            && a.depth_m[i].to_bits() != b.depth_m[i].to_bits())
                })
                .count();
            assert_eq!(differ, 0, "seed {seed}, step {step}: pixels differ");
            frames += 1;
            let (action, grasp) = policy.act(&whole);
            let done = whole.step(&action, grasp).unwrap().done;
            assert_eq!(cloud_only.step(&action, grasp).unwrap().done, done);
            if done {
                break;
            }
        }
    }
    assert!(frames > 2000, "{frames} frames");
    // The tie rule redraws a few frames, not most: else cloud-only frames would cost more.
    let counts = cloud_only.cloud_only_counts();
    assert_eq!(whole.cloud_only_counts().frames, 0);
    assert!(
        counts.frames >= frames,
        "{counts:?} against {frames} frames"
    );
    assert!(
        counts.drawn_whole > 0 && 10 * counts.drawn_whole < counts.frames,
        "{counts:?}"
    );
}
