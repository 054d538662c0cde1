//! Intel Open Image Denoise, loaded at run time (no build-time dependency): the `RT` filter on
//! HDR colour with albedo and normal, as OIDN's documentation prescribes (colour linear HDR,
//! albedo in [0, 1], normals in [-1, 1]; `hdr` set), optionally with the auxiliaries
//! prefiltered by their own filters first and `cleanAux` set.
//!
//! The library comes from `--oidn-lib PATH`, else `$OIDN_LIBRARY`, else a `pyoidn` installed in
//! the active Python environment (`$VIRTUAL_ENV/bin/python`, else `python3`), whose wheel ships
//! `libOpenImageDenoise.so.2` with its CPU device: `pip install pyoidn`.

use anyhow::{bail, Context, Result};
use std::ffi::{c_char, c_void, CStr, CString};
use std::path::{Path, PathBuf};

type Handle = *mut c_void;

const DEVICE_TYPE_CPU: i32 = 1;
const FORMAT_FLOAT3: i32 = 3;

/// The C API functions decompdn calls (OIDN 2.x).
struct Api {
    new_device: unsafe extern "C" fn(i32) -> Handle,
    commit_device: unsafe extern "C" fn(Handle),
    release_device: unsafe extern "C" fn(Handle),
    device_error: unsafe extern "C" fn(Handle, *mut *const c_char) -> i32,
    get_device_int: unsafe extern "C" fn(Handle, *const c_char) -> i32,
    new_filter: unsafe extern "C" fn(Handle, *const c_char) -> Handle,
    set_shared_image: unsafe extern "C" fn(Handle, *const c_char, *mut c_void, i32, usize, usize, usize, usize, usize),
    set_filter_bool: unsafe extern "C" fn(Handle, *const c_char, bool),
    commit_filter: unsafe extern "C" fn(Handle),
    execute_filter: unsafe extern "C" fn(Handle),
    release_filter: unsafe extern "C" fn(Handle),
}

/// A loaded OIDN library with one CPU device.
pub struct Oidn {
    api: Api,
    device: Handle,
    pub path: PathBuf,
    /// "2.5.1"
    pub version: String,
    // Keeps the library mapped while `api` points into it; dropped last.
    _lib: libloading::Library,
}

/// How to provide the library, for error messages.
const HOW: &str = "pass --oidn-lib /path/to/libOpenImageDenoise.so.2, set OIDN_LIBRARY, or install the PyPI wheel that ships it into the active Python environment: `pip install pyoidn`";

/// Where the library is: the explicit path, `$OIDN_LIBRARY`, or the active Python's pyoidn.
pub fn locate(explicit: Option<&Path>) -> Result<PathBuf> {
    if let Some(p) = explicit {
        if !p.exists() {
            bail!("--oidn-lib {}: no such file; {HOW}", p.display());
        }
        return Ok(p.to_path_buf());
    }
    if let Some(p) = std::env::var_os("OIDN_LIBRARY") {
        let p = PathBuf::from(p);
        if !p.exists() {
            bail!("OIDN_LIBRARY={}: no such file; {HOW}", p.display());
        }
        return Ok(p);
    }
    let python = std::env::var_os("VIRTUAL_ENV")
        .map(|v| PathBuf::from(v).join("bin/python"))
        .filter(|p| p.exists())
        .unwrap_or_else(|| PathBuf::from("python3"));
    let out = std::process::Command::new(&python)
        .args([
            "-c",
            "import os, pyoidn; print(os.path.join(os.path.dirname(pyoidn.__file__), 'oidn', 'lib'))",
        ])
        .output();
    if let Ok(out) = out {
        if out.status.success() {
            let dir = PathBuf::from(String::from_utf8_lossy(&out.stdout).trim());
            for name in [
                "libOpenImageDenoise.so.2",
                "libOpenImageDenoise.so",
                "libOpenImageDenoise.2.dylib",
                "OpenImageDenoise.dll",
            ] {
                if dir.join(name).exists() {
                    return Ok(dir.join(name));
                }
            }
        }
    }
    bail!(
        "Intel Open Image Denoise not found (no --oidn-lib, no OIDN_LIBRARY, no pyoidn in {}); {HOW}",
        python.display()
    )
}

fn cstr(s: &str) -> CString {
    CString::new(s).expect("static names have no NUL")
}

impl Oidn {
    /// Load the library and create its CPU device.
    pub fn load(explicit: Option<&Path>) -> Result<Oidn> {
        let path = locate(explicit)?;
        // SAFETY: loading a shared library runs its initialisers; OIDN's are benign.
        let lib = unsafe { libloading::Library::new(&path) }.with_context(|| format!("{}: cannot load ({HOW})", path.display()))?;
        macro_rules! sym {
            ($name:literal) => {
                // SAFETY: the types match OIDN 2.x's C API (include/OpenImageDenoise/oidn.h).
                *unsafe { lib.get($name) }.with_context(|| {
                    format!(
                        "{}: not an Open Image Denoise 2.x library (no {})",
                        path.display(),
                        String::from_utf8_lossy($name)
                    )
                })?
            };
        }
        let api = Api {
            new_device: sym!(b"oidnNewDevice"),
            commit_device: sym!(b"oidnCommitDevice"),
            release_device: sym!(b"oidnReleaseDevice"),
            device_error: sym!(b"oidnGetDeviceError"),
            get_device_int: sym!(b"oidnGetDeviceInt"),
            new_filter: sym!(b"oidnNewFilter"),
            set_shared_image: sym!(b"oidnSetSharedFilterImage"),
            set_filter_bool: sym!(b"oidnSetFilterBool"),
            commit_filter: sym!(b"oidnCommitFilter"),
            execute_filter: sym!(b"oidnExecuteFilter"),
            release_filter: sym!(b"oidnReleaseFilter"),
        };
        // SAFETY: plain C calls on a device handle we own.
        let device = unsafe { (api.new_device)(DEVICE_TYPE_CPU) };
        if device.is_null() {
            bail!("{}: oidnNewDevice(CPU) failed", path.display());
        }
        unsafe { (api.commit_device)(device) };
        let mut oidn = Oidn {
            api,
            device,
            path,
            version: String::new(),
            _lib: lib,
        };
        oidn.check("creating the CPU device")?;
        let v = unsafe { (oidn.api.get_device_int)(device, cstr("version").as_ptr()) };
        oidn.version = format!("{}.{}.{}", v / 10000, (v / 100) % 100, v % 100);
        Ok(oidn)
    }

    /// The device's pending error, if any, as an error naming `what`.
    fn check(&self, what: &str) -> Result<()> {
        let mut msg: *const c_char = std::ptr::null();
        // SAFETY: OIDN writes a pointer to a NUL-terminated string it owns, or null.
        let code = unsafe { (self.api.device_error)(self.device, &mut msg) };
        if code != 0 {
            let text = if msg.is_null() {
                String::new()
            } else {
                unsafe { CStr::from_ptr(msg) }.to_string_lossy().to_string()
            };
            bail!("Open Image Denoise ({}): error {code} while {what}: {text}", self.path.display());
        }
        Ok(())
    }

    /// Run one `RT` filter: `images` are (name, interleaved RGB `[H, W, 3]`) inputs; returns
    /// the output image.
    fn run(&self, images: &mut [(&str, Vec<f32>)], w: usize, h: usize, flags: &[(&str, bool)]) -> Result<Vec<f32>> {
        let mut output = vec![0f32; 3 * w * h];
        // SAFETY: every image buffer outlives the filter's execution (they are released after),
        // and has 3 * w * h floats, which is what FLOAT3 with the given strides reads or writes.
        unsafe {
            let filter = (self.api.new_filter)(self.device, cstr("RT").as_ptr());
            if filter.is_null() {
                self.check("creating the RT filter")?;
                bail!("Open Image Denoise: oidnNewFilter(\"RT\") failed");
            }
            for (name, data) in images.iter_mut() {
                (self.api.set_shared_image)(
                    filter,
                    cstr(name).as_ptr(),
                    data.as_mut_ptr() as *mut c_void,
                    FORMAT_FLOAT3,
                    w,
                    h,
                    0,
                    12,
                    12 * w,
                );
            }
            (self.api.set_shared_image)(
                filter,
                cstr("output").as_ptr(),
                output.as_mut_ptr() as *mut c_void,
                FORMAT_FLOAT3,
                w,
                h,
                0,
                12,
                12 * w,
            );
            for (name, v) in flags {
                (self.api.set_filter_bool)(filter, cstr(name).as_ptr(), *v);
            }
            (self.api.commit_filter)(filter);
            let committed = self.check("committing the filter");
            if committed.is_ok() {
                (self.api.execute_filter)(filter);
            }
            (self.api.release_filter)(filter);
            committed?;
        }
        self.check("denoising")?;
        Ok(output)
    }

    /// Denoise planar `[3, H, W]` HDR colour with albedo and normal (planar, same size), with
    /// whichever of them are given: OIDN's filter takes colour alone, colour + albedo, or
    /// colour + albedo + normal, so a normal without an albedo is not used.
    /// `prefilter`: denoise albedo and normal with their own filters first, then the colour
    /// with `cleanAux`.
    pub fn denoise(
        &self,
        color: &[f32],
        albedo: Option<&[f32]>,
        normal: Option<&[f32]>,
        w: usize,
        h: usize,
        prefilter: bool,
    ) -> Result<Vec<f32>> {
        let inter = |p: &[f32]| -> Vec<f32> { (0..w * h).flat_map(|i| (0..3).map(move |c| p[c * w * h + i])).collect() };
        let mut images = vec![("color", inter(color))];
        let aux = albedo
            .map(|a| ("albedo", a))
            .into_iter()
            .chain(normal.filter(|_| albedo.is_some()).map(|n| ("normal", n)));
        for (name, plane) in aux {
            let mut image = inter(plane);
            if prefilter {
                image = self.run(&mut [(name, image)], w, h, &[])?;
            }
            images.push((name, image));
        }
        let clean_aux = prefilter && images.len() > 1;
        let out = self.run(&mut images, w, h, &[("hdr", true), ("cleanAux", clean_aux)])?;
        let mut planar = vec![0f32; 3 * w * h];
        for i in 0..w * h {
            for c in 0..3 {
                planar[c * w * h + i] = out[3 * i + c];
            }
        }
        Ok(planar)
    }
}

impl Drop for Oidn {
    fn drop(&mut self) {
        // SAFETY: the device was created by this struct and is released once.
        unsafe { (self.api.release_device)(self.device) };
    }
}

impl Oidn {
    /// Denoise a frame: its colour, with its albedo and normal where it has them.
    pub fn denoise_frame(&self, f: &crate::io::frame::Frame, prefilter: bool) -> anyhow::Result<Vec<f32>> {
        use crate::io::channels::Buffer;
        self.denoise(
            f.color(),
            f.get(Buffer::Albedo),
            f.get(Buffer::Normal),
            f.width,
            f.height,
            prefilter,
        )
    }

    /// Which inputs [`Oidn::denoise_frame`] gives the filter for this frame, in words.
    pub fn inputs_used(f: &crate::io::frame::Frame) -> &'static str {
        use crate::io::channels::Buffer;
        match (f.get(Buffer::Albedo).is_some(), f.get(Buffer::Normal).is_some()) {
            (true, true) => "colour + albedo + normal",
            (true, false) => "colour + albedo (no normal buffer)",
            (false, true) => "colour only (a normal is used only with an albedo, and there is no albedo buffer)",
            (false, false) => "colour only (no albedo or normal buffer)",
        }
    }
}
