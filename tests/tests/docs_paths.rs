//! The documents are a map, so what they point at must be there: every repository path that
//! ARCHITECTURE.md names (in backticks, or as a file of a crate's code block), and every relative
//! link of the README, ARCHITECTURE.md and the guides.

use std::path::{Path, PathBuf};

fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("tests/ sits in the repository").to_path_buf()
}

/// The texts between backticks, with the line they start on.
fn backticked(text: &str) -> Vec<(usize, &str)> {
    let mut spans = Vec::new();
    for (number, line) in text.lines().enumerate() {
        let mut parts = line.split('`');
        parts.next();
        while let (Some(inside), Some(_)) = (parts.next(), parts.next()) {
            spans.push((number + 1, inside));
        }
    }
    spans
}

/// A backticked text that names a repository path: path characters only, a `/` in it, and not a
/// Gymnasium id, a URL, an absolute or generated path, or a pattern.
fn names_a_path(text: &str) -> bool {
    let path_chars = text.chars().all(|c| c.is_ascii_alphanumeric() || "._-/".contains(c));
    let not_a_path = ["td3fd/", "http", "/", "-", ".venv", "runs/", "target/", "kubernetes.io/"];
    path_chars && text.contains('/') && !not_a_path.iter().any(|p| text.starts_with(p))
}

/// The files listed in the code block under each `### `crate/`` heading: the first word of a
/// line that ends in a source extension, relative to that crate's `src/` (or the crate itself).
fn crate_files(text: &str) -> Vec<(usize, String, String)> {
    let mut files = Vec::new();
    let (mut folder, mut in_block) = (None::<String>, false);
    for (number, line) in text.lines().enumerate() {
        if let Some(heading) = line.strip_prefix("### `").and_then(|h| h.strip_suffix("/`")) {
            folder = Some(heading.to_string());
        } else if line.starts_with("## ") {
            folder = None;
        } else if line.starts_with("```") {
            in_block = !in_block;
        } else if let (true, Some(folder)) = (in_block, &folder) {
            let Some(word) = line.split_whitespace().next() else { continue };
            if [".rs", ".py", ".proto"].iter().any(|e| word.ends_with(e)) && !line.starts_with(' ') {
                files.push((number + 1, folder.clone(), word.to_string()));
            }
        }
    }
    files
}

/// The relative targets of markdown links, `[text](target)`, without their `#anchor`.
fn relative_links(text: &str) -> Vec<&str> {
    text.split("](")
        .skip(1)
        .filter_map(|rest| rest.split(')').next())
        .map(|target| target.split('#').next().unwrap_or_default())
        .filter(|target| !target.is_empty() && !target.contains("://") && !target.starts_with("mailto:"))
        .collect()
}

#[test]
fn every_path_architecture_names_exists() {
    let root = repo_root();
    let text = std::fs::read_to_string(root.join("ARCHITECTURE.md")).unwrap();
    let mut missing = Vec::new();
    let named: Vec<_> = backticked(&text).into_iter().filter(|(_, t)| names_a_path(t)).collect();
    assert!(named.len() > 30, "the parser found only {} paths in ARCHITECTURE.md", named.len());
    for (line, path) in named {
        if !root.join(path.trim_end_matches('/')).exists() {
            missing.push(format!("line {line}: `{path}`"));
        }
    }
    let files = crate_files(&text);
    assert!(files.len() > 20, "the parser found only {} crate files in ARCHITECTURE.md", files.len());
    for (line, folder, file) in files {
        let (in_src, in_crate) = (root.join(&folder).join("src").join(&file), root.join(&folder).join(&file));
        if !in_src.exists() && !in_crate.exists() {
            missing.push(format!("line {line}: {file} of `{folder}/`"));
        }
    }
    assert!(missing.is_empty(), "ARCHITECTURE.md names paths that do not exist:\n{}", missing.join("\n"));
}

#[test]
fn every_relative_link_of_the_guides_resolves() {
    let root = repo_root();
    let mut documents = vec![root.join("README.md"), root.join("ARCHITECTURE.md"), root.join("bench/README.md")];
    documents.extend(std::fs::read_dir(root.join("docs")).unwrap().map(|e| e.unwrap().path()));
    let mut missing = Vec::new();
    for document in &documents {
        let text = std::fs::read_to_string(document).unwrap();
        for target in relative_links(&text) {
            if !document.parent().unwrap().join(target).exists() {
                missing.push(format!("{}: ({target})", document.strip_prefix(&root).unwrap().display()));
            }
        }
    }
    assert!(missing.is_empty(), "links to nothing:\n{}", missing.join("\n"));
}

#[test]
fn the_parsers_find_what_they_look_for() {
    assert_eq!(backticked("a `x/y.rs` b `c` d"), vec![(1, "x/y.rs"), (1, "c")]);
    assert!(names_a_path("sim/src/env.rs") && names_a_path("deploy/k8s/"));
    assert!(!names_a_path("td3fd/World1-v0") && !names_a_path("runs/<run>/x") && !names_a_path("a b/c"));
    let files = crate_files("### `sim/`\n\n```\nenv.rs    the env\n          more.rs of a note\n```\n## Next\n```\nx.rs\n```\n");
    assert_eq!(files, vec![(4, "sim".to_string(), "env.rs".to_string())]);
    assert_eq!(relative_links("[a](b.md#x) [c](https://d) [e](f/)"), vec!["b.md", "f/"]);
}
