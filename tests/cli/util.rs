//! Running the binary in a fresh temp dir.

use std::path::PathBuf;
use std::process::{Command, Output};

/// A temp dir to run `o2o-audit` in; removed when dropped.
pub struct Dir {
    tmp: tempfile::TempDir,
}

/// What a run printed and returned.
pub struct Run {
    pub code: i32,
    pub stdout: String,
    pub stderr: String,
}

impl Dir {
    pub fn new() -> Self {
        Dir {
            tmp: tempfile::tempdir().expect("temp dir"),
        }
    }

    pub fn path(&self, name: &str) -> PathBuf {
        self.tmp.path().join(name)
    }

    /// Runs `o2o-audit ARGS` with the temp dir as working directory.
    pub fn run(&self, args: &[&str]) -> Run {
        let out: Output = Command::new(env!("CARGO_BIN_EXE_o2o-audit"))
            .args(args)
            .current_dir(self.tmp.path())
            .output()
            .expect("spawn o2o-audit");
        Run {
            code: out.status.code().unwrap_or(-1),
            stdout: String::from_utf8_lossy(&out.stdout).into_owned(),
            stderr: String::from_utf8_lossy(&out.stderr).into_owned(),
        }
    }

    /// Runs and requires exit code `code`, returning the run.
    pub fn expect(&self, code: i32, args: &[&str]) -> Run {
        let r = self.run(args);
        assert_eq!(
            r.code, code,
            "o2o-audit {args:?}\nstdout:\n{}\nstderr:\n{}",
            r.stdout, r.stderr
        );
        r
    }

    /// The file names in the dir, sorted.
    pub fn entries(&self) -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(self.tmp.path())
            .expect("read dir")
            .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    }

    /// Collects the paper's FrozenLake dataset into `name`.
    pub fn paper_dataset(&self, name: &str) {
        self.expect(
            0,
            &[
                "dataset",
                "collect",
                "--env",
                "FrozenLake-v1:4x4:slippery",
                "--policy",
                "optimal",
                "--episodes",
                "5",
                "--successful-only",
                "--seed",
                "0",
                "-o",
                name,
            ],
        );
    }
}
