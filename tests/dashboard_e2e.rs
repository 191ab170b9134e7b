//! The dashboard in headless Chromium (Playwright, `tests/browser/dashboard.mjs`) against
//! `dacoop serve --sim`: open it, start a mission, see the pursuers move and the attention
//! arrows, emergency-stop and see every drone stopped, replay the recording, run a
//! campaign (start markers while positioning) and abort it, see a PX4 taken by its
//! safety pilot marked lost in the Fleet table. Screenshots
//! are kept in `target/test-artifacts/dashboard/`.

mod common;

use std::path::Path;
use std::process::Command;

use common::Serve;

/// Chromium and the Playwright library, or None (a printed skip outside CI; a failure in
/// CI, which installs both).
fn browser() -> Option<()> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let ok = Path::new("/usr/bin/chromium").exists()
        && root
            .join("tests/browser/node_modules/playwright-core")
            .exists()
        && Command::new("node").arg("--version").output().is_ok();
    if ok {
        return Some(());
    }
    common::skip(
        &common::test_name(),
        "needs /usr/bin/chromium, node and `npm ci --prefix tests/browser` (.ci/run installs them)",
    );
    None
}

#[test]
fn the_dashboard_flies_a_mission_in_a_real_browser() {
    if browser().is_none() {
        return;
    }
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let work = tempfile::tempdir().unwrap();
    let mut serve = Serve::start(work.path(), &[]);
    let url = serve.url.clone();
    let shots = root.join("target/test-artifacts/dashboard");
    std::fs::create_dir_all(&shots).unwrap();
    let out = Command::new("node")
        .arg(root.join("tests/browser/dashboard.mjs"))
        .arg(&url)
        .arg(&shots)
        .output()
        .expect("run node");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "dashboard e2e failed:\n{text}");
    assert!(text.contains("dashboard e2e: ok"), "{text}");
    for s in [
        "01-dashboard.png",
        "02-pursuit.png",
        "04-estopped.png",
        "05-replay.png",
        "07-campaign.png",
        "08-lost.png",
    ] {
        let p = shots.join(s);
        assert!(
            std::fs::metadata(&p).is_ok_and(|m| m.len() > 1000),
            "screenshot {} missing",
            p.display()
        );
    }
    // The server is still up after the emergency stop.
    assert!(serve.running(), "dacoop serve exited");
}
