//! Reading a depth + labels frame back from GL and turning it into metric depth and labels:
//! the framebuffer's own RGBA and raw depth (no per-pixel format conversion in Mesa), proved
//! once per bound model to give MuJoCo's `mjr_readPixels` values bit for bit, then SIMD depth
//! and a table lookup per pixel. Owns no drawing.

use super::frame::{Frame, Label};

/// How raw depth-buffer values relate to MuJoCo's (`mjr_readPixels`): with reverse Z (clip
/// control, as llvmpipe has) MuJoCo returns `1 - raw`, without it `raw`. `Mujoco` is the
/// fallback when neither matched: read through `mjr_readPixels` as before.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DepthConvention {
    Unknown,
    Reversed,
    Direct,
    Mujoco,
}

impl DepthConvention {
    /// The convention under which `raw` gives exactly MuJoCo's `mujoco` depth and `rgba` its
    /// `rgb` colours on every pixel, or `Mujoco` when none does.
    pub fn detect(rgba: &[u8], raw: &[f32], rgb: &[u8], mujoco: &[f32]) -> Self {
        let colours_match = rgba
            .chunks_exact(4)
            .zip(rgb.chunks_exact(3))
            .all(|(a, b)| a[..3] == *b);
        let same = |f: fn(f32) -> f32| {
            raw.iter()
                .zip(mujoco)
                .all(|(&r, &m)| f(r).to_bits() == m.to_bits())
        };
        if !colours_match || raw.len() != mujoco.len() {
            Self::Mujoco
        } else if same(|r| 1.0 - r) {
            Self::Reversed
        } else if same(|r| r) {
            Self::Direct
        } else {
            Self::Mujoco
        }
    }
}

/// How a read-back depth + labels frame is laid out and what its depth values mean.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ReadbackFormat {
    /// Width and height in pixels (frames are square).
    pub size: usize,
    /// Bytes a pixel of the colour buffer: 4 (RGBA) from our own read, 3 (RGB) from
    /// `mjr_readPixels`.
    pub bytes_per_pixel: usize,
    /// The depth values are the raw buffer's with reverse Z (MuJoCo's value is `1 - raw`);
    /// else they are MuJoCo's (or raw values equal to them).
    pub reversed_depth: bool,
    /// The camera's clip planes, metres.
    pub near_m: f32,
    pub far_m: f32,
}

impl ReadbackFormat {
    /// The format a frame read under `convention` arrives in.
    pub fn new(size: usize, convention: DepthConvention, near_m: f32, far_m: f32) -> Self {
        Self {
            size,
            bytes_per_pixel: if convention == DepthConvention::Mujoco {
                3
            } else {
                4
            },
            reversed_depth: convention == DepthConvention::Reversed,
            near_m,
            far_m,
        }
    }
}

/// Fills `frame` (rows top-down) from GL rows bottom-up, `colour` and `depth` laid out as
/// `format` says. Labels come from `id_labels` (colour id -> label), background where nothing
/// was drawn. The f32 arithmetic of the depth is the one the frame test pins.
pub fn convert_frame(
    format: &ReadbackFormat,
    colour: &[u8],
    depth: &[f32],
    id_labels: &[u8],
    frame: &mut Frame,
) {
    match format.bytes_per_pixel {
        3 => convert::<3>(format, colour, depth, id_labels, frame),
        4 => convert::<4>(format, colour, depth, id_labels, frame),
        n => panic!("read-back colour has 3 or 4 bytes a pixel, not {n}"),
    }
}

/// `convert_frame` for `BPP` bytes a pixel (a constant, so the per-pixel loop knows it).
fn convert<const BPP: usize>(
    format: &ReadbackFormat,
    colour: &[u8],
    depth: &[f32],
    id_labels: &[u8],
    frame: &mut Frame,
) {
    let (size, reversed) = (format.size, format.reversed_depth);
    let (near, far) = (format.near_m, format.far_m);
    let k = 1.0 - near / far;
    let background = Label::Background as u8;
    // Scenes have far fewer than 256 geoms: then a colour id is its red byte (green and blue
    // are 0, or the id is past the table and background either way), looked up in a table
    // with no bounds to check.
    let small = id_labels.len() <= 256;
    let mut table = [background; 256];
    if small {
        table[..id_labels.len()].copy_from_slice(id_labels);
    }
    let rows = depth
        .chunks_exact(size)
        .zip(colour.chunks_exact(BPP * size));
    for (row, (depth, colour)) in rows.enumerate() {
        let v = size - 1 - row; // GL rows are bottom-up
        let out_depth = &mut frame.depth_m[v * size..(v + 1) * size];
        metric_depth_row(depth, out_depth, near, k, reversed);
        let out_labels = &mut frame.labels[v * size..(v + 1) * size];
        // Nothing drawn is where the metric depth is 0 (MuJoCo's d >= 1): the same test as
        // before, read from the row just written.
        let (pixels, _) = colour.as_chunks::<BPP>();
        let cells = out_labels.iter_mut().zip(out_depth.iter()).zip(pixels);
        if small {
            for ((l, &z), px) in cells {
                // The colour id without alpha; ids past 255 are background (see above).
                let id = px[0] as u32 | (px[1] as u32) << 8 | (px[2] as u32) << 16;
                let label = table[(id as u8) as usize];
                *l = if z == 0.0 || id > 255 {
                    background
                } else {
                    label
                };
            }
        } else {
            for ((l, &z), px) in cells {
                let id = px[0] as usize | (px[1] as usize) << 8 | (px[2] as usize) << 16;
                let label = id_labels.get(id).copied().unwrap_or(background);
                *l = if z == 0.0 { background } else { label };
            }
        }
    }
}

/// Metric depth of one row: with `d` MuJoCo's depth-buffer value (`1 - raw` when `reversed`),
/// `near / (1 - d k)`, 0 where `d >= 1` (nothing drawn). SSE2 on x86_64 (every x86_64 CPU has
/// it): four lanes of the very same f32 operations as the scalar loop (sub, mul, sub, div,
/// each correctly rounded; no FMA), so the results are bit-identical; the compiler kept the
/// scalar loop unvectorised because of the select.
fn metric_depth_row(raw: &[f32], out: &mut [f32], near: f32, k: f32, reversed: bool) {
    let n = raw.len().min(out.len());
    #[cfg(not(target_arch = "x86_64"))]
    let body = 0;
    #[cfg(target_arch = "x86_64")]
    let body = {
        use std::arch::x86_64::*;
        let body = n / 4 * 4;
        // SAFETY: SSE2 is part of the x86_64 baseline; every load and store is at i + 4 <=
        // body <= n, within both slices.
        unsafe {
            let (vk, vnear, one) = (_mm_set1_ps(k), _mm_set1_ps(near), _mm_set1_ps(1.0));
            let mut i = 0;
            while i < body {
                let r = _mm_loadu_ps(raw.as_ptr().add(i));
                let d = if reversed { _mm_sub_ps(one, r) } else { r };
                let metric = _mm_div_ps(vnear, _mm_sub_ps(one, _mm_mul_ps(d, vk)));
                let empty = _mm_cmpge_ps(d, one); // d >= 1; false for NaN, as the scalar test
                _mm_storeu_ps(out.as_mut_ptr().add(i), _mm_andnot_ps(empty, metric));
                i += 4;
            }
        }
        body
    };
    for i in body..n {
        let d = if reversed { 1.0 - raw[i] } else { raw[i] };
        let metric = near / (1.0 - d * k);
        out[i] = if d >= 1.0 { 0.0 } else { metric };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The SIMD row equals the scalar formula bit for bit, both conventions, odd lengths.
    #[test]
    fn metric_depth_matches_the_scalar_formula() {
        let (near, far) = (0.01f32, 3.0f32);
        let k = 1.0 - near / far;
        let mut raw: Vec<f32> = (0..1001).map(|i| i as f32 / 1000.0).collect();
        raw.extend([0.0, 1.0, 1.0 - f32::EPSILON, f32::MIN_POSITIVE, 0.999_999_9]);
        for reversed in [false, true] {
            let mut out = vec![-1.0; raw.len()];
            metric_depth_row(&raw, &mut out, near, k, reversed);
            for (&r, &z) in raw.iter().zip(&out) {
                let d = if reversed { 1.0 - r } else { r };
                let want = if d >= 1.0 { 0.0 } else { near / (1.0 - d * k) };
                assert_eq!(z.to_bits(), want.to_bits(), "raw {r} reversed {reversed}");
            }
        }
    }

    #[test]
    fn detect_tells_the_conventions_apart() {
        let rgba = [1u8, 2, 3, 255, 4, 5, 6, 255];
        let rgb = [1u8, 2, 3, 4, 5, 6];
        let raw = [0.25f32, 0.0];
        assert_eq!(
            DepthConvention::detect(&rgba, &raw, &rgb, &[0.75, 1.0]),
            DepthConvention::Reversed
        );
        assert_eq!(
            DepthConvention::detect(&rgba, &raw, &rgb, &raw),
            DepthConvention::Direct
        );
        assert_eq!(
            DepthConvention::detect(&rgba, &raw, &rgb, &[0.5, 1.0]),
            DepthConvention::Mujoco
        );
        assert_eq!(
            DepthConvention::detect(&rgba, &raw, &[1, 2, 3, 4, 5, 7], &raw),
            DepthConvention::Mujoco
        );
    }
}
