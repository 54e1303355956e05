//! Records the commit the binary is built from (`TD3FD_COMMIT`: `git describe --always
//! --dirty`, or `unknown` outside a git checkout), so that a run directory can name it.

use std::process::Command;

fn main() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let git = |args: &[&str]| {
        Command::new("git")
            .arg("-C")
            .arg(&root)
            .args(args)
            .output()
            .ok()
            .filter(|o| o.status.success())
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
    };
    let commit = git(&["describe", "--always", "--dirty", "--abbrev=12"]).unwrap_or_else(|| "unknown".into());
    println!("cargo:rustc-env=TD3FD_COMMIT={commit}");
    // A new commit, a checkout or staged changes rebuild this; edits to files alone do not, so
    // `-dirty` is as of the last time one of these changed.
    if let Some(dir) = git(&["rev-parse", "--git-dir"]) {
        let dir = if std::path::Path::new(&dir).is_absolute() { std::path::PathBuf::from(dir) } else { root.join(dir) };
        let reference = git(&["symbolic-ref", "-q", "HEAD"]);
        let files = ["HEAD", "index", "packed-refs"].into_iter().map(String::from).chain(reference);
        // A listed file that does not exist would rerun this on every build.
        for file in files.map(|f| dir.join(f)).filter(|f| f.exists()) {
            println!("cargo:rerun-if-changed={}", file.display());
        }
    }
    println!("cargo:rerun-if-changed=build.rs");
}
