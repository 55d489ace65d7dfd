//! A depth + labels frame: the per-pixel classes (`Label`) and the image buffers (`Frame`)
//! the renderer fills and the cloud, the observation and the images read.

/// Per-pixel class. The numeric values are the observation's mask convention for 0 and 1.
#[repr(u8)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Label {
    Target = 0,
    Obstacle = 1,
    Robot = 2,
    Background = 3,
}

/// Image buffers of one frame, rows top-down (v = 0 first).
#[derive(Clone, Debug, Default)]
pub struct Frame {
    pub size: u32,
    pub depth_m: Vec<f32>,
    pub labels: Vec<u8>,
}

impl Frame {
    /// Pixels of this frame with `label`.
    pub fn count(&self, label: Label) -> usize {
        self.labels.iter().filter(|&&l| l == label as u8).count()
    }

    pub fn new(size: u32) -> Self {
        let n = (size * size) as usize;
        Self {
            size,
            depth_m: vec![0.0; n],
            labels: vec![Label::Background as u8; n],
        }
    }
}
