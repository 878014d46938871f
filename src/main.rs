//! The `o2o-audit` binary: parse, run, map the outcome to an exit code.

fn main() -> std::process::ExitCode {
    tune_allocator();
    o2o_audit::main_with_args(std::env::args_os())
}

/// glibc malloc's settings for training (issue 15). A 256-256 layer's weight or gradient
/// is 256 KiB, above glibc's default mmap threshold (128 KiB, raised only after a free),
/// so libtorch's per-step temporaries of that size were mapped and unmapped on every
/// step: `bench-speed` counted 821,464 minor page faults in 500 steps per agent, and the
/// demo 43 of its 465 CPU-s in the kernel. With blocks up to 64 MiB served from the heap,
/// freed memory kept up to 256 MiB above the heap's top and the heap grown 64 MiB at a
/// time, the same run faults 35,723 times and the demo spends under 1 CPU-s there.
/// Results do not change: libtorch aligns its buffers itself (64 bytes), whatever malloc
/// returns. A user's own `MALLOC_*` variables (glibc's tunables, mallopt(3)) win: with
/// any of them set nothing is changed.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn tune_allocator() {
    if std::env::vars_os().any(|(k, _)| {
        k.to_str()
            .is_some_and(|k| k.starts_with("MALLOC_") || k == "GLIBC_TUNABLES")
    }) {
        return;
    }
    const MIB: libc::c_int = 1 << 20;
    for (param, value) in [
        (libc::M_MMAP_THRESHOLD, 64 * MIB),
        (libc::M_TRIM_THRESHOLD, 256 * MIB),
        (libc::M_TOP_PAD, 64 * MIB),
    ] {
        // SAFETY: mallopt takes no pointers and only sets glibc's allocator parameters
        // (it is thread-safe); a refused value (return 0) leaves the default.
        unsafe {
            libc::mallopt(param, value);
        }
    }
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn tune_allocator() {}
