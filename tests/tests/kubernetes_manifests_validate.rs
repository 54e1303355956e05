//! The Kubernetes manifests of `deploy/k8s` validate against the Kubernetes API schemas
//! (PyPI `kubernetes-validate`, strict: unknown fields are errors) of a pinned version; every
//! manifest in the folder is one of the kustomization's resources; and the validator does reject
//! a broken manifest, so a pass means something.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The Kubernetes version whose schemas the manifests are checked against.
const KUBERNETES_VERSION: &str = "1.33.0";

fn k8s_dir() -> PathBuf {
    tests::repo_root().join("deploy/k8s")
}

fn validate(files: &[PathBuf]) -> Output {
    let validator = tests::repo_root().join(".venv/bin/kubernetes-validate");
    assert!(validator.exists(), "{} is missing: run scripts/setup.sh", validator.display());
    Command::new(&validator).args(["--strict", "--kubernetes-version", KUBERNETES_VERSION]).args(files).output().unwrap()
}

/// The `resources:` entries of kustomization.yaml.
fn kustomization_resources(dir: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(dir.join("kustomization.yaml")).unwrap();
    let mut resources = Vec::new();
    let mut inside = false;
    for line in text.lines() {
        if line.starts_with("resources:") {
            inside = true;
        } else if inside {
            match line.trim_start().strip_prefix("- ") {
                Some(entry) if line.starts_with(' ') => resources.push(entry.trim().to_string()),
                _ if line.trim().is_empty() || line.trim_start().starts_with('#') => {}
                _ => inside = false,
            }
        }
    }
    resources
}

#[test]
fn manifests_validate_and_are_all_in_the_kustomization() {
    let dir = k8s_dir();
    let resources = kustomization_resources(&dir);
    let mut manifests: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".yaml") && n != "kustomization.yaml")
        .collect();
    manifests.sort();
    let mut listed = resources.clone();
    listed.sort();
    assert_eq!(manifests, listed, "every manifest in deploy/k8s is a kustomization resource, and only those");

    let out = validate(&resources.iter().map(|r| dir.join(r)).collect::<Vec<_>>());
    let report = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "kubernetes-validate failed:\n{report}");
    for kind in [
        "namespace/td3fd",
        "configmap/td3fd-config",
        "statefulset/replay-server",
        "statefulset/learner",
        "deployment/actor",
        "service/replay-server",
        "service/learner",
    ] {
        assert!(report.contains(&format!("passed for resource {kind}")), "{kind} was not validated:\n{report}");
    }
}

#[test]
fn the_validator_rejects_a_broken_manifest() {
    let broken = tempfile_path("broken-actor.yaml");
    let actor = std::fs::read_to_string(k8s_dir().join("actor.yaml")).unwrap();
    // A misspelt field and a replica count that is not a number.
    std::fs::write(&broken, actor.replace("replicas: 2", "replicas: two").replace("terminationGracePeriodSeconds", "terminationGraceSeconds")).unwrap();
    let out = validate(std::slice::from_ref(&broken));
    assert!(!out.status.success(), "a broken manifest passed:\n{}", String::from_utf8_lossy(&out.stdout));
    let _ = std::fs::remove_file(&broken);
}

fn tempfile_path(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("td3fd-{}-{name}", std::process::id()))
}

/// The ConfigMap's `td3fd.toml` is `deploy/td3fd.toml`, line for line: Kubernetes runs the cluster
/// on the same file as compose and `td3fd train`.
#[test]
fn the_configmap_holds_the_deployed_cluster_file() {
    let config_map = std::fs::read_to_string(k8s_dir().join("config.yaml")).unwrap();
    let mut lines = config_map.lines().skip_while(|l| l.trim_end() != "  td3fd.toml: |").skip(1);
    let mut embedded = String::new();
    for line in lines.by_ref() {
        if !line.is_empty() && !line.starts_with("    ") {
            break;
        }
        embedded.push_str(line.strip_prefix("    ").unwrap_or(line));
        embedded.push('\n');
    }
    let deployed = std::fs::read_to_string(tests::repo_root().join("deploy/td3fd.toml")).unwrap();
    assert!(!embedded.trim().is_empty(), "config.yaml has no td3fd.toml key");
    assert_eq!(embedded.trim_end(), deployed.trim_end(), "deploy/k8s/config.yaml's td3fd.toml differs from deploy/td3fd.toml");
}
