//! The cell's iceoryx2 root is its user's alone: `cell-controller` refuses to start on one
//! other users may enter or that another user owns, and says which root and why. Needs the
//! workspace's binaries built (`cargo build --workspace --bins`).

use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use markcell_tests::{cell_controller_path, die_with_parent, instance_name};

/// Longer than a refusal at start takes on a loaded machine.
const DEADLINE: Duration = Duration::from_secs(60);

fn scratch_root(tag: &str) -> PathBuf {
    let p = std::env::temp_dir().join(format!("markcell-root-test-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&p);
    std::fs::create_dir(&p).expect("make the root");
    p
}

/// `cell-controller` on root `root`: its exit status and what it wrote to stderr; killed (and
/// the test failed) if it is still running at [`DEADLINE`].
fn controller_on_root(root: &Path, tag: &str) -> (std::process::ExitStatus, String) {
    let mut cmd = Command::new(cell_controller_path());
    cmd.args(["--instance", &instance_name("root", tag)])
        .env("MARKCELL_SHM_ROOT", root)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
    die_with_parent(&mut cmd);
    let mut child = cmd.spawn().expect("start cell-controller");
    let end = Instant::now() + DEADLINE;
    let status = loop {
        if let Some(s) = child.try_wait().expect("wait for cell-controller") {
            break s;
        }
        if Instant::now() > end {
            let _ = child.kill();
            panic!(
                "cell-controller started on an unsafe root {}",
                root.display()
            );
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let mut err = String::new();
    if let Some(mut e) = child.stderr.take() {
        use std::io::Read;
        let _ = e.read_to_string(&mut err);
    }
    (status, err)
}

#[test]
fn a_controller_refuses_a_root_other_users_may_enter() {
    let root = scratch_root("open");
    std::fs::set_permissions(&root, std::fs::Permissions::from_mode(0o755)).unwrap();
    let (status, err) = controller_on_root(&root, "open");
    assert!(!status.success(), "it started: {err}");
    for want in [root.to_str().unwrap(), "mode 755", "700"] {
        assert!(
            err.contains(want),
            "its error does not say {want:?}:\n{err}"
        );
    }
    std::fs::remove_dir_all(&root).unwrap();
}

#[test]
fn a_controller_refuses_a_root_another_user_owns() {
    // SAFETY: geteuid has no preconditions.
    if unsafe { libc::geteuid() } != 0 {
        eprintln!("skipped: making a root owned by another user needs root");
        return;
    }
    let root = scratch_root("theirs");
    std::fs::set_permissions(&root, std::fs::Permissions::from_mode(0o700)).unwrap();
    std::os::unix::fs::chown(&root, Some(65534), Some(65534)).expect("chown to nobody");
    let (status, err) = controller_on_root(&root, "theirs");
    assert!(!status.success(), "it started: {err}");
    for want in [root.to_str().unwrap(), "owned by user 65534"] {
        assert!(
            err.contains(want),
            "its error does not say {want:?}:\n{err}"
        );
    }
    std::fs::remove_dir_all(&root).unwrap();
}
