//! Files written so that a crash or a kill never leaves a half-written one: the bytes go to a
//! temporary file in the target's folder, are synced, and the file is renamed into place.
//! Every result, config and metadata file of d3d is written through [`write_atomic`].

use std::io::Write;
use std::path::{Path, PathBuf};

/// The folder a file at `path` goes in (`.` for a bare file name), where its temporary file is
/// made.
pub fn folder_of(path: &Path) -> &Path {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    }
}

/// Writes `bytes` to `path` atomically (temp file in the same folder, fsync, rename),
/// creating the folder if needed. What is at `path` decides how ([`Output`]): a symlink is
/// followed (its target is replaced, the link stays), a device or FIFO is written through, a
/// folder is an error.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let out = Output::new(path)?;
    let mut tmp = out.temp("", ".tmp")?;
    tmp.write_all(bytes)?;
    out.commit(tmp)
}

/// Where an output file goes, decided once before it is written.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Output {
    /// A regular file, or nothing yet, at this path (a symlink's final target): written to a
    /// temp file beside it, synced, renamed over it.
    Replace(PathBuf),
    /// A device, FIFO or socket: the bytes are written into it; it is never unlinked.
    Through(PathBuf),
}

impl Output {
    /// The output at `path`, following symlinks (also dangling ones: their target is made).
    pub fn new(path: &Path) -> std::io::Result<Self> {
        let mut p = path.to_path_buf();
        for _ in 0..40 {
            let meta = match std::fs::symlink_metadata(&p) {
                Ok(m) => m,
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Self::Replace(p)),
                Err(e) => return Err(e),
            };
            let kind = meta.file_type();
            if kind.is_symlink() {
                let to = std::fs::read_link(&p)?;
                p = if to.is_relative() {
                    folder_of(&p).join(to)
                } else {
                    to
                };
            } else if kind.is_dir() {
                return Err(std::io::Error::new(
                    std::io::ErrorKind::IsADirectory,
                    "is a folder, not a file",
                ));
            } else if kind.is_file() {
                return Ok(Self::Replace(p));
            } else {
                return Ok(Self::Through(p));
            }
        }
        Err(std::io::Error::other("too many levels of symbolic links"))
    }

    /// The path the bytes end up at.
    pub fn path(&self) -> &Path {
        match self {
            Self::Replace(p) | Self::Through(p) => p,
        }
    }

    /// A temp file to write the output into: beside a replaced file (so the rename stays on
    /// one file system; the folder is made if needed), in the system's temp folder for a
    /// device or FIFO.
    pub fn temp(&self, prefix: &str, suffix: &str) -> std::io::Result<tempfile::NamedTempFile> {
        match self {
            Self::Replace(p) => {
                let dir = folder_of(p);
                std::fs::create_dir_all(dir)?;
                temp_in(dir, prefix, suffix)
            }
            Self::Through(_) => temp_in(&std::env::temp_dir(), prefix, suffix),
        }
    }

    /// Puts the written temp file in place: synced and renamed over a replaced file, or
    /// copied into a device or FIFO (and then removed).
    pub fn commit(&self, tmp: tempfile::NamedTempFile) -> std::io::Result<()> {
        tmp.as_file().sync_all()?;
        match self {
            Self::Replace(p) => {
                tmp.persist(p).map_err(|e| e.error)?;
                Ok(())
            }
            Self::Through(p) => {
                let mut from = std::fs::File::open(tmp.path())?;
                let mut to = std::fs::OpenOptions::new().write(true).open(p)?;
                std::io::copy(&mut from, &mut to)?;
                to.flush()
            }
        }
    }
}

/// How the names of d3d's temp files begin, so that those a kill left behind are known as such
/// ([`remove_stale_temps`]).
pub const TEMP_PREFIX: &str = ".d3d-tmp";

/// A temporary file in `dir` to be renamed over a result, named [`TEMP_PREFIX`] + `prefix` +
/// random + `suffix`: `tempfile`'s are private (0600); this one gets the mode of any new file
/// (0666 less the umask), which the renamed result keeps.
pub fn temp_in(dir: &Path, prefix: &str, suffix: &str) -> std::io::Result<tempfile::NamedTempFile> {
    let mut builder = tempfile::Builder::new();
    let prefix = format!("{TEMP_PREFIX}{prefix}");
    builder.prefix(&prefix).suffix(suffix);
    #[cfg(unix)]
    builder.permissions(std::os::unix::fs::PermissionsExt::from_mode(0o666));
    builder.tempfile_in(dir)
}

/// Removes the temp files (regular files named [`TEMP_PREFIX`]…) in `dir` that a killed writer
/// left. Only the holder of `dir`'s [`DirLock`] may call it: another writer's temp file is in
/// use until it is renamed.
pub fn remove_stale_temps(dir: &Path) -> std::io::Result<()> {
    for entry in std::fs::read_dir(dir)? {
        let entry = entry?;
        let stale = entry.file_name().to_string_lossy().starts_with(TEMP_PREFIX)
            && entry.file_type()?.is_file();
        if stale {
            std::fs::remove_file(entry.path())?;
        }
    }
    Ok(())
}

/// The lock file of a folder ([`DirLock`]).
pub const LOCK_FILE: &str = ".lock";

/// An exclusive lock on a folder that one process writes (a run folder, a sweep's `out`):
/// `flock` on `<dir>/.lock`, which holds the owner's pid. The kernel releases it when the
/// holder drops it or dies, so a killed run never leaves its folder locked.
#[derive(Debug)]
pub struct DirLock {
    _file: std::fs::File,
}

/// Why a folder could not be locked.
#[derive(Debug, thiserror::Error)]
pub enum LockError {
    #[error(
        "in use by another d3d process (pid {pid}); wait for it to end, or use another folder"
    )]
    Held { pid: String },
    #[error(transparent)]
    Io(#[from] std::io::Error),
}

impl DirLock {
    /// Locks `dir` (made if needed), or says which process holds it.
    pub fn acquire(dir: &Path) -> Result<Self, LockError> {
        std::fs::create_dir_all(dir)?;
        let mut file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(dir.join(LOCK_FILE))?;
        match file.try_lock() {
            Ok(()) => {}
            Err(std::fs::TryLockError::WouldBlock) => {
                let mut pid = String::new();
                std::io::Read::read_to_string(&mut file, &mut pid)?;
                let pid = pid.trim();
                return Err(LockError::Held {
                    pid: if pid.is_empty() { "unknown" } else { pid }.to_string(),
                });
            }
            Err(std::fs::TryLockError::Error(e)) => return Err(e.into()),
        }
        file.set_len(0)?;
        file.write_all(format!("{}\n", std::process::id()).as_bytes())?;
        file.flush()?;
        Ok(Self { _file: file })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_lock_on_a_folder_names_the_holder() {
        let dir = tempfile::tempdir().expect("tmp");
        let first = DirLock::acquire(dir.path()).expect("lock");
        let e = DirLock::acquire(dir.path()).expect_err("held");
        let pid = std::process::id().to_string();
        assert!(e.to_string().contains(&format!("pid {pid}")), "{e}");
        drop(first);
        let again = DirLock::acquire(dir.path());
        assert!(again.is_ok(), "released on drop: {again:?}");
    }

    #[cfg(unix)]
    #[test]
    fn outputs_follow_symlinks_and_write_through_fifos() {
        let dir = tempfile::tempdir().expect("tmp");
        let target = dir.path().join("real.json");
        let link = dir.path().join("link.json");
        std::os::unix::fs::symlink("real.json", &link).expect("symlink");
        write_atomic(&link, b"one").expect("through a dangling link");
        write_atomic(&link, b"two").expect("again");
        assert!(std::fs::symlink_metadata(&link)
            .expect("meta")
            .file_type()
            .is_symlink());
        assert_eq!(std::fs::read(&target).expect("read"), b"two");
        let e = write_atomic(dir.path(), b"x").expect_err("a folder");
        assert_eq!(e.kind(), std::io::ErrorKind::IsADirectory);
        // /dev/null stays a device (a rename would have replaced it by a file, as root)
        write_atomic(Path::new("/dev/null"), b"gone").expect("write through");
        let null = std::fs::metadata("/dev/null").expect("meta");
        assert!(!null.is_file());
        let fifo = dir.path().join("fifo");
        let c = std::ffi::CString::new(fifo.to_str().expect("utf-8")).expect("cstr");
        // SAFETY: mkfifo reads a valid NUL-terminated path
        assert_eq!(unsafe { libc_mkfifo(c.as_ptr(), 0o600) }, 0);
        let reader = {
            let fifo = fifo.clone();
            std::thread::spawn(move || std::fs::read(&fifo).expect("read fifo"))
        };
        write_atomic(&fifo, b"through").expect("fifo");
        assert_eq!(reader.join().expect("reader"), b"through");
        assert!(!std::fs::metadata(&fifo).expect("meta").is_file());
        let names: Vec<_> = std::fs::read_dir(dir.path())
            .expect("ls")
            .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
            .collect();
        assert!(names.iter().all(|n| !n.ends_with(".tmp")), "{names:?}");
    }

    #[cfg(unix)]
    extern "C" {
        #[link_name = "mkfifo"]
        fn libc_mkfifo(path: *const std::ffi::c_char, mode: u32) -> i32;
    }

    #[test]
    fn replaces_the_file_and_leaves_no_temp_behind() {
        let dir = tempfile::tempdir().expect("tmp");
        let p = dir.path().join("sub").join("a.json");
        write_atomic(&p, b"one").expect("write");
        write_atomic(&p, b"two").expect("rewrite");
        assert_eq!(std::fs::read(&p).expect("read"), b"two");
        let names: Vec<_> = std::fs::read_dir(p.parent().expect("dir"))
            .expect("ls")
            .map(|e| e.expect("entry").file_name())
            .collect();
        assert_eq!(names, ["a.json"]);
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let mode = std::fs::metadata(&p).expect("meta").permissions().mode();
            assert_ne!(
                mode & 0o044,
                0,
                "an ordinary file, not a private temp file: {mode:o}"
            );
        }
        // a folder in the way is an error, not a panic
        assert!(write_atomic(dir.path(), b"x").is_err());
    }
}
