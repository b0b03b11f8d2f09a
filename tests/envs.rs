//! The tasks across processes: same seed and actions give bit-identical states and frames.

use std::process::Command;

use adrl_system_tests::adrl_bin;

fn probe(task: &str, seed: u64) -> String {
    let o = Command::new(adrl_bin())
        .args(["probe", "--task", task, "--seed", &seed.to_string(), "--steps", "40"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8(o.stdout).unwrap()
}

#[test]
fn determinism_across_two_processes_for_every_task() {
    for task in ["hopper-stairs", "walker-wall", "ant-maze", "hopper", "car-track"] {
        let a = probe(task, 7);
        let b = probe(task, 7);
        assert_eq!(a, b, "{task}: two processes disagree");
        assert_ne!(a, probe(task, 8), "{task}: the seed has no effect");
    }
}

#[test]
fn render_writes_a_png_per_camera_and_variant() {
    let out = adrl_system_tests::scratch("render");
    let o = Command::new(adrl_bin())
        .args(["render", "--task", "walker-wall", "--size", "32", "--out", out.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for cam in ["front", "left", "right", "top"] {
        for variant in ["", "-noise-0.05", "-irrelevant"] {
            let p = out.join(format!("walker-wall-{cam}{variant}.png"));
            let bytes = std::fs::read(&p).unwrap_or_else(|_| panic!("{} missing", p.display()));
            assert_eq!(&bytes[1..4], b"PNG");
        }
    }
    assert!(out.join("contact-sheet.png").exists());
}
