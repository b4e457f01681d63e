//! The cell's private iceoryx2 root: the directory under which iceoryx2 keeps its nodes' and
//! services' files. iceoryx2's default, `/tmp/iceoryx2/`, is shared by every user of the
//! machine, so any of them could list, open or remove the cell's services. The cell's root is
//! a directory of its user's alone (mode 0700, owned by that user, not a symbolic link); a
//! process refuses to start on one that is not.

use std::fs::{self, DirBuilder};
use std::io::ErrorKind;
use std::os::unix::fs::{DirBuilderExt, MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};

/// The environment variable that moves the root (an absolute path), for tests and for cells
/// whose `/tmp` is not the place.
pub const ROOT_ENV: &str = "MARKCELL_SHM_ROOT";

/// Longest root path accepted (iceoryx2 appends its own file names to it).
const MAX_ROOT_LEN: usize = 200;

/// Why a root cannot be used; the message names the path.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum RootError {
    #[error("iceoryx2 root {path:?}: {why}")]
    Unsafe { path: PathBuf, why: String },
}

/// The root this process uses: `$MARKCELL_SHM_ROOT`, or `/tmp/markcell-<uid>/`; created
/// (0700) when missing, and checked.
pub fn private_root() -> Result<PathBuf, RootError> {
    // SAFETY: geteuid has no preconditions and cannot fail.
    let euid = unsafe { libc::geteuid() };
    let path = match std::env::var_os(ROOT_ENV) {
        Some(p) => PathBuf::from(p),
        None => PathBuf::from(format!("/tmp/markcell-{euid}")),
    };
    ensure_root(&path, euid)?;
    Ok(path)
}

/// Creates `path` (0700) if missing, then checks it is a directory of user `uid` alone.
pub fn ensure_root(path: &Path, uid: u32) -> Result<(), RootError> {
    let refuse = |why: String| RootError::Unsafe {
        path: path.to_owned(),
        why,
    };
    let text = path
        .to_str()
        .ok_or_else(|| refuse("not valid UTF-8".into()))?;
    if !path.is_absolute() {
        return Err(refuse("not an absolute path".into()));
    }
    if text.len() > MAX_ROOT_LEN {
        return Err(refuse(format!("longer than {MAX_ROOT_LEN} bytes")));
    }
    match DirBuilder::new().mode(0o700).create(path) {
        Ok(()) => {}
        Err(e) if e.kind() == ErrorKind::AlreadyExists => {}
        Err(e) => return Err(refuse(format!("cannot create it: {e}"))),
    }
    let meta = fs::symlink_metadata(path).map_err(|e| refuse(format!("cannot read it: {e}")))?;
    check_root(&meta, uid).map_err(refuse)
}

/// Is `meta` a directory that user `uid` owns and nobody else may enter?
fn check_root(meta: &fs::Metadata, uid: u32) -> Result<(), String> {
    if meta.file_type().is_symlink() {
        return Err("a symbolic link: the root must be a directory itself".into());
    }
    if !meta.is_dir() {
        return Err("not a directory".into());
    }
    if meta.uid() != uid {
        return Err(format!(
            "owned by user {}, not by this process's user {uid}: another user's cell, or \
             made by someone else to take this one's messages; use a root of your own \
             ({ROOT_ENV})",
            meta.uid()
        ));
    }
    let mode = meta.permissions().mode() & 0o777;
    if mode & 0o077 != 0 {
        return Err(format!(
            "mode {mode:o}: other users may enter it; it must be 700 (chmod 700 it)"
        ));
    }
    Ok(())
}

/// The root as iceoryx2 takes it (with a trailing `/`).
pub(crate) fn iceoryx2_root_bytes(path: &Path) -> Vec<u8> {
    let mut bytes = path.as_os_str().as_encoded_bytes().to_vec();
    if bytes.last() != Some(&b'/') {
        bytes.push(b'/');
    }
    bytes
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(tag: &str) -> PathBuf {
        let p = std::env::temp_dir().join(format!("markcell-root-{tag}-{}", std::process::id()));
        let _ = fs::remove_dir_all(&p);
        p
    }

    fn me() -> u32 {
        // SAFETY: as in `private_root`.
        unsafe { libc::geteuid() }
    }

    #[test]
    fn a_missing_root_is_made_private() {
        let p = scratch("missing");
        ensure_root(&p, me()).unwrap();
        let mode = fs::metadata(&p).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o700);
        // And taken again as it is.
        ensure_root(&p, me()).unwrap();
        fs::remove_dir_all(&p).unwrap();
    }

    #[test]
    fn a_root_others_may_enter_is_refused_naming_its_mode() {
        let p = scratch("open");
        fs::create_dir(&p).unwrap();
        fs::set_permissions(&p, fs::Permissions::from_mode(0o755)).unwrap();
        let e = ensure_root(&p, me()).unwrap_err().to_string();
        assert!(
            e.contains("mode 755") && e.contains(p.to_str().unwrap()),
            "{e}"
        );
        fs::remove_dir_all(&p).unwrap();
    }

    #[test]
    fn a_root_of_another_user_is_refused_naming_the_owner() {
        let p = scratch("other");
        ensure_root(&p, me()).unwrap();
        let e = ensure_root(&p, me() + 1).unwrap_err().to_string();
        assert!(e.contains(&format!("owned by user {}", me())), "{e}");
        fs::remove_dir_all(&p).unwrap();
    }

    #[test]
    fn a_link_a_file_or_a_relative_path_is_no_root() {
        let dir = scratch("link");
        ensure_root(&dir, me()).unwrap();
        let link = dir.with_extension("ln");
        let _ = fs::remove_file(&link);
        std::os::unix::fs::symlink(&dir, &link).unwrap();
        let e = ensure_root(&link, me()).unwrap_err().to_string();
        assert!(e.contains("symbolic link"), "{e}");
        let file = dir.join("file");
        fs::write(&file, b"").unwrap();
        assert!(
            ensure_root(&file, me())
                .unwrap_err()
                .to_string()
                .contains("not a directory")
        );
        assert!(
            ensure_root(Path::new("relative/root"), me())
                .unwrap_err()
                .to_string()
                .contains("absolute")
        );
        fs::remove_file(&link).unwrap();
        fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn iceoryx2_gets_the_root_with_a_trailing_slash() {
        assert_eq!(iceoryx2_root_bytes(Path::new("/tmp/x")), b"/tmp/x/");
        assert_eq!(iceoryx2_root_bytes(Path::new("/tmp/x/")), b"/tmp/x/");
    }
}
