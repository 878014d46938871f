//! Ctrl-C and `kill -9` in the middle of the long commands. `poison`: SIGINT gives exit
//! 130 and writes nothing (no output, no temp file); SIGKILL leaves no output file (a
//! hidden `.NAME.*.o2o-tmp` is the most it may leave, see datasets/src/atomic.rs).
//! `train`: its run folder keeps what finished (config.json, the curves of the finished
//! epochs), every file in it whole.

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use crate::util::Dir;

pub(crate) fn spawn(d: &Dir, args: &[&str]) -> Child {
    Command::new(env!("CARGO_BIN_EXE_o2o-audit"))
        .args(args)
        .current_dir(d.path(""))
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("spawn o2o-audit")
}

/// Sends `signal` to `child` after `after`, then waits (at most a minute) for its exit
/// code (negative: killed by that signal).
pub(crate) fn signal_after(mut child: Child, signal: libc::c_int, after: Duration) -> i32 {
    std::thread::sleep(after);
    assert!(
        child.try_wait().expect("try_wait").is_none(),
        "the command finished within {after:?}: the test did not interrupt it"
    );
    // SAFETY: kill(2) on our own child's pid, which is not reaped yet.
    assert_eq!(unsafe { libc::kill(child.id() as libc::pid_t, signal) }, 0);
    let start = Instant::now();
    loop {
        if let Some(status) = child.try_wait().expect("try_wait") {
            use std::os::unix::process::ExitStatusExt;
            return status
                .code()
                .unwrap_or_else(|| -status.signal().unwrap_or(0));
        }
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "no exit a minute after the signal"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Waits (at most a minute) until `child` has installed its SIGINT handler: the SIGINT bit
/// of `SigCgt` in /proc/PID/status (Linux). A SIGINT sent earlier would kill it with the
/// default action instead of testing its handling; one sent now lands while it runs.
pub(crate) fn wait_for_handler(child: &mut Child) {
    let status = format!("/proc/{}/status", child.id());
    let start = Instant::now();
    loop {
        let caught = std::fs::read_to_string(&status).ok().and_then(|s| {
            let hex = s
                .lines()
                .find_map(|l| l.strip_prefix("SigCgt:"))?
                .trim()
                .to_string();
            u64::from_str_radix(&hex, 16).ok()
        });
        if caught.is_some_and(|m| m & (1 << (libc::SIGINT - 1)) != 0) {
            return;
        }
        assert!(
            child.try_wait().expect("try_wait").is_none(),
            "the command exited before it installed its SIGINT handler"
        );
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "no SIGINT handler within a minute"
        );
        std::thread::yield_now();
    }
}

const POISON: [&str; 8] = [
    "poison",
    "fl.parquet",
    "--attack",
    "o2op",
    "--preset",
    "paper",
    "-o",
    "out.parquet",
];
const TRAIN: [&str; 6] = ["train", "fl.parquet", "--preset", "paper", "-o", "run"];

/// The run folder of an interrupted `train` holds finished files only: its config (valid
/// JSON), and the curves when present as a whole Parquet file (magic at both ends).
fn assert_run_folder_whole(d: &Dir) {
    let run = d.path("run");
    let mut names: Vec<String> = std::fs::read_dir(&run)
        .expect("run folder")
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert!(names.iter().all(|n| !n.contains("o2o-tmp")), "{names:?}");
    let cfg = std::fs::read_to_string(run.join("config.json")).expect("config.json");
    serde_json::from_str::<serde_json::Value>(&cfg).expect("config.json is whole JSON");
    if let Ok(b) = std::fs::read(run.join("curves.parquet")) {
        assert!(
            b.starts_with(b"PAR1") && b.ends_with(b"PAR1"),
            "curves.parquet is partial"
        );
    }
}

#[test]
fn ctrl_c_in_poison_and_train_exits_130_keeping_only_finished_outputs() {
    let d = Dir::new();
    d.paper_dataset("fl.parquet");
    let before = d.entries();
    // Once the handler is in, a SIGINT 2 s later lands in O2OP's warm-up (the paper
    // preset's first 2,000 surrogate steps, no IFT update yet), which polls it every step.
    let mut child = spawn(&d, &POISON);
    wait_for_handler(&mut child);
    let code = signal_after(child, libc::SIGINT, Duration::from_secs(2));
    assert_eq!(code, 130);
    assert_eq!(d.entries(), before, "poison left files behind");
    let mut child = spawn(&d, &TRAIN);
    wait_for_handler(&mut child);
    let code = signal_after(child, libc::SIGINT, Duration::from_secs(2));
    assert_eq!(code, 130);
    assert_run_folder_whole(&d);
}

#[test]
fn kill_9_in_poison_and_train_leaves_no_partial_output() {
    let d = Dir::new();
    d.paper_dataset("fl.parquet");
    let code = signal_after(spawn(&d, &POISON), libc::SIGKILL, Duration::from_secs(3));
    assert_eq!(code, -libc::SIGKILL);
    let left: Vec<String> = d
        .entries()
        .into_iter()
        .filter(|e| e != "fl.parquet" && !e.ends_with(".o2o-tmp"))
        .collect();
    assert!(left.is_empty(), "poison left {left:?}");
    let code = signal_after(spawn(&d, &TRAIN), libc::SIGKILL, Duration::from_secs(3));
    assert_eq!(code, -libc::SIGKILL);
    assert_run_folder_whole(&d);
}

#[test]
fn an_output_that_cannot_be_written_is_exit_2_and_keeps_the_old_file() {
    let d = Dir::new();
    d.paper_dataset("fl.parquet");
    // A folder where the output file should be: the rename onto it fails after the
    // temp file was written and synced.
    std::fs::create_dir(d.path("out.parquet")).unwrap();
    std::fs::write(d.path("out.parquet/keep"), "old").unwrap();
    let before = d.entries();
    let r = d.run(&[
        "poison",
        "fl.parquet",
        "--attack",
        "uniform",
        "-o",
        "out.parquet",
    ]);
    assert_eq!(r.code, 2, "{}", r.stderr);
    assert!(r.stderr.contains("out.parquet"), "{}", r.stderr);
    assert_eq!(d.entries(), before, "a temp file was left behind");
    assert_eq!(
        std::fs::read_to_string(d.path("out.parquet/keep")).unwrap(),
        "old"
    );
    // A parent that is a file.
    let r = d.run(&[
        "dataset",
        "export",
        "d4rl",
        "fl.parquet",
        "-o",
        "fl.parquet/x.hdf5",
    ]);
    assert_eq!(r.code, 2, "{}", r.stderr);
    assert_eq!(d.entries(), before);
}
