//! `td3fd certs`: the files, their modes, and what a second run does.

use std::os::unix::fs::PermissionsExt;
use std::process::Command;

const TD3FD: &str = env!("CARGO_BIN_EXE_td3fd");

fn certs(args: &[&str]) -> (bool, String) {
    let out = Command::new(TD3FD).arg("certs").args(args).output().unwrap();
    (out.status.success(), String::from_utf8_lossy(&out.stderr).into_owned())
}

#[test]
fn certs_writes_a_ca_and_a_certificate_and_never_replaces_them_unasked() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("tls");
    let out_arg = out.display().to_string();
    let (ok, log) = certs(&["--out", &out_arg, "--host", "replay.example", "--host", "10.0.0.7"]);
    assert!(ok, "{log}");
    for (name, mode) in [("ca.crt", 0o644), ("ca.key", 0o600), ("tls.crt", 0o644), ("tls.key", 0o600)] {
        let meta = std::fs::metadata(out.join(name)).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(meta.permissions().mode() & 0o777, mode, "{name}");
    }
    // The files are what the servers load: a server configuration builds from them.
    proto::security::ServerTls::from_files(&out.join("tls.crt"), &out.join("tls.key"), Some(&out.join("ca.crt"))).unwrap();
    let cert = std::fs::read(out.join("tls.crt")).unwrap();

    let (ok, log) = certs(&["--out", &out_arg]);
    assert!(!ok && log.contains("--force"), "a second run must not replace the CA: {log}");
    let (ok, log) = certs(&["--out", &out_arg, "--if-missing"]);
    assert!(ok && log.contains("left as they are"), "{log}");
    assert_eq!(std::fs::read(out.join("tls.crt")).unwrap(), cert, "--if-missing left the files alone");

    std::fs::remove_file(out.join("tls.key")).unwrap();
    let (ok, log) = certs(&["--out", &out_arg, "--if-missing"]);
    assert!(!ok && log.contains("ca.crt"), "a partial set is an error, not silently completed: {log}");
    let (ok, log) = certs(&["--out", &out_arg, "--force"]);
    assert!(ok, "{log}");
    assert_ne!(std::fs::read(out.join("tls.crt")).unwrap(), cert);

    let (ok, log) = certs(&["--out", &dir.path().join("bad").display().to_string(), "--host", "not a name!"]);
    assert!(!ok && log.contains("\"not a name!\" is neither"), "{log}");
}
