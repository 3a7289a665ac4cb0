//! The house rules of the source tree, checked as a reader would check them, by grep: the model
//! knows no device, the CPU reference and the GPU engine never import each other, the command
//! line uses the library's front door only, and no source file is over 600 lines.

use std::path::{Path, PathBuf};

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            rust_files(&path, out);
        } else if path.extension().is_some_and(|x| x == "rs") {
            out.push(path);
        }
    }
}

fn files_under(part: &str) -> Vec<(PathBuf, String)> {
    let mut files = Vec::new();
    rust_files(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join(part),
        &mut files,
    );
    assert!(!files.is_empty(), "{part} has no Rust files");
    files
        .into_iter()
        .map(|p| {
            let text = std::fs::read_to_string(&p).unwrap();
            (p, text)
        })
        .collect()
}

#[track_caller]
fn assert_none_uses(part: &str, forbidden: &[&str]) {
    for (path, text) in files_under(part) {
        for f in forbidden {
            assert!(
                !text.contains(f),
                "{} uses {f}: against the rules of README's \"How it is built\"",
                path.display()
            );
        }
    }
}

#[test]
fn each_part_imports_only_what_the_rules_allow() {
    assert_none_uses("src/model", &["crate::gpu", "crate::cpu"]);
    assert_none_uses("src/gpu", &["crate::cpu"]);
    assert_none_uses("src/cpu", &["crate::gpu"]);
    assert_none_uses("src/data", &["crate::gpu", "crate::cpu"]);
    assert_none_uses("src/pose", &["crate::gpu", "crate::cpu"]);
    assert_none_uses("src/bin", &["thermalloc::gpu", "thermalloc::cpu"]);
}

#[test]
fn no_source_file_is_over_600_lines() {
    for (path, text) in files_under("src") {
        let lines = text.lines().count();
        assert!(lines <= 600, "{} has {lines} lines", path.display());
    }
}
