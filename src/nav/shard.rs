//! Shards of a split for runs spread over many machines (Slurm job arrays, Kubernetes Indexed
//! Jobs), and the sidecar record (`FILE.meta.json`) that says what produced a trajectories
//! file, so `merge` can refuse parts that do not belong together.
//!
//! Shard K of N holds the instances whose position in the split is K modulo N: a fixed
//! partition that depends on nothing but the split (not the batch size, the adapter or
//! `--limit`), interleaved so that every shard gets a similar mix of episodes, and shard K of
//! the first M instances is a prefix of shard K of the whole split (a larger `--limit` resumes).
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::dataset::Dataset;
use super::error::{io_err, NavError, NavResult};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Shard {
    /// From 0 to `count - 1` (a Slurm array task id or Kubernetes' JOB_COMPLETION_INDEX).
    pub index: usize,
    pub count: usize,
}

impl Shard {
    /// Whether the instance at `position` in the split belongs to this shard.
    pub fn holds(&self, position: usize) -> bool {
        position % self.count == self.index
    }

    /// The positions of this shard among the first `n` instances.
    pub fn positions(&self, n: usize) -> Vec<usize> {
        (self.index..n).step_by(self.count).collect()
    }
}

impl std::fmt::Display for Shard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

impl std::str::FromStr for Shard {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let bad = || {
            format!(
                "--shard {s:?}: expected K/N with 0 <= K < N, e.g. 0/4 for the first of 4 shards \
                 (Slurm: $SLURM_ARRAY_TASK_ID/$SLURM_ARRAY_TASK_COUNT)"
            )
        };
        let (k, n) = s.split_once('/').ok_or_else(bad)?;
        let index: usize = k.trim().parse().map_err(|_| bad())?;
        let count: usize = n.trim().parse().map_err(|_| bad())?;
        if count == 0 || index >= count {
            return Err(bad());
        }
        Ok(Shard { index, count })
    }
}

/// Positions of the split a run covers: the first `limit` instances (all without one), and of
/// those only the shard's.
pub fn covered_positions(total: usize, limit: Option<usize>, shard: Option<Shard>) -> Vec<usize> {
    let n = total.min(limit.unwrap_or(usize::MAX));
    match shard {
        Some(s) => s.positions(n),
        None => (0..n).collect(),
    }
}

/// In words, for error messages: "--limit 4 and --shard 1/3 cover ...".
pub fn describe_coverage(total: usize, limit: Option<usize>, shard: Option<Shard>) -> String {
    let first = match limit {
        Some(n) if n < total => format!("the first {n} of the {total} instances"),
        _ => format!("all {total} instances"),
    };
    match shard {
        Some(s) => format!(
            "shard {s} of {first} (the positions that are {} modulo {})",
            s.index, s.count
        ),
        None => first,
    }
}

/// The sidecar of a trajectories file: where its episodes come from and what made them.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunMeta {
    /// [`META_FORMAT`].
    pub format: String,
    pub dataset: String,
    pub scenario: String,
    pub split: String,
    /// `--data-dir` as given (None: the embedded sample); not compared (mounts differ).
    pub data_dir: Option<String>,
    /// Instances in the split, and a digest of their ids in order: parts of one split agree.
    pub split_instances: usize,
    pub split_digest: String,
    /// The run's `--limit` (None: the whole split).
    pub limit: Option<usize>,
    pub shard: Option<Shard>,
    /// The agent and every flag that changes its choices (not batch size or adapter).
    pub config: serde_json::Value,
    /// The decision model's path as given, and the SHA-256 of every weight file the agent
    /// read (model, LoRA adapter, map weights); None for agents without weights.
    pub model: Option<String>,
    pub weights_digest: Option<String>,
}

pub const META_FORMAT: &str = "navagent-gpu trajectories meta 1";

/// `FILE.meta.json` beside `FILE`.
pub fn meta_path(trajectories: &Path) -> PathBuf {
    let mut name = trajectories
        .file_name()
        .map(|n| n.to_os_string())
        .unwrap_or_default();
    name.push(".meta.json");
    trajectories.with_file_name(name)
}

impl RunMeta {
    /// The split's part of the record (dataset, scenario, split, size, digest).
    pub fn for_split(dataset: &Dataset, data_dir: Option<&Path>) -> RunMeta {
        let mut ids = Vec::new();
        for i in &dataset.instances {
            ids.extend_from_slice(i.id.as_bytes());
            ids.push(b'\n');
        }
        RunMeta {
            format: META_FORMAT.into(),
            dataset: dataset.name.as_str().into(),
            scenario: dataset.scenario.as_str().into(),
            split: dataset.split.clone(),
            data_dir: data_dir.map(|d| d.display().to_string()),
            split_instances: dataset.instances.len(),
            split_digest: sha256_hex(&ids),
            limit: None,
            shard: None,
            config: serde_json::Value::Null,
            model: None,
            weights_digest: None,
        }
    }

    /// Reads `FILE.meta.json` for `FILE`; Ok(None) when there is none.
    pub fn read(trajectories: &Path) -> NavResult<Option<RunMeta>> {
        let path = meta_path(trajectories);
        if !path.exists() {
            return Ok(None);
        }
        let text = std::fs::read_to_string(&path).map_err(io_err(&path))?;
        serde_json::from_str(&text)
            .map(Some)
            .map_err(|e| NavError::Malformed {
                file: path.display().to_string(),
                line: e.line(),
                why: e.to_string(),
                expected: "the JSON object `navagent-gpu run` writes beside its trajectories",
            })
    }

    pub fn write(&self, trajectories: &Path) -> NavResult<()> {
        let value = serde_json::to_value(self).expect("the record serialises");
        super::output::write_json(&meta_path(trajectories), &value)
    }

    /// The first field in which `other` was made differently (what a resume or merge must
    /// refuse), as "field: this vs other"; `limit` and `shard` are the caller's to compare.
    pub fn difference(&self, other: &RunMeta) -> Option<String> {
        let show = |v: &dyn std::fmt::Debug| format!("{v:?}");
        let fields: [(&str, String, String); 8] = [
            ("format", show(&self.format), show(&other.format)),
            ("dataset", show(&self.dataset), show(&other.dataset)),
            ("scenario", show(&self.scenario), show(&other.scenario)),
            ("split", show(&self.split), show(&other.split)),
            (
                "split instances",
                format!(
                    "{} ({})",
                    self.split_instances,
                    &self.split_digest[..12.min(self.split_digest.len())]
                ),
                format!(
                    "{} ({})",
                    other.split_instances,
                    &other.split_digest[..12.min(other.split_digest.len())]
                ),
            ),
            (
                "agent configuration",
                self.config.to_string(),
                other.config.to_string(),
            ),
            ("model", show(&self.model), show(&other.model)),
            (
                "weights digest",
                show(&self.weights_digest),
                show(&other.weights_digest),
            ),
        ];
        fields
            .into_iter()
            .find(|(_, a, b)| a != b)
            .map(|(name, a, b)| format!("{name}: {a} vs {b}"))
    }
}

/// SHA-256 of the files at `paths` (a folder: every file under it, in sorted order, names
/// included), as hex: one digest for the weights a run read.
pub fn digest_paths(paths: &[&Path]) -> NavResult<String> {
    let mut h = Sha256::new();
    for p in paths {
        let mut files = Vec::new();
        collect_files(p, &mut files)?;
        for f in files {
            h.update(f.strip_prefix(p).unwrap_or(&f).to_string_lossy().as_bytes());
            h.update(b"\0");
            let bytes = std::fs::read(&f).map_err(io_err(&f))?;
            h.update(&bytes);
        }
    }
    Ok(hex(&h.finish()))
}

fn collect_files(p: &Path, out: &mut Vec<PathBuf>) -> NavResult<()> {
    if p.is_dir() {
        let mut entries: Vec<PathBuf> = std::fs::read_dir(p)
            .map_err(io_err(p))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .collect();
        entries.sort();
        for e in entries {
            collect_files(&e, out)?;
        }
    } else {
        out.push(p.to_path_buf());
    }
    Ok(())
}

pub fn sha256_hex(bytes: &[u8]) -> String {
    let mut h = Sha256::new();
    h.update(bytes);
    hex(&h.finish())
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// FIPS 180-4 SHA-256 (no crypto dependency for one digest of the weights).
struct Sha256 {
    state: [u32; 8],
    block: Vec<u8>,
    length_bytes: u64,
}

const K: [u32; 64] = [
    0x428a2f98, 0x71374491, 0xb5c0fbcf, 0xe9b5dba5, 0x3956c25b, 0x59f111f1, 0x923f82a4, 0xab1c5ed5,
    0xd807aa98, 0x12835b01, 0x243185be, 0x550c7dc3, 0x72be5d74, 0x80deb1fe, 0x9bdc06a7, 0xc19bf174,
    0xe49b69c1, 0xefbe4786, 0x0fc19dc6, 0x240ca1cc, 0x2de92c6f, 0x4a7484aa, 0x5cb0a9dc, 0x76f988da,
    0x983e5152, 0xa831c66d, 0xb00327c8, 0xbf597fc7, 0xc6e00bf3, 0xd5a79147, 0x06ca6351, 0x14292967,
    0x27b70a85, 0x2e1b2138, 0x4d2c6dfc, 0x53380d13, 0x650a7354, 0x766a0abb, 0x81c2c92e, 0x92722c85,
    0xa2bfe8a1, 0xa81a664b, 0xc24b8b70, 0xc76c51a3, 0xd192e819, 0xd6990624, 0xf40e3585, 0x106aa070,
    0x19a4c116, 0x1e376c08, 0x2748774c, 0x34b0bcb5, 0x391c0cb3, 0x4ed8aa4a, 0x5b9cca4f, 0x682e6ff3,
    0x748f82ee, 0x78a5636f, 0x84c87814, 0x8cc70208, 0x90befffa, 0xa4506ceb, 0xbef9a3f7, 0xc67178f2,
];

impl Sha256 {
    fn new() -> Self {
        Self {
            state: [
                0x6a09e667, 0xbb67ae85, 0x3c6ef372, 0xa54ff53a, 0x510e527f, 0x9b05688c, 0x1f83d9ab,
                0x5be0cd19,
            ],
            block: Vec::with_capacity(64),
            length_bytes: 0,
        }
    }

    fn update(&mut self, mut bytes: &[u8]) {
        self.length_bytes = self.length_bytes.wrapping_add(bytes.len() as u64);
        if !self.block.is_empty() {
            let take = (64 - self.block.len()).min(bytes.len());
            self.block.extend_from_slice(&bytes[..take]);
            bytes = &bytes[take..];
            if self.block.len() == 64 {
                let b: [u8; 64] = self.block[..].try_into().expect("64 bytes");
                self.compress(&b);
                self.block.clear();
            }
        }
        let mut chunks = bytes.chunks_exact(64);
        for c in &mut chunks {
            self.compress(c.try_into().expect("64 bytes"));
        }
        self.block.extend_from_slice(chunks.remainder());
    }

    fn finish(mut self) -> [u8; 32] {
        let bits = self.length_bytes.wrapping_mul(8);
        let mut pad = vec![0x80u8];
        pad.resize((119 - self.block.len()) % 64 + 1, 0);
        pad.extend_from_slice(&bits.to_be_bytes());
        let keep = self.length_bytes;
        self.update(&pad);
        self.length_bytes = keep;
        let mut out = [0u8; 32];
        for (o, s) in out.chunks_exact_mut(4).zip(self.state) {
            o.copy_from_slice(&s.to_be_bytes());
        }
        out
    }

    fn compress(&mut self, block: &[u8; 64]) {
        let mut w = [0u32; 64];
        for (i, c) in block.chunks_exact(4).enumerate() {
            w[i] = u32::from_be_bytes([c[0], c[1], c[2], c[3]]);
        }
        for i in 16..64 {
            let s0 = w[i - 15].rotate_right(7) ^ w[i - 15].rotate_right(18) ^ (w[i - 15] >> 3);
            let s1 = w[i - 2].rotate_right(17) ^ w[i - 2].rotate_right(19) ^ (w[i - 2] >> 10);
            w[i] = w[i - 16]
                .wrapping_add(s0)
                .wrapping_add(w[i - 7])
                .wrapping_add(s1);
        }
        let [mut a, mut b, mut c, mut d, mut e, mut f, mut g, mut h] = self.state;
        for i in 0..64 {
            let s1 = e.rotate_right(6) ^ e.rotate_right(11) ^ e.rotate_right(25);
            let ch = (e & f) ^ (!e & g);
            let t1 = h
                .wrapping_add(s1)
                .wrapping_add(ch)
                .wrapping_add(K[i])
                .wrapping_add(w[i]);
            let s0 = a.rotate_right(2) ^ a.rotate_right(13) ^ a.rotate_right(22);
            let maj = (a & b) ^ (a & c) ^ (b & c);
            let t2 = s0.wrapping_add(maj);
            h = g;
            g = f;
            f = e;
            e = d.wrapping_add(t1);
            d = c;
            c = b;
            b = a;
            a = t1.wrapping_add(t2);
        }
        for (s, v) in self.state.iter_mut().zip([a, b, c, d, e, f, g, h]) {
            *s = s.wrapping_add(v);
        }
    }
}
