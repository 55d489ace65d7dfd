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
