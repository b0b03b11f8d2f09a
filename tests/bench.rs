//! Smoke test of the benchmark harness: it runs, and writes a table with every section.
//! (Timings are printed, never asserted.)

use std::process::Command;

use adrl_system_tests::{adrl_bin, scratch};

#[test]
fn bench_quick_writes_json_and_markdown_with_every_section() {
    let out = scratch("bench");
    let o = Command::new(adrl_bin())
        .args(["bench", "--quick", "--reps", "1", "--no-system", "--out", out.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("bench.json")).unwrap()).unwrap();
    let rows = json["measurements"].as_array().unwrap();
    for section in ["physics", "render", "network", "learner", "transport", "limit"] {
        let n = rows.iter().filter(|r| r["section"] == section).count();
        assert!(n >= 1, "no {section} rows");
    }
    assert!(rows.iter().all(|r| r["median"].as_f64().unwrap() > 0.0), "a measurement is not positive: {rows:?}");
    // Without the system section there is nothing to compare the limit with: the ratios are
    // there, unmeasured.
    for k in ["training_vs_peer", "training_vs_limit", "acting_vs_peer", "acting_vs_limit"] {
        assert!(json["ratios"][k].is_null(), "{k}: {}", json["ratios"]);
    }
    let md = std::fs::read_to_string(out.join("bench.md")).unwrap();
    assert!(md.starts_with("| section |") && md.lines().count() == rows.len() + 2 + 7);
}
