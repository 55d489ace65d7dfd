//! A minimal hand-written binding to OSMesa (Mesa's off-screen software GL), enough for
//! MuJoCo's renderer to draw headless. Linking libOSMesa is what makes MuJoCo's GL loader
//! find `OSMesaGetProcAddress`; nothing here touches EGL (which would make MuJoCo exit).
//!
//! Render slots. OSMesa gives a process one llvmpipe screen, and llvmpipe rasterizes every
//! context's frame under that screen's one mutex, so two threads rendering two envs wait for
//! each other (measured: two processes of one thread each scale 1.9-2.1x, two threads of one
//! process 1.5-1.7x, with the threads' blocking inside that mutex). A process may however
//! load the same library file more than once when each load is a different file: every copy
//! has its own globals, so its own screen and mutex. Slot 0 is the linked library; slot k > 0
//! is a private copy of it, written to an anonymous memory file and loaded from there. Every
//! copy dispatches GL through the one shared libglapi (its per-thread current context and
//! dispatch table), which is why MuJoCo's GL calls, resolved once through slot 0, reach
//! whichever copy's context is current on the calling thread. A context only ever meets the
//! copy that made it. Same code, same frames: only the waiting changes.

use std::ffi::{CStr, CString, c_void};
use std::sync::{Mutex, OnceLock};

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

type CreateContextExt = unsafe extern "C" fn(u32, i32, i32, i32, *mut c_void) -> *mut c_void;
type MakeCurrent = unsafe extern "C" fn(*mut c_void, *mut c_void, u32, i32, i32) -> u8;
type DestroyContext = unsafe extern "C" fn(*mut c_void);

/// Makes llvmpipe rasterize on the thread that renders (`LP_NUM_THREADS=0`) unless the user
/// has chosen a value. By default llvmpipe hands every frame to rasterizer threads of its own,
/// one per core, which sit beside the pool's rayon threads on the same cores: on this project's
/// 2-core machines a 224x224 depth + labels frame then took about 30% more wall time than
/// rasterizing in place, for the same pixels (tiles are rasterized by the same code either
/// way; `tests/frames.rs` passes under both). Mesa reads the variable once, when the first
/// OSMesa context is made.
///
/// # Safety
/// Sets a process environment variable: call it before any other thread exists (first thing
/// in `main`), as `std::env::set_var` requires.
pub unsafe fn prefer_rasterizing_in_place() {
    if std::env::var_os("LP_NUM_THREADS").is_none() {
        // SAFETY: the caller guarantees that no other thread reads or writes the environment.
        unsafe { std::env::set_var("LP_NUM_THREADS", "0") };
    }
}

/// The entry points of one loaded copy of libOSMesa.
struct Library {
    create: CreateContextExt,
    make_current: MakeCurrent,
    destroy: DestroyContext,
}

/// Most render slots a process loads (each copy maps about 12 MB of code); slots past it
/// share copies, which is correct, only slower.
pub const MAX_RENDER_SLOTS: usize = 64;

static LINKED: Library = Library {
    create: OSMesaCreateContextExt,
    make_current: OSMesaMakeCurrent,
    destroy: OSMesaDestroyContext,
};

/// Copies loaded so far (index k - 1 holds slot k); a copy that failed to load is `None`, and
/// its slot then uses the linked library.
static COPIES: Mutex<Vec<Option<&'static Library>>> = Mutex::new(Vec::new());

fn library(slot: usize) -> &'static Library {
    let slot = slot % MAX_RENDER_SLOTS;
    if slot == 0 {
        return &LINKED;
    }
    let mut copies = COPIES.lock().unwrap_or_else(|e| e.into_inner());
    // The library's bytes, read once for all the copies this call loads.
    let mut bytes: Option<Result<Vec<u8>, String>> = None;
    while copies.len() < slot {
        let image = bytes.get_or_insert_with(read_linked);
        let loaded = match image.as_deref().map_err(Clone::clone).and_then(load_copy) {
            Ok(lib) => Some(&*Box::leak(Box::new(lib))),
            Err(e) => {
                warn_once(&e);
                None
            }
        };
        copies.push(loaded);
    }
    copies[slot - 1].unwrap_or(&LINKED)
}

/// How many private copies of libOSMesa this process has loaded (slot 0 is not one).
pub fn loaded_copies() -> usize {
    let copies = COPIES.lock().unwrap_or_else(|e| e.into_inner());
    copies.iter().filter(|c| c.is_some()).count()
}

fn warn_once(e: &str) {
    static WARNED: OnceLock<()> = OnceLock::new();
    WARNED.get_or_init(|| {
        eprintln!("hcg: render slots share one OSMesa copy ({e}); threads will wait on its lock")
    });
}

/// Path of the linked libOSMesa, from the address of one of its functions.
fn linked_path() -> Result<CString, String> {
    let mut info: libc::Dl_info = unsafe { std::mem::zeroed() };
    let f = OSMesaCreateContextExt as *const c_void;
    // SAFETY: dladdr only reads the loader's tables and fills `info`.
    if unsafe { libc::dladdr(f, &mut info) } == 0 || info.dli_fname.is_null() {
        return Err("dladdr found no file for libOSMesa".into());
    }
    // SAFETY: dli_fname is a NUL-terminated string owned by the loader.
    Ok(unsafe { CStr::from_ptr(info.dli_fname) }.to_owned())
}

/// The linked libOSMesa's file, as bytes.
fn read_linked() -> Result<Vec<u8>, String> {
    let path = linked_path()?;
    std::fs::read(path.to_string_lossy().as_ref())
        .map_err(|e| format!("reading {}: {e}", path.to_string_lossy()))
}

/// Loads one more private copy of the linked libOSMesa. The copy is an anonymous memory file
/// (a new inode, so the loader maps it anew instead of returning the loaded library), kept
/// open for the life of the process (closed on exec) so that its `/proc/self/fd` name stays
/// unique.
fn load_copy(bytes: &[u8]) -> Result<Library, String> {
    // SAFETY: a plain system call with a NUL-terminated name.
    let fd = unsafe { libc::memfd_create(c"hcg-osmesa-copy".as_ptr(), libc::MFD_CLOEXEC) };
    if fd < 0 {
        return Err(format!("memfd_create: {}", std::io::Error::last_os_error()));
    }
    let mut written = 0;
    while written < bytes.len() {
        // SAFETY: writes from a live buffer to our own descriptor.
        let n = unsafe { libc::write(fd, bytes[written..].as_ptr().cast(), bytes.len() - written) };
        if n <= 0 {
            let e = std::io::Error::last_os_error();
            unsafe { libc::close(fd) };
            return Err(format!("writing the copy: {e}"));
        }
        written += n as usize;
    }
    let name = CString::new(format!("/proc/self/fd/{fd}")).expect("no NUL in a path");
    // SAFETY: loads a byte-identical copy of a library this process already runs; its
    // dependencies resolve to the ones already loaded. DEEPBIND makes the copy's calls to its
    // own exported functions (OSMesaCreateContextExt calls OSMesaCreateContextAttribs) bind
    // to itself and not to the linked library, whose state they would otherwise mix in.
    let flags = libc::RTLD_NOW | libc::RTLD_LOCAL | libc::RTLD_DEEPBIND;
    let handle = unsafe { libc::dlopen(name.as_ptr(), flags) };
    if handle.is_null() {
        // SAFETY: dlerror returns the loader's last message or null.
        let msg = unsafe { libc::dlerror() };
        let msg = if msg.is_null() {
            "dlopen failed".to_string()
        } else {
            unsafe { CStr::from_ptr(msg) }
                .to_string_lossy()
                .into_owned()
        };
        unsafe { libc::close(fd) };
        return Err(msg);
    }
    let sym = |name: &CStr| -> Result<*mut c_void, String> {
        // SAFETY: looks a symbol up in the handle just opened.
        let p = unsafe { libc::dlsym(handle, name.as_ptr()) };
        if p.is_null() {
            Err(format!("{} missing in the copy", name.to_string_lossy()))
        } else {
            Ok(p)
        }
    };
    // SAFETY: the symbols are the copy's own definitions of the functions declared above,
    // with the same signatures.
    unsafe {
        Ok(Library {
            create: std::mem::transmute::<*mut c_void, CreateContextExt>(sym(
                c"OSMesaCreateContextExt",
            )?),
            make_current: std::mem::transmute::<*mut c_void, MakeCurrent>(sym(
                c"OSMesaMakeCurrent",
            )?),
            destroy: std::mem::transmute::<*mut c_void, DestroyContext>(sym(
                c"OSMesaDestroyContext",
            )?),
        })
    }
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
    lib: &'static Library,
    buffer: Vec<u8>,
    size: i32,
}

// SAFETY: an OSMesa context may be used from any thread as long as it is current on only one
// thread at a time. `OsMesaContext` is only used through `&mut self`, and every use makes it
// current first and releases it after (`release`), so moving it between threads is sound.
unsafe impl Send for OsMesaContext {}

impl OsMesaContext {
    /// A context of render slot `slot` (see the module's notes).
    pub fn new(size: u32, slot: usize) -> Result<Self, CoreError> {
        let lib = library(slot);
        let ctx = unsafe { (lib.create)(GL_RGBA, 24, 8, 0, std::ptr::null_mut()) };
        if ctx.is_null() {
            return Err(CoreError::Render(
                "OSMesaCreateContextExt failed (is libosmesa6 installed?)".into(),
            ));
        }
        Ok(Self {
            ctx,
            lib,
            buffer: vec![0u8; (size * size * 4) as usize],
            size: size as i32,
        })
    }

    /// Makes this context current on the calling thread.
    pub fn make_current(&mut self) -> Result<(), CoreError> {
        let ok = unsafe {
            (self.lib.make_current)(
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

    /// Unbinds this context from the calling thread, through the copy that made it (a copy
    /// only knows of its own contexts).
    pub fn release(&mut self) {
        unsafe {
            (self.lib.make_current)(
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
        unsafe { (self.lib.destroy)(self.ctx) }
    }
}
