//! The Python package's tests, run by `cargo test --workspace --release`: a
//! virtual environment under the target folder gets numpy, pytest, matplotlib
//! and maturin from the package index (once; later runs reuse it), then the
//! package by the README's install line (`pip install ./python`, maturin as
//! the PEP 517 backend, building into this workspace's target folder), then
//! pytest runs `python/tests`. The `micelle` binary built beside this test is
//! handed to the tests that compare with the CLI.

use std::path::{Path, PathBuf};
use std::process::Command;

/// Runs `cmd`, failing the test with its output unless it succeeds.
fn run(cmd: &mut Command, what: &str) {
    let out = cmd
        .output()
        .unwrap_or_else(|e| panic!("{what}: could not start {cmd:?}: {e}"));
    // What pytest reported, for `cargo test -- --nocapture`.
    print!("{}", String::from_utf8_lossy(&out.stdout));
    assert!(
        out.status.success(),
        "{what} failed ({}):\n{}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

/// The Python that makes the environment: `$PYTHON`, else `python3`.
fn system_python() -> String {
    std::env::var("PYTHON").unwrap_or_else(|_| "python3".into())
}

/// The target folder's profile directory this test binary runs from
/// (`target/release`), where cargo put the `micelle` binary.
fn profile_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("the test binary's path");
    exe.parent()
        .and_then(Path::parent)
        .expect("target/<profile>/deps/<test>")
        .to_owned()
}

#[test]
fn python_package_installs_and_its_tests_pass() {
    let package = Path::new(env!("CARGO_MANIFEST_DIR"));
    let venv = Path::new(env!("CARGO_TARGET_TMPDIR")).join("python-venv");
    let bin = venv.join("bin");
    let python = bin.join("python");
    let ready = venv.join("micelle-test-deps");
    if !ready.exists() {
        run(
            Command::new(system_python())
                .args(["-m", "venv"])
                .arg(&venv),
            "python3 -m venv",
        );
        run(
            Command::new(&python).args([
                "-m",
                "pip",
                "install",
                "--quiet",
                "maturin>=1.7,<2",
                "numpy",
                "pytest",
                "matplotlib",
            ]),
            "pip install of the test dependencies",
        );
        std::fs::write(&ready, "").expect("the venv's marker");
    }
    // The install line of the README; maturin from the venv (no build
    // isolation, so no download per run), the wheel built into this target.
    let path = format!(
        "{}:{}",
        bin.display(),
        std::env::var("PATH").unwrap_or_default()
    );
    let target = profile_dir().parent().expect("target/<profile>").to_owned();
    run(
        Command::new(&python)
            .args([
                "-m",
                "pip",
                "install",
                "--quiet",
                "--no-build-isolation",
                "--force-reinstall",
                "--no-deps",
            ])
            .arg(package)
            .env("PATH", &path)
            .env("CARGO_TARGET_DIR", &target),
        "pip install ./python",
    );
    let micelle = profile_dir().join("micelle");
    assert!(
        micelle.exists(),
        "{}: the micelle binary is not built (cargo test --workspace builds it)",
        micelle.display()
    );
    run(
        Command::new(&python)
            .args(["-m", "pytest", "-q", "-p", "no:cacheprovider"])
            .arg(package.join("tests"))
            .current_dir(package.join(".."))
            .env("MICELLE_BIN", &micelle)
            .env("MPLBACKEND", "Agg"),
        "pytest python/tests",
    );
}
