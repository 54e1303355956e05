//! `td3fd certs`: the files, their modes, the variables it prints, and what a second run does.
//! What each role's certificate may do is tested on a real server (`replay-server/tests/tls.rs`).

use std::os::unix::fs::PermissionsExt;
use std::process::Command;

const TD3FD: &str = env!("CARGO_BIN_EXE_td3fd");

fn certs(args: &[&str]) -> (bool, String) {
    let out = Command::new(TD3FD).arg("certs").args(args).output().unwrap();
    (out.status.success(), String::from_utf8_lossy(&out.stderr).into_owned())
}

#[test]
fn certs_writes_a_ca_and_one_certificate_per_role_and_never_replaces_them_unasked() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("tls");
    let out_arg = out.display().to_string();
    let (ok, log) = certs(&["--out", &out_arg, "--host", "replay.example", "--host", "10.0.0.7"]);
    assert!(ok, "{log}");
    let mut expected: Vec<(String, u32)> = vec![("ca/ca.crt".into(), 0o644), ("ca/ca.key".into(), 0o600)];
    for role in ["replay-server", "learner", "actor", "operator"] {
        expected.extend([("ca.crt", 0o644), ("tls.crt", 0o644), ("tls.key", 0o600)].map(|(f, m)| (format!("{role}/{f}"), m)));
    }
    let mut written: Vec<String> = walk(&out).into_iter().map(|p| p.strip_prefix(&out).unwrap().display().to_string()).collect();
    written.sort();
    let mut names: Vec<String> = expected.iter().map(|(n, _)| n.to_string()).collect();
    names.sort();
    assert_eq!(written, names, "the CA's directory and one directory per role, nothing else");
    for (name, mode) in &expected {
        let meta = std::fs::metadata(out.join(name)).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(meta.permissions().mode() & 0o777, *mode, "{name}");
    }
    // No role's directory holds the CA's key, and every one trusts the same CA.
    let ca = std::fs::read(out.join("ca/ca.crt")).unwrap();
    for role in ["replay-server", "learner", "actor", "operator"] {
        assert_eq!(std::fs::read(out.join(role).join("ca.crt")).unwrap(), ca, "{role}");
    }
    // The serving roles' files are what the servers load: a server configuration builds from them.
    for role in ["replay-server", "learner"] {
        let dir = out.join(role);
        proto::security::ServerTls::from_files(&dir.join("tls.crt"), &dir.join("tls.key"), Some(&dir.join("ca.crt"))).unwrap();
    }
    for (role, vars) in [("replay-server", 6), ("learner", 6), ("actor", 3), ("operator", 3)] {
        let line = log.lines().find(|l| l.trim_start().starts_with(&format!("{role}:"))).unwrap_or_else(|| panic!("no variables for {role}: {log}"));
        assert_eq!(line.matches("TD3FD_TLS_").count(), vars, "{line}");
    }
    let cert = std::fs::read(out.join("replay-server/tls.crt")).unwrap();

    let (ok, log) = certs(&["--out", &out_arg]);
    assert!(!ok && log.contains("--force"), "a second run must not replace the CA: {log}");
    let (ok, log) = certs(&["--out", &out_arg, "--if-missing"]);
    assert!(ok && log.contains("left as they are"), "{log}");
    assert_eq!(std::fs::read(out.join("replay-server/tls.crt")).unwrap(), cert, "--if-missing left the files alone");

    std::fs::remove_file(out.join("actor/tls.key")).unwrap();
    let (ok, log) = certs(&["--out", &out_arg, "--if-missing"]);
    assert!(!ok && log.contains("ca/ca.crt"), "a partial set is an error, not silently completed: {log}");
    let (ok, log) = certs(&["--out", &out_arg, "--force"]);
    assert!(ok, "{log}");
    assert_ne!(std::fs::read(out.join("replay-server/tls.crt")).unwrap(), cert);
    assert!(out.join("actor/tls.key").exists(), "--force wrote the whole set again");

    let (ok, log) = certs(&["--out", &dir.path().join("bad").display().to_string(), "--host", "not a name!"]);
    assert!(!ok && log.contains("\"not a name!\" is neither"), "{log}");
}

/// Every file under `dir`, recursively.
fn walk(dir: &std::path::Path) -> Vec<std::path::PathBuf> {
    let mut files = Vec::new();
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() { files.extend(walk(&path)) } else { files.push(path) }
    }
    files
}
