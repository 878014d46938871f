use crate::util::Dir;

#[test]
fn version_names_the_compute_backend() {
    let d = Dir::new();
    let r = d.expect(0, &["--version"]);
    assert!(
        r.stdout.starts_with("o2o-audit ")
            && r.stdout.contains("libtorch 2.13.0")
            && r.stdout.contains("compute: "),
        "{}",
        r.stdout
    );
}

#[test]
fn help_lists_the_commands_and_exit_codes() {
    let d = Dir::new();
    let r = d.expect(0, &["--help"]);
    assert!(
        r.stdout.contains("dataset") && r.stdout.contains("Exit codes"),
        "{}",
        r.stdout
    );
    let r = d.expect(0, &["dataset", "collect", "--help"]);
    assert!(r.stdout.contains("--successful-only") && r.stdout.contains("--seed"));
}

#[test]
fn unknown_subcommand_is_exit_2() {
    let d = Dir::new();
    let r = d.expect(2, &["frobnicate"]);
    assert!(r.stderr.contains("frobnicate"));
    d.expect(2, &[]);
}
