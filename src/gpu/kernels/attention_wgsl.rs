//! The generated parts of shaders/attention.wgsl: the shader description a dispatch compiles
//! ([`AttentionShader`], with its bindings), its load helpers, and the subgroup and scores
//! entry points with their per-key code unrolled (constant indices keep private arrays in
//! registers on lavapipe; a dynamically indexed one is per-lane memory).
use crate::gpu::{texel_tensor, Slot};

/// Everything the generated attention WGSL and its bindings depend on: one module, whose
/// entry points are chosen per dispatch. The launcher fills it from its operands and the
/// registry; the WGSL variants test enumerates it.
#[derive(Clone, Copy, Debug)]
pub(super) struct AttentionShader {
    pub head_dim: usize,
    /// Query heads per KV head.
    pub group: usize,
    /// attention_subgroup (8 lanes share k/v loads) is generated.
    pub subgroup: bool,
    /// The two-pass few-rows entries (attention_scores, attention_weigh) are generated.
    pub few_rows: bool,
    /// k and v are texel tensors; q, the output and the scores have texel copies.
    pub kv_textures: bool,
    pub q_texels: bool,
    pub out_texels: bool,
    pub score_texels: bool,
}

impl AttentionShader {
    pub(super) fn defines(&self) -> Vec<(&'static str, String)> {
        let head_dim = self.head_dim;
        // Only the entry points this shader's dispatches use are generated; the others stay
        // empty.
        let subgroup_code = match self.subgroup {
            true => subgroup_entry(head_dim / 32),
            false => String::new(),
        };
        let scores_code = match self.few_rows {
            true => scores_entry(
                self.group,
                head_dim.div_ceil(4),
                self.score_texels,
                self.out_texels,
            ),
            false => String::new(),
        };
        vec![
            ("HEAD_DIM", head_dim.to_string()),
            ("HEAD_DIM4", head_dim.div_ceil(4).to_string()),
            ("HEAD_CHUNKS", head_dim.div_ceil(64).to_string()),
            (
                "LOAD_FNS",
                load_fns(head_dim, self.kv_textures, self.q_texels),
            ),
            ("SUBGROUP_ENTRY", subgroup_code),
            ("SCORES_ENTRY", scores_code),
        ]
    }

    /// Bindings 1..: q, k, v, seq, out, lse, row_seq; the few-rows passes add the scores
    /// (`scores`, see [`scores_slots`]) and the output's texels.
    pub(super) fn bindings(&self, scores: Option<Slot>) -> Vec<Slot> {
        let texture_or_read =
            |texture: bool, name: &'static str, tex_name: &'static str| match texture {
                true => Slot::texture(tex_name),
                false => Slot::read(name),
            };
        let mut bindings = vec![
            texture_or_read(self.q_texels, "q", "q_tex"),
            texture_or_read(self.kv_textures, "k", "k_tex"),
            texture_or_read(self.kv_textures, "v", "v_tex"),
            Slot::read("seq"),
            Slot::read_write("out"),
            Slot::read_write("lse"),
            Slot::read("row_seq"),
        ];
        if let Some(slot) = scores {
            bindings.push(slot);
            if self.out_texels {
                bindings.push(Slot::texture_write("out_texels"));
            }
        }
        bindings
    }
}

/// The scores binding of (attention_scores, attention_weigh): one read_write buffer, or a
/// texel tensor the scores pass writes and the weighting pass reads.
pub(super) fn scores_slots(texels: bool) -> (Slot, Slot) {
    match texels {
        true => (
            Slot::texture_write("scores_out"),
            Slot::texture("scores_in"),
        ),
        false => (Slot::read_write("scores"), Slot::read_write("scores")),
    }
}

/// The k and v bindings (2 and 3) and the load helpers every entry point reads q, k and v
/// through: `load_q4/k4/v4(base, c)`, dims 4c..4c+3 of the row starting at element `base`
/// (vec4 loads when head_dim allows it, else guarded scalar ones), and `load_k1/v1(e)`, one
/// element. With `kv_textures` k and v are texel tensors (gpu::texel_tensor), read with
/// texel loads (head_dim a multiple of 4); with `q_texels` so is q.
pub(super) fn load_fns(head_dim: usize, kv_textures: bool, q_texels: bool) -> String {
    let mut text = String::new();
    if q_texels {
        // q's texel copy (head_dim a multiple of 4), binding 1 like its buffer: the entry
        // points that read q through load_q4 use this one only.
        text += &texel_tensor::wgsl_load(1, "q_tex", "q_vec4");
        text += "fn load_q4(base: u32, c: u32) -> vec4<f32> {\n    return q_vec4((base >> 2u) + c);\n}\n";
    }
    if kv_textures {
        for name in ["k", "v"] {
            let binding = if name == "k" { 2 } else { 3 };
            text +=
                &texel_tensor::wgsl_load(binding, &format!("{name}_tex"), &format!("{name}_vec4"));
            text += &format!(
                "fn load_{name}4(base: u32, c: u32) -> vec4<f32> {{\n    return {name}_vec4((base >> 2u) + c);\n}}\n\
                 fn load_{name}1(e: u32) -> f32 {{\n    return {name}_vec4(e >> 2u)[e & 3u];\n}}\n"
            );
        }
    } else {
        for (name, binding) in [("k", 2), ("v", 3)] {
            text += &format!(
                "@group(0) @binding({binding}) var<storage, read> {name}: array<f32>;\n\
                 @group(0) @binding({binding}) var<storage, read> {name}4: array<vec4<f32>>;\n\
                 fn load_{name}1(e: u32) -> f32 {{\n    return {name}[e];\n}}\n"
            );
        }
    }
    let names: &[&str] = match (kv_textures, q_texels) {
        (true, true) => &[],
        (true, false) => &["q"],
        (false, true) => &["k", "v"],
        (false, false) => &["q", "k", "v"],
    };
    for name in names {
        let body = if head_dim.is_multiple_of(4) {
            format!("return {name}4[(base >> 2u) + c];")
        } else {
            format!(
                "var r = vec4<f32>(0.0);\n    for (var t = 0u; t < 4u; t = t + 1u) {{\n        \
                 let d = c * 4u + t;\n        if (d < D) {{ r[t] = {name}[base + d]; }}\n    }}\n    return r;"
            )
        };
        text.push_str(&format!(
            "fn load_{name}4(base: u32, c: u32) -> vec4<f32> {{\n    {body}\n}}\n"
        ));
    }
    text
}

const SUBGROUP_SOURCE: &str = include_str!("../../../shaders/attention_subgroup.wgsl");
const SCORES_SOURCE: &str = include_str!("../../../shaders/attention_scores.wgsl");

/// shaders/attention_scores.wgsl with its per-key code unrolled over the `group` query heads
/// of a KV head (and, for the scores, the KEYS = 8 keys of an invocation and the `d4` vec4s of
/// a head).
pub(super) fn scores_entry(
    group: usize,
    d4: usize,
    score_texels: bool,
    out_texels: bool,
) -> String {
    const KEYS: usize = 8;
    const C: [&str; 4] = ["x", "y", "z", "w"];
    let mut scores = String::new();
    for g in 0..group {
        for c in 0..d4 {
            scores +=
                &format!("let q{g}_{c} = load_q4((q_head0 + {g}u) * D, {c}u) * p.scale;\n    ");
        }
        for h in 0..KEYS / 4 {
            scores += &format!("var s{g}_{h} = vec4<f32>(0.0);\n    ");
        }
    }
    for t in 0..KEYS {
        scores +=
            &format!("{{\n        let kb = kv_row(owner.x, min(j0 + {t}u, last), kvh);\n        ");
        for c in 0..d4 {
            scores += &format!("let k{c} = load_k4(kb, {c}u);\n        ");
        }
        for g in 0..group {
            let mut chain = "vec4<f32>(0.0)".to_string();
            for c in 0..d4 {
                chain = format!("fma(q{g}_{c}, k{c}, {chain})");
            }
            scores += &format!(
                "let a{g} = {chain};\n        s{g}_{}.{} = a{g}.x + a{g}.y + a{g}.z + a{g}.w;\n        ",
                t / 4,
                C[t % 4]
            );
        }
        scores += "}\n    ";
    }
    for g in 0..group {
        for h in 0..KEYS / 4 {
            scores += &format!(
                "score_store(((q_head0 + {g}u) * p.score_stride + j0) / 4u + {h}u, s{g}_{h});\n    "
            );
        }
    }
    let (mut init, mut keys, mut write) = (String::new(), String::new(), String::new());
    for g in 0..group {
        init += &format!(
            "var m{g} = NEG_BIG;\n    var l{g} = 0.0;\n    var acc{g} = vec4<f32>(0.0);\n    "
        );
        keys += &format!(
            "{{\n            \
             let s = select(vec4<f32>(NEG_BIG), score_load(s_base + {g}u * s_stride + j / 4u), live);\n            \
             let m_new = max(m{g}, max(max(s.x, s.y), max(s.z, s.w)));\n            \
             let corr = exp(m{g} - m_new);\n            \
             let w = exp(s - vec4<f32>(m_new));\n            \
             l{g} = fma(l{g}, corr, w.x + w.y + w.z + w.w);\n            \
             acc{g} = fma(vec4<f32>(w.w), v3, fma(vec4<f32>(w.z), v2, fma(vec4<f32>(w.y), v1, fma(vec4<f32>(w.x), v0, acc{g} * corr))));\n            \
             m{g} = m_new;\n        }}\n        "
        );
        write += &format!(
            "var inv{g} = 0.0;\n    if (l{g} > 0.0) {{ inv{g} = 1.0 / l{g}; }}\n    \
             if (visible > p.score_stride) {{ inv{g} = nan_from(0x7fc00000u); m{g} = inv{g}; }}\n    \
             for (var t = 0u; t < 4u; t = t + 1u) {{\n        \
             if (c * 4u + t < D) {{ out[(q_head0 + {g}u) * D + c * 4u + t] = acc{g}[t] * inv{g}; }}\n    }}\n    \
             if (OUT_TEXELS) {{ ostore((q_head0 + {g}u) * D4 + c, acc{g} * inv{g}); }}\n    \
             if (c == 0u) {{ finish_lse(q_head0 + {g}u, m{g}, l{g}); }}\n    "
        );
    }
    crate::gpu::pipelines::expand_template(
        SCORES_SOURCE,
        &[
            ("GROUP", group.to_string()),
            ("SCORES_DECL", scores_decl(score_texels)),
            ("OUT_TEXELS", out_texels.to_string()),
            (
                "OUT_TEXELS_DECL",
                if out_texels {
                    texel_tensor::wgsl_store(9, "out_texels", "ostore")
                } else {
                    "fn ostore(i: u32, v: vec4<f32>) {}".to_string()
                },
            ),
            ("SCORES_BODY", scores),
            ("WEIGH_INIT", init),
            ("WEIGH_KEYS", keys),
            ("WEIGH_WRITE", write),
        ],
    )
}

/// shaders/attention_subgroup.wgsl with its per-key code unrolled over the head's vec4s.
/// Shared: lane `L` loads vec4s `L·per .. L·per + per` of the key's k (then v) row and vec4
/// `c` comes from lane `c / per` by broadcast. Own: each lane loads every vec4 itself.
pub(super) fn subgroup_entry(per: usize) -> String {
    let d4 = per * 8;
    let (mut shared_score, mut shared_acc) = (String::new(), String::new());
    for t in 0..per {
        shared_score += &format!("let kl{t} = load_k4(0u, kv4 + lane * PER + {t}u);\n            ");
        shared_acc += &format!("let vl{t} = load_v4(0u, kv4 + lane * PER + {t}u);\n            ");
    }
    let (mut own_score, mut own_acc) = (String::new(), String::new());
    for c in 0..d4 {
        let (from, t) = (c / per, c % per);
        shared_score +=
            &format!("s4 = fma(qs[{c}], subgroupBroadcast(kl{t}, {from}u), s4);\n            ");
        shared_acc += &format!(
            "acc[{c}] = fma(vec4<f32>(pj), subgroupBroadcast(vl{t}, {from}u), acc[{c}] * corr);\n            "
        );
        own_score += &format!("s4 = fma(qs[{c}], load_k4(0u, kv4 + {c}u), s4);\n            ");
        own_acc += &format!(
            "acc[{c}] = fma(vec4<f32>(pj), load_v4(0u, kv4 + {c}u), acc[{c}]);\n            "
        );
    }
    crate::gpu::pipelines::expand_template(
        SUBGROUP_SOURCE,
        &[
            ("PER_LANE", per.to_string()),
            ("SHARED_SCORE", shared_score),
            ("SHARED_ACC", shared_acc),
            ("OWN_SCORE", own_score),
            ("OWN_ACC", own_acc),
        ],
    )
}

/// The scores (binding 8) and `score_store(i, v)` / `score_load(i)` of their vec4 `i`: a
/// storage buffer, or a texel tensor that the scores pass binds write-only and the weighting
/// pass read-only (two declarations of binding 8, one used by each entry point).
fn scores_decl(texels: bool) -> String {
    if texels {
        format!(
            "{}{}",
            texel_tensor::wgsl_store(8, "scores_out", "score_store"),
            texel_tensor::wgsl_load(8, "scores_in", "score_load")
        )
    } else {
        "@group(0) @binding(8) var<storage, read_write> scores4: array<vec4<f32>>;\n\
         fn score_store(i: u32, v: vec4<f32>) {\n    scores4[i] = v;\n}\n\
         fn score_load(i: u32) -> vec4<f32> {\n    return scores4[i];\n}\n"
            .to_string()
    }
}
