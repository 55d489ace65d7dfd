//! `hcg-server snapshot`: one scene as pictures, a PLY cloud and a JSON description; with
//! `--plan`, the expert's plan drawn into the wrist and overview pictures.

use std::path::Path;

use anyhow::{Context, Result};
use hcg_core::{Env, EnvConfig};
use serde_json::json;

use crate::images::{depth_to_rgb, labels_to_rgb, write_ply, write_png_rgb};
use crate::plan_drawing::Canvas;

fn pose_json(p: &nalgebra::Isometry3<f64>) -> serde_json::Value {
    let t = p.translation.vector;
    let q = p.rotation;
    json!({"position_m": [t.x, t.y, t.z], "quat_wxyz": [q.w, q.i, q.j, q.k]})
}

pub fn run(
    cfg: EnvConfig,
    seed: u64,
    steps_toward_target: u32,
    draw_plan: bool,
    out: &Path,
) -> Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let cfg = EnvConfig {
        visual_meshes: true,
        ..cfg
    };
    let mut env = Env::new(0, cfg.clone(), &hcg_core::deps_dir())?;
    env.reset(seed)?;
    // Optionally walk the scripted policy a few steps so the view shows an approach.
    let mut policy = hcg_core::scripted::TopDownGrasp::new(0);
    for _ in 0..steps_toward_target {
        let (a, _) = policy.act(&env);
        if env.step(&a, false)?.done {
            break;
        }
    }
    let size = cfg.image_size;
    let mut rgb = Vec::new();
    env.render_rgb(&mut rgb)?;
    write_png_rgb(&out.join("rgb.png"), size, &rgb)?;
    env.render_overview(&mut rgb)?;
    write_png_rgb(&out.join("overview.png"), size, &rgb)?;
    write_png_rgb(&out.join("depth.png"), size, &depth_to_rgb(env.frame()))?;
    write_png_rgb(&out.join("labels.png"), size, &labels_to_rgb(env.frame()))?;
    write_ply(&out.join("cloud.ply"), env.points())?;
    // The scene as compiled and its state now, for rebuilding it elsewhere (the MuJoCo-Python
    // peer benchmark loads these).
    std::fs::write(out.join("scene.xml"), env.scene_xml().expect("scene"))?;
    let qpos: Vec<f64> = env.sim_data_mut().expect("scene").qpos().to_vec();
    std::fs::write(out.join("qpos.json"), serde_json::to_string(&qpos)?)?;
    let mut plan_json = serde_json::Value::Null;
    if draw_plan {
        let cache = hcg_core::expert::planner::ExpertCache::default();
        match hcg_core::expert::plan_env(
            &mut env,
            &cache,
            &hcg_core::expert::planner::PlannerParams::default(),
        ) {
            Ok(plan) => {
                let start = env.world_from_ee().expect("scene");
                for (name, wrist) in [("plan_rgb.png", true), ("plan_overview.png", false)] {
                    let (world_from_camera, intrinsics) = if wrist {
                        (env.world_from_camera().expect("scene"), *env.intrinsics())
                    } else {
                        env.overview_camera().expect("scene")
                    };
                    if wrist {
                        env.render_rgb(&mut rgb)?;
                    } else {
                        env.render_overview(&mut rgb)?;
                    }
                    let mut canvas = Canvas {
                        rgb: &mut rgb,
                        size,
                        world_from_camera,
                        intrinsics,
                    };
                    canvas.plan(&start, &plan.world_from_hand, &plan.world_from_grasp);
                    write_png_rgb(&out.join(name), size, &rgb)?;
                }
                plan_json = json!({
                    "world_from_hand": plan.world_from_hand.iter().map(pose_json).collect::<Vec<_>>(),
                    "world_from_grasp": pose_json(&plan.world_from_grasp),
                    "actions": plan.actions,
                    "joint_path": plan.joint_path,
                    "planning_time_s": plan.planning_time_s,
                    "goals": plan.goals,
                });
                println!(
                    "expert plan: {} steps, {} goals, {:.3} s",
                    plan.actions.len(),
                    plan.goals,
                    plan.planning_time_s
                );
            }
            Err(why) => {
                println!("expert plan: none ({why})");
                plan_json = json!({"failure": why.to_string()});
            }
        }
    }
    let k = env.intrinsics();
    let objects: Vec<_> = env
        .objects()
        .iter()
        .map(|o| json!({"name": o.name, "is_target": o.is_target, "world_from_object": pose_json(&o.world_from_object), "shape": o.model.shape}))
        .collect();
    let scene = json!({
        "seed": seed,
        "steps_taken": env.steps_taken(),
        "frames": {"world": "robot base, z up, x forward", "ee": "Panda hand, z toward the fingers, y along finger motion", "camera": "OpenCV: z forward, x right, y down"},
        "objects": objects,
        "target": objects.first().and_then(|o| o["name"].as_str()).unwrap_or(""),
        "camera": {
            "intrinsics": {"width": k.width, "height": k.height, "fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy, "near_m": cfg.near_m, "far_m": cfg.far_m},
            "world_from_camera": env.world_from_camera().map(|p| pose_json(&p)),
        },
        "world_from_ee": env.world_from_ee().map(|p| pose_json(&p)),
        "joints": env.joints(),
        "cloud": {"file": "cloud.ply", "frame": "ee", "points": env.points().len() / 4},
        "info": env.info,
        "expert_plan": plan_json,
        "config": cfg,
    });
    std::fs::write(
        out.join("scene.json"),
        serde_json::to_string_pretty(&scene)?,
    )?;
    println!(
        "wrote rgb.png overview.png depth.png labels.png cloud.ply scene.json to {}",
        out.display()
    );
    Ok(())
}
