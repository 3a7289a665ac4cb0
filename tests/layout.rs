//! The house rules of ARCHITECTURE.md, checked on the crate graph that `cargo metadata` reads
//! from the manifests: each crate depends only on the crates below it, the CPU reference and
//! the GPU backend never on each other, nothing on the command line, and each outside library
//! only where its part lives. No source file is over 600 lines.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// The workspace's crates and what each may use at run time (normal dependencies).
const ALLOWED: &[(&str, &[&str])] = &[
    ("thermalloc-core", &[]),
    ("thermalloc-data", &["thermalloc-core"]),
    ("thermalloc-cpu", &["thermalloc-core"]),
    ("thermalloc-gpu", &["thermalloc-core"]),
    (
        "thermalloc",
        &[
            "thermalloc-core",
            "thermalloc-data",
            "thermalloc-cpu",
            "thermalloc-gpu",
        ],
    ),
    ("thermalloc-capi", &["thermalloc"]),
    (
        "thermalloc-fixtures",
        &["thermalloc-core", "thermalloc-data"],
    ),
    ("thermalloc-cli", &["thermalloc", "thermalloc-fixtures"]),
    ("thermalloc-python", &["thermalloc"]),
    ("thermalloc-web", &["thermalloc"]),
];

/// Outside libraries that belong to one part: only these crates may name them.
const OWNED: &[(&str, &[&str])] = &[
    ("image", &["thermalloc-data"]),
    ("mcap", &["thermalloc-data"]),
    ("rusqlite", &["thermalloc-data"]),
    ("rosbag", &["thermalloc-data"]),
    ("pollster", &["thermalloc-gpu"]),
    ("bytemuck", &["thermalloc-gpu"]),
    // The front door takes the adapter limits to plan with as wgpu's own type.
    ("wgpu", &["thermalloc-gpu", "thermalloc"]),
    ("clap", &["thermalloc-cli"]),
    ("plotters", &["thermalloc-cli"]),
    ("indicatif", &["thermalloc-cli"]),
    ("dejavu", &["thermalloc-cli"]),
    ("env_logger", &["thermalloc-cli"]),
    ("pyo3-log", &["thermalloc-python"]),
    ("pyo3", &["thermalloc-python"]),
    ("wasm-bindgen", &["thermalloc-web"]),
    ("js-sys", &["thermalloc-web"]),
];

/// Each workspace package's normal dependencies, as `cargo metadata` reads the manifests.
fn runtime_dependencies() -> BTreeMap<String, BTreeSet<String>> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let out = std::process::Command::new(cargo)
        .args([
            "metadata",
            "--format-version",
            "1",
            "--no-deps",
            "--offline",
        ])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .expect("cargo metadata runs");
    assert!(
        out.status.success(),
        "cargo metadata: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let metadata: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let packages = metadata["packages"].as_array().unwrap();
    packages
        .iter()
        .map(|p| {
            let deps = p["dependencies"].as_array().unwrap();
            let normal = deps
                .iter()
                .filter(|d| d["kind"].is_null())
                .map(|d| d["name"].as_str().unwrap().to_string());
            (p["name"].as_str().unwrap().to_string(), normal.collect())
        })
        .collect()
}

#[test]
fn each_crate_depends_only_on_the_crates_below_it() {
    let graph = runtime_dependencies();
    let allowed: BTreeMap<&str, &[&str]> = ALLOWED.iter().copied().collect();
    let members: BTreeSet<&str> = graph.keys().map(String::as_str).collect();
    assert_eq!(
        members,
        allowed.keys().copied().collect(),
        "the workspace's crates are not the ones ARCHITECTURE.md lays out"
    );
    for (krate, deps) in &graph {
        let inside: BTreeSet<&str> = (deps.iter().map(String::as_str))
            .filter(|d| members.contains(d))
            .collect();
        let wrong: Vec<&&str> = inside
            .iter()
            .filter(|d| !allowed[krate.as_str()].contains(d))
            .collect();
        assert!(
            wrong.is_empty(),
            "{krate} depends on {wrong:?}: against ARCHITECTURE.md's layering"
        );
    }
}

#[test]
fn each_outside_library_is_named_only_where_its_part_lives() {
    for (krate, deps) in runtime_dependencies() {
        for (library, owners) in OWNED {
            assert!(
                !deps.contains(*library) || owners.contains(&krate.as_str()),
                "{krate} depends on {library}, which belongs to {owners:?}"
            );
        }
    }
}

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

#[test]
fn no_source_file_is_over_600_lines() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut files = Vec::new();
    for part in ["src", "crates", "python/src"] {
        rust_files(&root.join(part), &mut files);
    }
    assert!(files.len() > 80, "{} Rust files found", files.len());
    for path in files {
        let lines = std::fs::read_to_string(&path).unwrap().lines().count();
        assert!(lines <= 600, "{} has {lines} lines", path.display());
    }
}

/// The front door is the one reader of the environment (`EngineOptions::from_env`): the core,
/// data, CPU and GPU crates take what they need as options, so a library user's settings are
/// never overridden behind their back. (Applications and tests read what they like.)
#[test]
fn only_the_front_door_reads_the_environment() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("crates");
    let mut files = Vec::new();
    for part in ["core", "data", "cpu", "gpu/src", "fixtures"] {
        rust_files(&root.join(part), &mut files);
    }
    assert!(files.len() > 50, "{} Rust files found", files.len());
    for path in files {
        let text = std::fs::read_to_string(&path).unwrap();
        for reader in ["env::var", "env::vars", "option_env!"] {
            assert!(
                !text.contains(reader),
                "{} reads the environment ({reader}): take it as an option from \
                 thermalloc::EngineOptions::from_env instead",
                path.display()
            );
        }
    }
}

/// Inside the GPU crate, what each module may name of the others (`crate::x` outside comments):
/// the stages' order (ARCHITECTURE.md). Pipelines know plain data, never a kernel; the tuner
/// knows problems and a trial interface, never the device or the runtime.
const GPU_MODULES: &[(&str, &[&str])] = &[
    ("spec.rs", &["precision"]),
    ("precision.rs", &[]),
    ("context.rs", &["precision"]),
    ("readback.rs", &["context", "precision"]),
    ("texels.rs", &["context", "spec"]),
    ("pipeline.rs", &["context", "precision", "spec", "texels"]),
    (
        "tuning/",
        &[
            "graph",
            "kernels",
            "picks",
            "precision",
            "spec",
            "Precision",
        ],
    ),
    ("lowering/", &["graph", "kernels"]),
    // The microbenchmarks run their kernels as a runtime would and keep their figures under
    // the timing cache's identity; nothing of the graph.
    (
        "peaks.rs",
        &[
            "context",
            "kernels",
            "pipeline",
            "precision",
            "texels",
            "tuning",
        ],
    ),
];

#[test]
fn gpu_modules_name_only_the_modules_below_them() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("crates/gpu/src");
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    let mut checked = 0;
    for path in files {
        let name = path
            .strip_prefix(&src)
            .unwrap()
            .to_string_lossy()
            .replace('\\', "/");
        // A module's unit tests build what they test from anything.
        if name.ends_with("tests.rs") {
            continue;
        }
        let Some((_, allowed)) = GPU_MODULES
            .iter()
            .find(|(m, _)| name == *m || (m.ends_with('/') && name.starts_with(m)))
        else {
            continue;
        };
        checked += 1;
        let text = std::fs::read_to_string(&path).unwrap();
        let code = text.lines().filter(|l| !l.trim_start().starts_with("//"));
        for line in code {
            for (at, _) in line.match_indices("crate::") {
                let named: String = line[at + 7..]
                    .chars()
                    .take_while(|c| c.is_alphanumeric() || *c == '_')
                    .collect();
                assert!(
                    allowed.contains(&named.as_str()),
                    "crates/gpu/src/{name} names crate::{named}: {line:?}"
                );
            }
        }
    }
    assert!(checked >= 10, "{checked} GPU modules checked");
}
