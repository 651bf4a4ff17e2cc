//! Output of depsim results: ParaView files (`.vtu` meshes with quadratic
//! tetrahedra and `.pvd` time-series indices) and PNG pictures of mid-plane
//! slices (filled colour maps with isolines, or with arrows); the lock that keeps one
//! writer per output folder (`lock`).
//!
//! Every file is written whole: the data goes to a temporary file in the
//! destination directory, which is then renamed over the destination, so a
//! reader never sees a half-written file.
//!
//! This module depends only on external crates (`vtkio`, `plotters`) and on
//! paths inside `crate::output`.

pub mod lock;
pub mod plot;
pub mod vtu;

pub use lock::{LockError, OutputLock, LOCK_FILE};
pub use plot::{
    figure_size, plot_arrows, plot_isolines, plot_lines, Curve, ElectrodeMark, Grid2, LinePlot,
    Overlay, ParticleMark, VMarker, LINE_FIGURE_SIZE,
};
pub use vtu::{write_pvd, write_vtu, CellData, PointData};

use std::io;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

/// The operating system's error inside a library's error (a full disk: "No space left on
/// device (os error 28)"), else the library's own message prefixed by `what`: the line a user
/// reads, not the nested Debug form of the error chain.
pub(crate) fn plain_io_error(e: &(dyn std::error::Error + 'static), what: &str) -> io::Error {
    let mut cur = Some(e);
    while let Some(err) = cur {
        if let Some(io) = err.downcast_ref::<io::Error>() {
            return io::Error::new(io.kind(), io.to_string());
        }
        cur = err.source();
    }
    io::Error::other(format!("{what}: {e}"))
}

/// A temporary path in the same directory as `path`, unique within this
/// process. When `keep_extension` is true the temporary name ends in the
/// same extension as `path` (some encoders choose the format from it).
pub(crate) fn temp_path(path: &Path, keep_extension: bool) -> io::Result<PathBuf> {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let name = path.file_name().ok_or_else(|| {
        io::Error::new(
            io::ErrorKind::InvalidInput,
            format!("not a file path: {}", path.display()),
        )
    })?;
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    let mut tmp = format!(
        ".{}.tmp-{}-{}",
        name.to_string_lossy(),
        std::process::id(),
        n
    );
    if keep_extension {
        if let Some(ext) = path.extension() {
            tmp.push('.');
            tmp.push_str(&ext.to_string_lossy());
        }
    }
    Ok(path.with_file_name(tmp))
}

/// Runs `write` on a temporary file next to `path`, then renames it to
/// `path`. The temporary file is removed if anything fails.
pub(crate) fn write_atomically<F>(path: &Path, keep_extension: bool, write: F) -> io::Result<()>
where
    F: FnOnce(&Path) -> io::Result<()>,
{
    let tmp = temp_path(path, keep_extension)?;
    let result = write(&tmp).and_then(|()| std::fs::rename(&tmp, path));
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

pub(crate) fn invalid_input(msg: impl Into<String>) -> io::Error {
    io::Error::new(io::ErrorKind::InvalidInput, msg.into())
}
