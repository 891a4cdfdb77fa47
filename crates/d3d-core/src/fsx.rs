//! Files written so that a crash or a kill never leaves a half-written one: the bytes go to a
//! temporary file in the target's folder, are synced, and the file is renamed into place.
//! Every result, config and metadata file of d3d is written through [`write_atomic`].

use std::io::Write;
use std::path::Path;

/// The folder a file at `path` goes in (`.` for a bare file name), where its temporary file is
/// made.
pub fn folder_of(path: &Path) -> &Path {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    }
}

/// Writes `bytes` to `path` atomically (temp file in the same folder, fsync, rename),
/// creating the folder if needed.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let dir = folder_of(path);
    std::fs::create_dir_all(dir)?;
    let mut tmp = temp_in(dir, "", ".tmp")?;
    tmp.write_all(bytes)?;
    tmp.as_file().sync_all()?;
    tmp.persist(path).map_err(|e| e.error)?;
    Ok(())
}

/// A temporary file in `dir` to be renamed over a result: `tempfile`'s are private (0600); this
/// one gets the mode of any new file (0666 less the umask), which the renamed result keeps.
pub fn temp_in(dir: &Path, prefix: &str, suffix: &str) -> std::io::Result<tempfile::NamedTempFile> {
    let mut builder = tempfile::Builder::new();
    builder.prefix(prefix).suffix(suffix);
    #[cfg(unix)]
    builder.permissions(std::os::unix::fs::PermissionsExt::from_mode(0o666));
    builder.tempfile_in(dir)
}

#[cfg(test)]
mod tests {
    use super::*;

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
