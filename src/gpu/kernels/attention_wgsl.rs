//! The generated parts of shaders/attention.wgsl: its load helpers, and the subgroup and split
//! entry points with their per-key code unrolled (constant indices keep private arrays in
//! registers on lavapipe; a dynamically indexed one is per-lane memory).

/// The three load helpers of the register variant, vec4 when head_dim allows it.
pub(super) fn load_fns(head_dim: usize) -> String {
    let mut text = String::new();
    for (name, buf) in [("q", "q"), ("k", "k"), ("v", "v")] {
        let body = if head_dim.is_multiple_of(4) {
            format!("return {buf}4[(base >> 2u) + c];")
        } else {
            format!(
                "var r = vec4<f32>(0.0);\n    for (var t = 0u; t < 4u; t = t + 1u) {{\n        \
                 let d = c * 4u + t;\n        if (d < D) {{ r[t] = {buf}[base + d]; }}\n    }}\n    return r;"
            )
        };
        text.push_str(&format!(
            "fn load_{name}4(base: u32, c: u32) -> vec4<f32> {{\n    {body}\n}}\n"
        ));
    }
    text
}

const SUBGROUP_SOURCE: &str = include_str!("../../../shaders/attention_subgroup.wgsl");
const SPLIT_SOURCE: &str = include_str!("../../../shaders/attention_split.wgsl");

/// shaders/attention_split.wgsl with its per-key code unrolled over the `group` query heads
/// of a KV head and the `d4` vec4s of a head.
pub(super) fn split_entry(group: usize, d4: usize) -> String {
    let (mut init, mut key, mut write) = (String::new(), String::new(), String::new());
    for c in 0..d4 {
        key += &format!("let k{c} = load_k4(kv_base, {c}u);\n        ");
    }
    for g in 0..group {
        init += &format!(
            "let qb{g} = (bi * p.n_heads + kvh * GROUP + {g}u) * D;\n    \
             var m{g} = NEG_BIG;\n    var l{g} = 0.0;\n    "
        );
        let (mut score, mut rescale) = (Vec::new(), String::new());
        for c in 0..d4 {
            let i = g * d4 + c;
            init += &format!(
                "qs[{i}] = load_q4(qb{g}, {c}u) * p.scale;\n    acc[{i}] = vec4<f32>(0.0);\n    "
            );
            score.push(format!("qs[{i}] * k{c}"));
            rescale += &format!("acc[{i}] = acc[{i}] * corr;\n            ");
            write += &format!("part[slot0 + {g}u * head_stride + {c}u] = acc[{i}];\n    ");
        }
        write += &format!(
            "part[slot0 + {g}u * head_stride + D4] = vec4<f32>(m{g}, l{g}, 0.0, 0.0);\n    "
        );
        key += &format!(
            "let s4_{g} = {};\n        let s{g} = s4_{g}.x + s4_{g}.y + s4_{g}.z + s4_{g}.w;\n        \
             if (s{g} > m{g}) {{\n            let corr = exp(m{g} - s{g});\n            \
             l{g} = l{g} * corr;\n            {rescale}m{g} = s{g};\n        }}\n        \
             let p{g} = exp(s{g} - m{g});\n        l{g} = l{g} + p{g};\n        ",
            score.join(" + ")
        );
    }
    for c in 0..d4 {
        key += &format!("let v{c} = load_v4(kv_base, {c}u);\n        ");
        for g in 0..group {
            let i = g * d4 + c;
            key += &format!("acc[{i}] = fma(vec4<f32>(p{g}), v{c}, acc[{i}]);\n        ");
        }
    }
    crate::gpu::pipelines::expand_template(
        SPLIT_SOURCE,
        &[
            ("GROUP", group.to_string()),
            ("SPLIT_INIT", init),
            ("SPLIT_KEY", key),
            ("SPLIT_WRITE", write),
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
        shared_score += &format!("let kl{t} = k4[kv4 + lane * PER + {t}u];\n            ");
        shared_acc += &format!("let vl{t} = v4[kv4 + lane * PER + {t}u];\n            ");
    }
    let (mut own_score, mut own_acc) = (String::new(), String::new());
    for c in 0..d4 {
        let (from, t) = (c / per, c % per);
        shared_score +=
            &format!("s4 = fma(qs[{c}], subgroupBroadcast(kl{t}, {from}u), s4);\n            ");
        shared_acc += &format!(
            "acc[{c}] = fma(vec4<f32>(pj), subgroupBroadcast(vl{t}, {from}u), acc[{c}] * corr);\n            "
        );
        own_score += &format!("s4 = fma(qs[{c}], k4[kv4 + {c}u], s4);\n            ");
        own_acc +=
            &format!("acc[{c}] = fma(vec4<f32>(pj), v4[kv4 + {c}u], acc[{c}]);\n            ");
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
