//! A minimal hand-written binding to OSMesa (Mesa's off-screen software GL), enough for
//! MuJoCo's renderer to draw headless. Linking libOSMesa is what makes MuJoCo's GL loader
//! find `OSMesaGetProcAddress`; nothing here touches EGL (which would make MuJoCo exit).

use std::ffi::c_void;

use crate::error::CoreError;

#[link(name = "OSMesa")]
unsafe extern "C" {
    fn OSMesaCreateContextExt(
        format: u32,
        depth_bits: i32,
        stencil_bits: i32,
        accum_bits: i32,
        share: *mut c_void,
    ) -> *mut c_void;
    fn OSMesaMakeCurrent(
        ctx: *mut c_void,
        buffer: *mut c_void,
        kind: u32,
        width: i32,
        height: i32,
    ) -> u8;
    fn OSMesaDestroyContext(ctx: *mut c_void);
    fn glReadPixels(x: i32, y: i32, w: i32, h: i32, format: u32, kind: u32, data: *mut c_void);
}

const GL_DEPTH_COMPONENT: u32 = 0x1902;
const GL_FLOAT: u32 = 0x1406;

/// Reads the current read framebuffer's RGBA colour (4 bytes a pixel) and depth (f32) of the
/// `size` x `size` square at the origin, rows bottom-up (4-byte pixels and f32 rows are aligned
/// under any pack alignment). Needs a current GL context on this thread; without one GL's
/// no-op dispatch reads nothing.
pub fn read_rgba_and_depth(size: u32, rgba: &mut [u8], depth: &mut [f32]) {
    let n = (size * size) as usize;
    assert!(rgba.len() >= 4 * n && depth.len() >= n);
    let s = size as i32;
    // SAFETY: a GL context is current on this thread (the caller draws through it), and both
    // buffers hold the whole square.
    unsafe {
        glReadPixels(
            0,
            0,
            s,
            s,
            GL_RGBA,
            GL_UNSIGNED_BYTE,
            rgba.as_mut_ptr().cast(),
        );
        glReadPixels(
            0,
            0,
            s,
            s,
            GL_DEPTH_COMPONENT,
            GL_FLOAT,
            depth.as_mut_ptr().cast(),
        );
    }
}

const GL_RGBA: u32 = 0x1908;
const GL_UNSIGNED_BYTE: u32 = 0x1401;

/// One OSMesa context with its (small) default framebuffer; MuJoCo renders into its own
/// off-screen framebuffer object inside it.
pub struct OsMesaContext {
    ctx: *mut c_void,
    buffer: Vec<u8>,
    size: i32,
}

// SAFETY: an OSMesa context may be used from any thread as long as it is current on only one
// thread at a time. `OsMesaContext` is only used through `&mut self`, and every use makes it
// current first and releases it after (`release`), so moving it between threads is sound.
unsafe impl Send for OsMesaContext {}

impl OsMesaContext {
    pub fn new(size: u32) -> Result<Self, CoreError> {
        let ctx = unsafe { OSMesaCreateContextExt(GL_RGBA, 24, 8, 0, std::ptr::null_mut()) };
        if ctx.is_null() {
            return Err(CoreError::Render(
                "OSMesaCreateContextExt failed (is libosmesa6 installed?)".into(),
            ));
        }
        Ok(Self {
            ctx,
            buffer: vec![0u8; (size * size * 4) as usize],
            size: size as i32,
        })
    }

    /// Makes this context current on the calling thread.
    pub fn make_current(&mut self) -> Result<(), CoreError> {
        let ok = unsafe {
            OSMesaMakeCurrent(
                self.ctx,
                self.buffer.as_mut_ptr().cast(),
                GL_UNSIGNED_BYTE,
                self.size,
                self.size,
            )
        };
        if ok == 0 {
            return Err(CoreError::Render("OSMesaMakeCurrent failed".into()));
        }
        Ok(())
    }

    /// Unbinds whatever context is current on the calling thread.
    pub fn release(&mut self) {
        unsafe {
            OSMesaMakeCurrent(
                std::ptr::null_mut(),
                std::ptr::null_mut(),
                GL_UNSIGNED_BYTE,
                0,
                0,
            );
        }
    }
}

impl Drop for OsMesaContext {
    fn drop(&mut self) {
        unsafe { OSMesaDestroyContext(self.ctx) }
    }
}
