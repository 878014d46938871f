//! `bench` refuses a results folder that another bench holds (src/results_lock.rs).

use crate::util::Dir;

#[test]
fn a_second_bench_on_a_folder_in_use_is_refused_and_writes_nothing() {
    let d = Dir::new();
    let cfg = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/benches/demo.toml"))
        .expect("benches/demo.toml");
    std::fs::write(d.path("b.toml"), &cfg).unwrap();
    // The folder as a running bench leaves it: its config, no cell yet, and the lock of
    // a live process (this test's).
    std::fs::create_dir(d.path("res")).unwrap();
    std::fs::write(d.path("res/bench.toml"), &cfg).unwrap();
    let pid = std::process::id();
    std::fs::write(d.path("res/.bench.lock"), format!("{pid}\n")).unwrap();
    for args in [
        &["bench", "b.toml", "-o", "res"][..],
        &["bench", "b.toml", "-o", "res", "--resume"][..],
    ] {
        let r = d.expect(2, args);
        assert!(
            r.stderr.contains("in use by another bench")
                && r.stderr.contains(&format!("process {pid}")),
            "{}",
            r.stderr
        );
    }
    let mut left: Vec<String> = std::fs::read_dir(d.path("res"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    left.sort();
    assert_eq!(left, [".bench.lock", "bench.toml"]);
    assert_eq!(
        std::fs::read_to_string(d.path("res/.bench.lock")).unwrap(),
        format!("{pid}\n"),
        "the holder's lock is kept"
    );
}
