//! The short run of the reliability harness (`bench/reliability`), as CI runs it: every
//! section at a small size, each figure's target asserted except the speed figures, which
//! a shared, loaded machine cannot judge (they are printed; `bench/reliability/run.sh`
//! judges them for RELIABILITY.md).

#[path = "../bench/reliability/harness/mod.rs"]
mod harness;

use std::path::PathBuf;

#[test]
fn the_short_reliability_run_meets_every_target() {
    let work = tempfile::tempdir().unwrap();
    let ctx = harness::Ctx {
        bin: PathBuf::from(env!("CARGO_BIN_EXE_needle")),
        fixture: PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("datasets/fixture"),
        work: work.path().to_path_buf(),
    };
    let figs = harness::run(&ctx, &harness::Config::short(), &[]);
    let table = harness::table(&figs);
    println!("{table}");
    let failed: Vec<_> = figs.iter().filter(|f| !f.pass && !f.timing).collect();
    assert!(failed.is_empty(), "figures that do not hold:\n{table}");
}
