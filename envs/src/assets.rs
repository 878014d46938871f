//! Where the MuJoCo environments find their MJCF files: the assets folder of the installed
//! `gymnasium==1.4.0` (`gymnasium/envs/mujoco/assets/`), never a copy in this repository.
//!
//! Lookup, first hit wins:
//! 1. the environment variable `O2O_AUDIT_GYM_ASSETS` at run time;
//! 2. the gymnasium of the Python environment the executable is installed in: the wheel
//!    (`pip install o2o-audit`) puts the binary in `PREFIX/bin/` and its dependency
//!    `gymnasium==1.4.0` in `PREFIX/lib/python3.N/{site,dist}-packages/` (a venv, a conda
//!    environment, `pip install --user`, Debian's `/usr/local`); the folder must hold `file`;
//! 3. the same variable as it was when this crate was compiled: `make bootstrap` writes it
//!    into the generated `.cargo/config.toml` (`[env]`), so `cargo build`, `cargo test` and
//!    `cargo install --path .` from the repository bake in the venv's assets folder.
//!
//! A missing folder or file is an [`EnvError::Mujoco`] that names the path, where it came
//! from and the fix (`make bootstrap`).

use std::path::{Path, PathBuf};

use crate::{EnvError, Result};

/// The environment variable naming the Gymnasium MJCF assets folder.
pub const ASSETS_VAR: &str = "O2O_AUDIT_GYM_ASSETS";

/// The full path of the Gymnasium asset `file` (e.g. `hopper.xml`), checked to exist.
pub fn gym_asset(file: &str) -> Result<PathBuf> {
    let runtime = std::env::var_os(ASSETS_VAR).map(PathBuf::from);
    let beside = || {
        let exe = std::env::current_exe().ok()?;
        beside_executable(exe.parent()?.parent()?, file)
    };
    let runtime = runtime
        .filter(|d| !d.as_os_str().is_empty())
        .or_else(beside);
    resolve(file, runtime, option_env!("O2O_AUDIT_GYM_ASSETS"))
}

/// The assets folder of a gymnasium installed under `prefix` (the executable's `bin/`'s
/// parent) that holds `file`: `prefix/lib/python3.N/{site,dist}-packages/gymnasium/envs/
/// mujoco/assets`, the highest N first.
fn beside_executable(prefix: &Path, file: &str) -> Option<PathBuf> {
    let mut pythons: Vec<(u32, PathBuf)> = std::fs::read_dir(prefix.join("lib"))
        .ok()?
        .filter_map(|e| {
            let e = e.ok()?;
            let name = e.file_name().into_string().ok()?;
            let minor = name.strip_prefix("python3.")?.parse().ok()?;
            Some((minor, e.path()))
        })
        .collect();
    pythons.sort_by_key(|p| std::cmp::Reverse(p.0));
    pythons.into_iter().find_map(|(_, lib)| {
        ["site-packages", "dist-packages"].iter().find_map(|pkgs| {
            let dir = lib.join(pkgs).join("gymnasium/envs/mujoco/assets");
            dir.join(file).is_file().then_some(dir)
        })
    })
}

/// [`gym_asset`] with the run-time and build-time settings passed in. A `runtime` folder
/// found beside the executable holds `file` already, so a miss there is the variable's.
fn resolve(file: &str, runtime: Option<PathBuf>, built_in: Option<&str>) -> Result<PathBuf> {
    const FIX: &str = "run `make bootstrap` (it installs gymnasium==1.4.0 into the cache's \
        venv) and rebuild, or set O2O_AUDIT_GYM_ASSETS to the gymnasium/envs/mujoco/assets \
        folder of an installed gymnasium 1.4.0";
    let configured = match runtime.filter(|d| !d.as_os_str().is_empty()) {
        Some(dir) => Some((dir, "the environment variable O2O_AUDIT_GYM_ASSETS")),
        None => built_in
            .filter(|d| !d.is_empty())
            .map(|d| (PathBuf::from(d), "the path built in by `make bootstrap`")),
    };
    let Some((dir, source)) = configured else {
        return Err(EnvError::Mujoco(format!(
            "MuJoCo asset {file}: no Gymnasium assets folder is configured; {FIX}"
        )));
    };
    let path = dir.join(file);
    if path.is_file() {
        Ok(path)
    } else {
        Err(EnvError::Mujoco(format!(
            "MuJoCo asset {} not found (assets folder from {source}); {FIX}",
            path.display()
        )))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_run_time_variable_wins_and_missing_files_name_the_fix() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("a.xml"), "<mujoco/>").unwrap();
        let d = dir.path().to_str().unwrap();
        assert_eq!(
            resolve("a.xml", None, Some(d)).unwrap(),
            dir.path().join("a.xml")
        );
        assert_eq!(
            resolve("a.xml", Some(dir.path().into()), Some("/nonexistent")).unwrap(),
            dir.path().join("a.xml")
        );
        // An empty variable counts as unset.
        assert!(resolve("a.xml", Some(PathBuf::new()), Some(d)).is_ok());
        let e = resolve("hopper.xml", Some(dir.path().into()), Some(d))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("hopper.xml")
                && e.contains("O2O_AUDIT_GYM_ASSETS")
                && e.contains("make bootstrap"),
            "{e}"
        );
        let e = resolve("hopper.xml", None, None).unwrap_err().to_string();
        assert!(
            e.contains("no Gymnasium assets folder") && e.contains("make bootstrap"),
            "{e}"
        );
    }

    #[test]
    fn the_gymnasium_beside_the_executable_is_found_in_a_venv_layout() {
        let prefix = tempfile::tempdir().unwrap();
        assert_eq!(beside_executable(prefix.path(), "hopper.xml"), None);
        // A python3.9 without the file, then a python3.12 whose gymnasium has it.
        let old = prefix
            .path()
            .join("lib/python3.9/site-packages/gymnasium/envs/mujoco/assets");
        std::fs::create_dir_all(&old).unwrap();
        assert_eq!(beside_executable(prefix.path(), "hopper.xml"), None);
        let new = prefix
            .path()
            .join("lib/python3.12/dist-packages/gymnasium/envs/mujoco/assets");
        std::fs::create_dir_all(&new).unwrap();
        std::fs::write(new.join("hopper.xml"), "<mujoco/>").unwrap();
        std::fs::write(old.join("hopper.xml"), "<mujoco/>").unwrap();
        assert_eq!(
            beside_executable(prefix.path(), "hopper.xml"),
            Some(new.clone())
        );
        assert_eq!(beside_executable(prefix.path(), "walker2d_v5.xml"), None);
        // Only the older Python's gymnasium has the file: that one.
        std::fs::remove_file(new.join("hopper.xml")).unwrap();
        assert_eq!(beside_executable(prefix.path(), "hopper.xml"), Some(old));
    }
}
