//! Rendering the wrist camera headless: the frame types (`frame`), the renderer over MuJoCo's
//! own GL renderer (`renderer`) on OSMesa (`osmesa`, which also holds the render slots), the
//! culls that leave geoms out of a depth + labels pass without changing a pixel (`cull`), the
//! cloud-only pass that leaves the table and floor out (`cloud_only`, chosen per frame by
//! `FramePass`), and reading frames back into metric depth and labels (`readback`). The
//! camera's intrinsics and poses are `camera`'s; this module only draws. Re-exports what the
//! rest of the crate and its users need.

mod cloud_only;
mod cull;
mod frame;
mod osmesa;
mod readback;
mod renderer;

pub use frame::{Frame, Label};
pub use osmesa::{loaded_copies as loaded_render_copies, prefer_rasterizing_in_place};
pub use renderer::{CloudOnlyCounts, FramePass, Renderer};
