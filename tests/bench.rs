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
    for section in ["physics", "render", "actor", "network", "learner", "transport", "limit", "experiment"] {
        let n = rows.iter().filter(|r| r["section"] == section).count();
        assert!(n >= 1, "no {section} rows");
    }
    assert!(rows.iter().all(|r| r["median"].as_f64().unwrap() > 0.0), "a measurement is not positive: {rows:?}");
    // An actor's whole step alone holds its forward, for each of the four cameras.
    let median = |name: &str| {
        let row = rows.iter().find(|r| r["name"].as_str().unwrap().starts_with(name));
        row.unwrap_or_else(|| panic!("no row {name}"))["median"].as_f64().unwrap()
    };
    for camera in ["front", "left", "right", "top"] {
        // (Then the default's frame size: "(48x48)".)
        let whole = median(&format!("hopper-stairs step alone, camera {camera} ("));
        let forward = median(&format!("hopper-stairs step alone, camera {camera}: of it the forward"));
        assert!(whole > forward, "camera {camera}: a step of {whole} ms holds a forward of {forward} ms");
    }
    assert!(median("hopper-stairs 4-view tick, actors' CPU as whole steps alone") > 0.0);
    // Without the system section there is nothing to compare the limit with: the ratios are
    // there, unmeasured.
    for k in ["training_vs_peer", "training_vs_limit", "acting_vs_peer", "acting_vs_limit"] {
        assert!(json["ratios"][k].is_null(), "{k}: {}", json["ratios"]);
    }
    // The experiment section's trainings ran: each case's run against its update alone.
    for case in ["anchor", "keypoints-ddpg", "keypoints-adrl"] {
        let r = json["ratios"][format!("experiment_vs_update/{case}")].as_f64();
        assert!(r.is_some_and(|r| r > 0.0), "experiment_vs_update/{case}: {}", json["ratios"]);
    }
    // The measurements' table (a header of two lines), a blank line, the ratios' table.
    let ratios = json["ratios"].as_object().unwrap().len();
    let md = std::fs::read_to_string(out.join("bench.md")).unwrap();
    assert!(md.starts_with("| section |"), "{md}");
    assert_eq!(md.lines().count(), rows.len() + 2 + 1 + 2 + ratios, "{md}");
}
