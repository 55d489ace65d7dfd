//! Writing what people look at: PNG images (RGB, colour-mapped depth, labels) and PLY clouds.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;

use anyhow::{Context, Result};
use hcg_core::render::{Frame, Label};

pub fn write_png_rgb(path: &Path, size: u32, rgb: &[u8]) -> Result<()> {
    let file = File::create(path).with_context(|| format!("creating {}", path.display()))?;
    let mut enc = png::Encoder::new(BufWriter::new(file), size, size);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    enc.write_header()?.write_image_data(rgb)?;
    Ok(())
}

/// A perceptually ordered colour map (dark blue -> cyan -> yellow -> dark red) for t in [0, 1].
fn colour_map(t: f32) -> [u8; 3] {
    const STOPS: [[f32; 3]; 6] = [
        [0.19, 0.07, 0.23],
        [0.16, 0.47, 0.90],
        [0.10, 0.85, 0.73],
        [0.64, 0.99, 0.24],
        [0.98, 0.60, 0.13],
        [0.48, 0.02, 0.01],
    ];
    let x = t.clamp(0.0, 1.0) * (STOPS.len() - 1) as f32;
    let i = (x.floor() as usize).min(STOPS.len() - 2);
    let f = x - i as f32;
    std::array::from_fn(|k| ((STOPS[i][k] * (1.0 - f) + STOPS[i + 1][k] * f) * 255.0) as u8)
}

/// Depth as colours between the nearest and farthest valid pixel; background black.
pub fn depth_to_rgb(frame: &Frame) -> Vec<u8> {
    let valid = frame.depth_m.iter().copied().filter(|d| *d > 0.0);
    let (lo, hi) = valid.fold((f32::INFINITY, 0.0f32), |(lo, hi), d| {
        (lo.min(d), hi.max(d))
    });
    let span = (hi - lo).max(1e-6);
    frame
        .depth_m
        .iter()
        .flat_map(|&d| {
            if d > 0.0 {
                colour_map((d - lo) / span)
            } else {
                [0, 0, 0]
            }
        })
        .collect()
}

pub fn label_colour(label: u8) -> [u8; 3] {
    match label {
        l if l == Label::Target as u8 => [230, 60, 50],
        l if l == Label::Obstacle as u8 => [60, 120, 230],
        l if l == Label::Robot as u8 => [170, 170, 170],
        _ => [20, 20, 20],
    }
}

pub fn labels_to_rgb(frame: &Frame) -> Vec<u8> {
    frame.labels.iter().flat_map(|&l| label_colour(l)).collect()
}

/// ASCII PLY of (x, y, z, mask) rows with a colour per mask, so any viewer shows the classes.
pub fn write_ply(path: &Path, points: &[f32]) -> Result<()> {
    let n = points.len() / 4;
    let mut w =
        BufWriter::new(File::create(path).with_context(|| format!("creating {}", path.display()))?);
    writeln!(
        w,
        "ply\nformat ascii 1.0\ncomment HCG observation cloud, ee frame (metres); mask 0 target, 1 obstacle"
    )?;
    writeln!(
        w,
        "element vertex {n}\nproperty float x\nproperty float y\nproperty float z\nproperty uchar mask"
    )?;
    writeln!(
        w,
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header"
    )?;
    for p in points.chunks(4) {
        let [r, g, b] = label_colour(p[3] as u8);
        writeln!(w, "{} {} {} {} {r} {g} {b}", p[0], p[1], p[2], p[3] as u8)?;
    }
    Ok(())
}
