//! The cluster files of deploy/ (issue 16), checked without a cluster: the Slurm script run
//! as each array task would run it (SLURM_ARRAY_TASK_ID/COUNT set by hand) and as the merge
//! job, its submit step against a stand-in `sbatch`; the Kubernetes YAML parsed and checked for
//! the Indexed Job, the shared volume and the merge Job, and its shell commands run here; the
//! Dockerfile's build steps compared with the README's. Docker itself is not needed.
mod common;

use common::cli::{ok, scratch};
use std::path::Path;
use std::process::Command;

const ROOT: &str = env!("CARGO_MANIFEST_DIR");
const BIN: &str = env!("CARGO_BIN_EXE_navagent-gpu");

fn read(p: &Path) -> String {
    std::fs::read_to_string(p).unwrap()
}

/// The unsharded gold run over the first 12 sample instances.
fn whole_run(dir: &Path) -> String {
    let whole = dir.join("whole.jsonl");
    ok(&Command::new(BIN)
        .args([
            "run", "--agent", "gold", "--limit", "12", "--quiet", "--out",
        ])
        .arg(&whole)
        .env_remove("NAVAGENT_DATA_DIR")
        .output()
        .unwrap());
    read(&whole)
}

fn sbatch_script() -> Command {
    let mut c = Command::new("bash");
    c.arg(Path::new(ROOT).join("deploy/slurm/run_split.sbatch"))
        .current_dir(ROOT)
        .env_remove("NAVAGENT_DATA_DIR")
        .env_remove("MODE")
        .env_remove("SLURM_ARRAY_TASK_ID")
        .env_remove("SLURM_ARRAY_TASK_MIN")
        .env_remove("SLURM_SUBMIT_DIR");
    c
}

#[test]
fn slurm_array_tasks_and_the_merge_job_reproduce_the_unsharded_run() {
    let dir = scratch("deploy-slurm");
    let out = dir.join("sweep");
    // Slurm numbers tasks from --array's first id; the script takes SLURM_ARRAY_TASK_MIN off.
    for (task, min) in [(5, 5), (6, 5), (7, 5)] {
        ok(&sbatch_script()
            .env("SLURM_ARRAY_TASK_ID", task.to_string())
            .env("SLURM_ARRAY_TASK_MIN", min.to_string())
            .env("SLURM_ARRAY_TASK_COUNT", "3")
            .env("NAVAGENT", BIN)
            .env("OUT_DIR", &out)
            .env("RUN_ARGS", "--agent gold --limit 12")
            .output()
            .unwrap());
    }
    for k in 0..3 {
        assert!(out.join(format!("shard-{k}-of-3.jsonl")).exists());
    }
    let printed = ok(&sbatch_script()
        .env("MODE", "merge")
        .env("SHARDS", "3")
        .env("NAVAGENT", BIN)
        .env("OUT_DIR", &out)
        .output()
        .unwrap());
    assert!(printed.contains("12 predictions"), "{printed}");
    assert_eq!(read(&out.join("trajectories.jsonl")), whole_run(&dir));
    assert!(out.join("metrics.json").exists());
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn slurm_submit_step_submits_the_array_and_a_dependent_merge() {
    let dir = scratch("deploy-submit");
    // A stand-in sbatch: logs its arguments and answers a job id (`--parsable`).
    let fake = dir.join("bin");
    std::fs::create_dir_all(&fake).unwrap();
    let log = dir.join("sbatch.log");
    std::fs::write(
        fake.join("sbatch"),
        format!(
            "#!/usr/bin/env bash\necho \"$* MODE=$MODE\" >> {}\nn=$(wc -l < {0})\necho \"$((4000 + n));cluster\"\n",
            log.display()
        ),
    )
    .unwrap();
    ok(&Command::new("chmod")
        .arg("+x")
        .arg(fake.join("sbatch"))
        .output()
        .unwrap());
    let path = format!(
        "{}:{}",
        fake.display(),
        std::env::var("PATH").unwrap_or_default()
    );
    let printed = ok(&sbatch_script()
        .env("PATH", path)
        .env("SHARDS", "8")
        .env("OUT_DIR", dir.join("sweep"))
        .env("RUN_ARGS", "--agent gold")
        .output()
        .unwrap());
    assert!(
        printed.contains("job array 4001 and the merge as job 4002"),
        "{printed}"
    );
    let calls: Vec<String> = read(&log).lines().map(String::from).collect();
    assert_eq!(calls.len(), 2, "{calls:?}");
    assert!(
        calls[0].contains("--array=0-7") && calls[0].contains("--gres=gpu:1"),
        "{}",
        calls[0]
    );
    assert!(calls[0].contains("MODE=shard"), "{}", calls[0]);
    assert!(
        calls[1].contains("--dependency=afterok:4001"),
        "{}",
        calls[1]
    );
    assert!(
        calls[1].contains("MODE=merge") && calls[1].contains("SHARDS=8"),
        "{}",
        calls[1]
    );
    assert!(
        !calls[1].contains("--gres"),
        "the merge needs no GPU: {}",
        calls[1]
    );
    std::fs::remove_dir_all(&dir).ok();
}

type Yaml = serde_yaml::Value;

fn get<'a>(v: &'a Yaml, path: &str) -> &'a Yaml {
    path.split('.')
        .fold(v, |v, key| match key.parse::<usize>() {
            Ok(i) => &v[i],
            Err(_) => &v[key],
        })
}

fn text(v: &Yaml, path: &str) -> String {
    get(v, path)
        .as_str()
        .unwrap_or_else(|| panic!("{path} is not a string"))
        .to_string()
}

fn env(container: &Yaml, name: &str) -> String {
    get(container, "env")
        .as_sequence()
        .unwrap()
        .iter()
        .find(|e| e["name"].as_str() == Some(name))
        .and_then(|e| e["value"].as_str())
        .unwrap_or_else(|| panic!("no env {name}"))
        .to_string()
}

#[test]
fn k8s_yaml_has_an_indexed_job_a_shared_volume_and_a_merge_job_whose_commands_work() {
    let yaml = read(&Path::new(ROOT).join("deploy/k8s/run-split.yaml"));
    let docs: Vec<Yaml> = serde_yaml::Deserializer::from_str(&yaml)
        .map(|d| serde::Deserialize::deserialize(d).unwrap())
        .collect();
    let find = |kind: &str, name: &str| {
        docs.iter()
            .find(|d| {
                d["kind"].as_str() == Some(kind) && d["metadata"]["name"].as_str() == Some(name)
            })
            .unwrap_or_else(|| panic!("no {kind} {name}"))
    };
    let pvc = find("PersistentVolumeClaim", "navagent-runs");
    assert_eq!(
        text(pvc, "spec.accessModes.0"),
        "ReadWriteMany",
        "every shard's pod writes it"
    );
    let shards = find("Job", "navagent-run-split");
    assert_eq!(text(shards, "spec.completionMode"), "Indexed");
    let n = get(shards, "spec.completions").as_u64().unwrap();
    assert_eq!(get(shards, "spec.parallelism").as_u64(), Some(n));
    let shard = get(shards, "spec.template.spec.containers.0");
    assert_eq!(
        env(shard, "SHARDS"),
        n.to_string(),
        "SHARDS is the number of completions"
    );
    assert!(get(shard, "resources.limits")["nvidia.com/gpu"]
        .as_u64()
        .is_some());
    assert!(
        env(shard, "NVIDIA_DRIVER_CAPABILITIES").contains("graphics"),
        "Vulkan needs it"
    );
    let merge = find("Job", "navagent-merge-split");
    let merger = get(merge, "spec.template.spec.containers.0");
    assert_eq!(env(merger, "SHARDS"), n.to_string());
    assert_eq!(env(merger, "RUN_NAME"), env(shard, "RUN_NAME"));
    for job in [shards, merge] {
        let spec = get(job, "spec.template.spec");
        let claim = get(spec, "volumes")
            .as_sequence()
            .unwrap()
            .iter()
            .find(|v| v["persistentVolumeClaim"]["claimName"].as_str() == Some("navagent-runs"));
        let volume = text(claim.expect("the runs volume"), "name");
        let mounted = get(spec, "containers.0.volumeMounts")
            .as_sequence()
            .unwrap()
            .iter()
            .any(|m| {
                m["name"].as_str() == Some(&volume) && m["mountPath"].as_str() == Some("/runs")
            });
        assert!(mounted, "{volume} mounted at /runs");
    }
    let shard_cmd = text(shard, "args.0");
    assert!(
        shard_cmd.contains("--shard \"$JOB_COMPLETION_INDEX/$SHARDS\""),
        "{shard_cmd}"
    );
    let merge_cmd = text(merger, "args.0");
    assert!(merge_cmd.contains("navagent-gpu merge"), "{merge_cmd}");

    // Both commands, run here as the pods would (the volume a scratch folder, the binary on
    // PATH, the gold agent instead of the real split).
    let dir = scratch("deploy-k8s");
    let runs = dir.join("runs");
    let bin_dir = Path::new(BIN).parent().unwrap();
    let path = format!(
        "{}:{}",
        bin_dir.display(),
        std::env::var("PATH").unwrap_or_default()
    );
    let sh = |cmd: &str, index: Option<u64>| {
        let mut c = Command::new("/bin/sh");
        c.arg("-c")
            .arg(cmd.replace("/runs", runs.to_str().unwrap()))
            .current_dir(ROOT)
            .env("PATH", &path)
            .env("SHARDS", n.to_string())
            .env("RUN_NAME", env(shard, "RUN_NAME"))
            .env("RUN_ARGS", "--agent gold --limit 12")
            .env_remove("NAVAGENT_DATA_DIR");
        if let Some(k) = index {
            c.env("JOB_COMPLETION_INDEX", k.to_string());
        }
        c.output().unwrap()
    };
    for k in 0..n {
        ok(&sh(&shard_cmd, Some(k)));
    }
    let printed = ok(&sh(&merge_cmd, None));
    assert!(printed.contains("12 predictions"), "{printed}");
    let merged = runs.join(env(shard, "RUN_NAME")).join("trajectories.jsonl");
    assert_eq!(read(&merged), whole_run(&dir));
    std::fs::remove_dir_all(&dir).ok();
}

/// The commands of a shell text: continuation lines joined, split at `&&`, trimmed.
fn commands(text: &str) -> Vec<String> {
    text.replace("\\\n", " ")
        .split("&&")
        .map(|c| c.split_whitespace().collect::<Vec<_>>().join(" "))
        .filter(|c| !c.is_empty())
        .collect()
}

#[test]
fn the_dockerfile_builds_with_the_readmes_steps() {
    let dockerfile = read(&Path::new(ROOT).join("Dockerfile"));
    let joined = dockerfile.replace("\\\n", " ");
    let mut from_docker: Vec<String> = joined
        .lines()
        .filter_map(|l| l.trim().strip_prefix("RUN "))
        .flat_map(commands)
        // Image housekeeping, not build steps.
        .filter(|c| c != "apt-get update" && !c.starts_with("rm -rf /var/lib/apt/lists"))
        .collect();
    // The README's apt-get line is the one the runtime image uses.
    from_docker.sort();
    let readme = read(&Path::new(ROOT).join("README.md"));
    let marker = "<!-- build steps: tests/deploy.rs checks them against the Dockerfile -->";
    let start = readme
        .find(marker)
        .expect("the README marks its build steps")
        + marker.len();
    let block = &readme[start..];
    let block = &block[block
        .find("```sh\n")
        .expect("a sh block follows the marker")
        + 6..];
    let block = &block[..block.find("```").unwrap()];
    let mut from_readme: Vec<String> = block
        .lines()
        .filter(|l| !l.trim_start().starts_with('#'))
        .flat_map(commands)
        .collect();
    from_readme.sort();
    assert_eq!(
        from_docker, from_readme,
        "Dockerfile RUN steps vs README build steps"
    );
    assert!(
        dockerfile.contains("mesa-vulkan-drivers"),
        "the image carries lavapipe"
    );
    assert!(dockerfile.contains("NVIDIA_DRIVER_CAPABILITIES=compute,utility,graphics"));
}
