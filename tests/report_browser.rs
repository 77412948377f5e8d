//! The run report in a real browser: headless Chromium (Debian's `chromium`, which `.ci/run`
//! installs) loads the report of a gold run over the embedded sample's real episodes and one
//! of a file with decision records, logs no console message (the page logs none of its own,
//! so any is an error), lists every episode id in the DOM its script builds, and renders a
//! screenshot.
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use navagent_gpu::nav::sample::map2seq_sample;

fn bin() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_navagent-gpu"));
    c.env_remove("NAVAGENT_DATA_DIR");
    c
}

/// The browser: $CHROMIUM, else `chromium` or `chromium-browser` on PATH. Missing, the test
/// fails and says how to install it.
fn chromium() -> PathBuf {
    let names = std::env::var("CHROMIUM")
        .into_iter()
        .chain(["chromium".into(), "chromium-browser".into()]);
    for name in names {
        let ok = Command::new(&name)
            .arg("--version")
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status()
            .is_ok_and(|s| s.success());
        if ok {
            return PathBuf::from(name);
        }
    }
    panic!(
        "headless Chromium is needed for the report's browser test and was not found (tried \
         $CHROMIUM, chromium, chromium-browser): install it with `apt-get install -y chromium` \
         (Debian; .ci/run does this), or point CHROMIUM at the binary"
    );
}

/// Runs headless Chromium on `page` with `args`; returns (stdout, stderr). Killed after 120 s.
fn browse(page: &Path, profile: &Path, args: &[&str]) -> (String, String) {
    let mut child = Command::new(chromium())
        .args([
            "--headless",
            "--disable-gpu",
            "--no-sandbox",
            "--hide-scrollbars",
        ])
        .args([
            "--enable-logging=stderr",
            "--v=0",
            "--window-size=1400,1000",
        ])
        .arg(format!("--user-data-dir={}", profile.display()))
        .args(args)
        .arg(format!("file://{}", page.canonicalize().unwrap().display()))
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start chromium");
    let out = child.stdout.take().unwrap();
    let err = child.stderr.take().unwrap();
    let read = |mut r: Box<dyn std::io::Read + Send>| {
        std::thread::spawn(move || {
            let mut s = String::new();
            r.read_to_string(&mut s).ok();
            s
        })
    };
    let (out, err) = (read(Box::new(out)), read(Box::new(err)));
    let started = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if started.elapsed() > Duration::from_secs(120) {
            child.kill().ok();
            panic!(
                "chromium did not finish loading {} in 120 s",
                page.display()
            );
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    (out.join().unwrap(), err.join().unwrap())
}

/// Console lines Chromium logged (`INFO:CONSOLE(...)] "message", source: ...`).
fn console_lines(stderr: &str) -> Vec<&str> {
    stderr.lines().filter(|l| l.contains(":CONSOLE")).collect()
}

/// The ids of the episode table's rows, read back from the DOM.
fn table_ids(dom: &str) -> Vec<String> {
    let table = &dom[dom
        .find("id=\"episode-table\"")
        .expect("the episode table is in the DOM")..];
    table
        .split("<tr class=\"row")
        .skip(1)
        .filter_map(|r| {
            let at = r.find("data-id=\"")? + 9;
            Some(r[at..at + r[at..].find('"')?].to_string())
        })
        .collect()
}

#[test]
fn the_report_of_a_real_run_loads_in_chromium_without_errors_and_lists_every_episode() {
    chromium();
    let dir = std::env::temp_dir().join(format!("report_browser_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let trajectories = dir.join("trajectories.jsonl");
    let run = bin()
        .args(["run", "--agent", "gold", "--quiet", "--out"])
        .arg(&trajectories)
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let page = dir.join("report.html");
    assert!(
        page.is_file(),
        "run writes report.html beside the trajectories"
    );

    let (dom, stderr) = browse(&page, &dir.join("profile"), &["--dump-dom"]);
    assert!(
        console_lines(&stderr).is_empty(),
        "console: {:#?}",
        console_lines(&stderr)
    );
    let ids: Vec<String> = map2seq_sample()
        .instances
        .iter()
        .map(|i| i.id.clone())
        .collect();
    assert_eq!(
        table_ids(&dom),
        ids,
        "the table lists every episode, in split order"
    );
    // Every gold episode succeeds; the first is opened, its map drawn.
    assert!(
        dom.contains(&format!("success: {}", ids.len())),
        "breakdown"
    );
    assert!(
        dom.contains("<svg class=\"map\""),
        "the first episode's map is drawn"
    );

    let shot = dir.join("report.png");
    let (_, stderr) = browse(
        &page,
        &dir.join("profile"),
        &[&format!("--screenshot={}", shot.display())],
    );
    assert!(
        console_lines(&stderr).is_empty(),
        "console: {:#?}",
        console_lines(&stderr)
    );
    let img = image::open(&shot)
        .expect("chromium wrote a PNG screenshot")
        .to_rgb8();
    assert_eq!(img.dimensions(), (1400, 1000));
    // The gold route's green (#2e9d4c) is on screen: the map rendered, not only text.
    let green = img.pixels().filter(|p| p.0 == [0x2e, 0x9d, 0x4c]).count();
    assert!(green > 200, "{green} route pixels in the screenshot");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn decision_records_render_in_chromium() {
    chromium();
    let dir = std::env::temp_dir().join(format!("report_decisions_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let ds = map2seq_sample();
    let inst = &ds.instances[0];
    // An agent that stopped at once, its one decision recorded, then a path-only line.
    let line = serde_json::json!({
        "id": inst.id, "actions": ["stop"], "stopped": true,
        "decisions": [{"step": 0, "observation": ["There is a 3-way <intersection>. <!--<script>"],
                       "chosen": "stop", "top": [[" stop", 0.61], [" </script>", 0.2]]}],
    });
    let other = &ds.instances[1];
    let path_only = serde_json::json!({"id": other.id, "path": [ds.graph.panoid(other.route[0])]});
    let file = dir.join("mine.jsonl");
    std::fs::write(&file, format!("{line}\n{path_only}\n")).unwrap();
    let out = bin()
        .args(["report", "--trajectories"])
        .arg(&file)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let page = dir.join("mine.report.html");
    let (dom, stderr) = browse(&page, &dir.join("profile"), &["--dump-dom"]);
    assert!(
        console_lines(&stderr).is_empty(),
        "console: {:#?}",
        console_lines(&stderr)
    );
    assert_eq!(table_ids(&dom), [inst.id.clone(), other.id.clone()]);
    // Text from the file is shown as text, never as markup.
    assert!(
        dom.contains("There is a 3-way &lt;intersection&gt;. &lt;!--&lt;script&gt;"),
        "observation"
    );
    assert!(
        dom.contains("61.0%") && dom.contains("&lt;/script&gt;"),
        "candidates"
    );
    std::fs::remove_dir_all(&dir).ok();
}
