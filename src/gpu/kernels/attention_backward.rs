//! Launcher for shaders/attention_backward.wgsl: gradients of [`attention_with_lse`]'s output
//! with respect to q, k and v, flash-style (scores recomputed from the saved log-sum-exp, no
//! score matrix kept), deterministic (every element has one writer, no float atomics).
//!
//! Layouts are the forward's (gpu::kernels::attention): q, out, d_out and dq
//! `[batch, q_len, n_heads, head_dim]`; k, v, dk and dv `[batch, kv_cap, n_kv_heads, head_dim]`
//! (storage tensors; on CPU adapters the register kernels read q, k, v and d_out from texel
//! copies made here, which lavapipe loads with one gather where a buffer load loops over the
//! lanes); lse `[batch, q_len, n_heads]`; `seq` u32 `[batch, 2]` =
//! `(kv_len, q_offset)`. Keys at `j >= kv_len` get zero gradients; so do query rows that see no key.
//!
//! The variant follows the forward's family ("attention"), so one switch picks both.
//!
//! [`attention_with_lse`]: super::attention::attention_with_lse
use super::attention::AttentionOptions;
use super::u32_of;
use crate::gpu::error::{guard, GpuResult};
use crate::gpu::texel_tensor::wgsl_load;
use crate::gpu::{
    grid_1d, Binding, DType, Defines, EntryPoint, KernelSpec, Recorder, Slot, Tensor, TexelTensor,
    Variant,
};

const SOURCE: &str = include_str!("../../../shaders/attention_backward.wgsl");
const KERNEL: &str = "attention_backward";
/// The forward's family: its variant choice (and a test's forced one) applies here too.
const VARIANT_FAMILY: &str = "attention";
/// Rows per workgroup of the register variant (shaders/attention_backward.wgsl's BLOCK).
const BLOCK: usize = 64;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct AttentionBackwardParams {
    batch: u32,
    q_len: u32,
    n_heads: u32,
    n_kv_heads: u32,
    kv_cap: u32,
    causal: u32,
    has_seq: u32,
    group: u32,
    scale: f32,
    _pad: [u32; 3],
}

/// Gradients of out = attention(q, k, v) (the same layouts and [`AttentionOptions`] as
/// `attention_with_lse`: q f32 `[batch, q_len, n_heads, head_dim]`, k/v f32
/// `[batch, kv_len, n_kv_heads, head_dim]` plain tensors, GQA, causal or not (cross-attention:
/// kv_len ≠ q_len, no mask), the same `seq` argument as the forward) from the forward's `out`
/// and `lse` and the upstream `d_out`. Returns (dq, dk, dv) in q's, k's and v's shapes.
#[track_caller]
#[allow(clippy::too_many_arguments)]
pub fn attention_backward(
    rec: &mut Recorder,
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    out: &Tensor,
    lse: &Tensor,
    d_out: &Tensor,
    seq: Option<&Tensor>,
    opts: AttentionOptions,
) -> GpuResult<(Tensor, Tensor, Tensor)> {
    guard(q.dtype() == DType::F32 && q.rank() == 4, KERNEL, || {
        format!("q must be f32 [batch, q_len, heads, head_dim], got {q:?}")
    })?;
    let (batch, q_len, n_heads, head_dim) = (q.dim(0), q.dim(1), q.dim(2), q.dim(3));
    for (name, t) in [("k", k), ("v", v)] {
        guard(t.dtype() == DType::F32 && t.rank() == 4, KERNEL, || {
            format!("{name} must be f32 [batch, kv_len, kv_heads, head_dim], got {t:?}")
        })?;
    }
    guard(k.shape() == v.shape(), KERNEL, || {
        format!("k {k:?} and v {v:?} must have the same shape")
    })?;
    let (kv_cap, n_kv_heads) = (k.dim(1), k.dim(2));
    guard(k.dim(0) == batch, KERNEL, || {
        format!(
            "q {q:?} has batch {batch} but k {k:?} has batch {}",
            k.dim(0)
        )
    })?;
    guard(k.dim(3) == head_dim && head_dim > 0, KERNEL, || {
        format!(
            "head_dim differs: q {q:?} has {head_dim}, k {k:?} has {}",
            k.dim(3)
        )
    })?;
    guard(n_kv_heads > 0 && n_heads % n_kv_heads == 0, KERNEL, || {
        format!("n_heads = {n_heads} (q {q:?}) must be a multiple of n_kv_heads = {n_kv_heads} (k {k:?})")
    })?;
    for (name, t) in [("out", out), ("d_out", d_out)] {
        guard(
            t.dtype() == DType::F32 && t.shape() == q.shape(),
            KERNEL,
            || format!("{name} must be f32 of q's shape {:?}, got {t:?}", q.shape()),
        )?;
    }
    let lse_shape = [batch, q_len, n_heads];
    guard(
        lse.dtype() == DType::F32 && lse.shape() == lse_shape,
        KERNEL,
        || {
            format!("lse must be f32 [batch, q_len, n_heads] = {lse_shape:?} (attention_with_lse's), got {lse:?}")
        },
    )?;
    if let Some(s) = seq {
        guard(
            s.dtype() == DType::U32 && s.shape() == [batch, 2],
            KERNEL,
            || format!("seq must be u32 [batch = {batch}, 2] (kv_len, q_offset), got {s:?}"),
        )?;
    }
    let rows = u32_of(batch * q_len * n_heads, KERNEL, "batch*q_len*n_heads")?;
    let kv_rows = u32_of(
        batch * kv_cap * n_kv_heads,
        KERNEL,
        "batch*kv_len*n_kv_heads",
    )?;
    u32_of(rows as usize * head_dim, KERNEL, "q elements")?;
    u32_of(kv_rows as usize * head_dim, KERNEL, "k elements")?;
    let gpu = rec.gpu();
    let params = AttentionBackwardParams {
        batch: batch as u32,
        q_len: q_len as u32,
        n_heads: n_heads as u32,
        n_kv_heads: n_kv_heads as u32,
        kv_cap: kv_cap as u32,
        causal: opts.causal as u32,
        has_seq: seq.is_some() as u32,
        group: (n_heads / n_kv_heads) as u32,
        scale: opts.scale.unwrap_or(1.0 / (head_dim as f32).sqrt()),
        _pad: [0; 3],
    };
    // (lse, D = rowsum(dO ∘ O)) per query row and head, one vec2 for the later passes.
    let stats = Tensor::empty(gpu, &[rows as usize, 2], DType::F32)?;
    let dq = Tensor::empty(gpu, q.shape(), DType::F32)?;
    let dk = Tensor::empty(gpu, k.shape(), DType::F32)?;
    let dv = Tensor::empty(gpu, k.shape(), DType::F32)?;
    let variant = gpu.registry.variant(VARIANT_FAMILY);
    // Lanes share the loads of the rows they loop over (see the shader) when a subgroup is
    // exactly 8 lanes and they split a head's vec4s evenly.
    let share = variant == Variant::Register
        && gpu.registry.subgroup_loads()
        && gpu.info.subgroup_min_size == 8
        && gpu.info.subgroup_max_size == 8
        && head_dim.is_multiple_of(32);
    // The register kernels loop over rows of the other side (k and v for dq, q and d_out for
    // dk and dv): on CPU adapters they read all four from texel copies.
    let texels = match variant == Variant::Register
        && gpu.registry.texture_weights()
        && head_dim.is_multiple_of(4)
    {
        true => texel_copies(rec, [d_out, q, k, v]),
        false => None,
    };
    let with_texels = texels.is_some();
    let build = || backward_defines(head_dim, share, with_texels);
    let dispatch =
        |rec: &mut Recorder, entry: EntryPoint, tensors: &[Binding], groups: [u32; 3]| {
            let spec = KernelSpec {
                family: KERNEL,
                source: SOURCE,
                entry: entry.name,
                defines: Defines::Generated {
                    key: format!("head_dim {head_dim} share {share} texels {with_texels}"),
                    build: &build,
                },
                bindings: entry.bindings,
            };
            rec.dispatch_bindings(&spec, &params, tensors, groups)
        };
    let t = Binding::Tensor;
    dispatch(
        rec,
        DELTA,
        &[t(d_out), t(&stats), t(lse), t(out)],
        grid_1d(gpu, rows.div_ceil(64)),
    )?;
    // Without seq, q stands in for the unused (read-only) binding.
    let seq_t = seq.unwrap_or(q);
    let [_, dq_entry, dkv_entry, _, _] = entry_points(with_texels);
    let (dq_entry, dkv_entry, dq_groups, dkv_groups) = match variant {
        // One workgroup per (sequence, head) and block of 64 rows.
        Variant::Register => (
            dq_entry,
            dkv_entry,
            u32_of(batch * n_heads * q_len.div_ceil(BLOCK), KERNEL, "dq blocks")?,
            u32_of(
                batch * n_kv_heads * kv_cap.div_ceil(BLOCK),
                KERNEL,
                "dk blocks",
            )?,
        ),
        Variant::Workgroup => (DQ_WORKGROUP, DKV_WORKGROUP, rows, kv_rows),
    };
    let [d_out_b, q_b, k_b, v_b] = match &texels {
        Some([a, b, c, d]) => [a, b, c, d].map(|x| Binding::Texture(x.view())),
        None => [d_out, q, k, v].map(t),
    };
    dispatch(
        rec,
        dq_entry,
        &[d_out_b, t(&stats), q_b, k_b, v_b, t(seq_t), t(&dq)],
        grid_1d(gpu, dq_groups),
    )?;
    dispatch(
        rec,
        dkv_entry,
        &[d_out_b, t(&stats), q_b, k_b, v_b, t(seq_t), t(&dk), t(&dv)],
        grid_1d(gpu, dkv_groups),
    )?;
    Ok((dq, dk, dv))
}

/// Texel copies of all four tensors, or None when one does not fit the layout.
fn texel_copies(rec: &mut Recorder, tensors: [&Tensor; 4]) -> Option<[TexelTensor; 4]> {
    let [a, b, c, d] = tensors.map(|x| rec.texel_copy(x));
    Some([a?, b?, c?, d?])
}

/// The delta pass writes the stats (lse, D) from lse and the forward's output.
const DELTA_BINDINGS: &[Slot] = &[
    Slot::read("d_out"),
    Slot::read_write("stats_w"),
    Slot::read("lse_in"),
    Slot::read("out_in"),
];
const DQ_BINDINGS: &[Slot] = &[
    Slot::read("d_out"),
    Slot::read("stats"),
    Slot::read("q"),
    Slot::read("k"),
    Slot::read("v"),
    Slot::read("seq"),
    Slot::read_write("dq"),
];
const DKV_BINDINGS: &[Slot] = &[
    Slot::read("d_out"),
    Slot::read("stats"),
    Slot::read("q"),
    Slot::read("k"),
    Slot::read("v"),
    Slot::read("seq"),
    Slot::read_write("dk"),
    Slot::read_write("dv"),
];
/// The register passes reading d_out, q, k and v from texel copies (see [`io_fns`]).
const DQ_TEXEL_BINDINGS: &[Slot] = &[
    Slot::texture("do_tex"),
    Slot::read("stats"),
    Slot::texture("q_tex"),
    Slot::texture("k_tex"),
    Slot::texture("v_tex"),
    Slot::read("seq"),
    Slot::read_write("dq"),
];
const DKV_TEXEL_BINDINGS: &[Slot] = &[
    Slot::texture("do_tex"),
    Slot::read("stats"),
    Slot::texture("q_tex"),
    Slot::texture("k_tex"),
    Slot::texture("v_tex"),
    Slot::read("seq"),
    Slot::read_write("dk"),
    Slot::read_write("dv"),
];
const DELTA: EntryPoint = EntryPoint::new("attention_backward_delta", DELTA_BINDINGS);
const DQ_REGISTER: EntryPoint = EntryPoint::new("attention_backward_dq_register", DQ_BINDINGS);
const DKV_REGISTER: EntryPoint = EntryPoint::new("attention_backward_dkv_register", DKV_BINDINGS);
const DQ_WORKGROUP: EntryPoint = EntryPoint::new("attention_backward_dq_workgroup", DQ_BINDINGS);
const DKV_WORKGROUP: EntryPoint = EntryPoint::new("attention_backward_dkv_workgroup", DKV_BINDINGS);
const DQ_REGISTER_TEXELS: EntryPoint =
    EntryPoint::new("attention_backward_dq_register", DQ_TEXEL_BINDINGS);
const DKV_REGISTER_TEXELS: EntryPoint =
    EntryPoint::new("attention_backward_dkv_register", DKV_TEXEL_BINDINGS);

/// The entry points of the shader built by `backward_defines(.., texels)`, in dispatch order
/// (delta, the register dq and dk/dv passes, the workgroup ones); the register passes bind
/// texel copies when `texels`. The WGSL variants test checks each against naga's reflection.
pub(super) fn entry_points(texels: bool) -> [EntryPoint; 5] {
    let (dq, dkv) = match texels {
        true => (DQ_REGISTER_TEXELS, DKV_REGISTER_TEXELS),
        false => (DQ_REGISTER, DKV_REGISTER),
    };
    [DELTA, dq, dkv, DQ_WORKGROUP, DKV_WORKGROUP]
}

/// The defines of shaders/attention_backward.wgsl for one head size, with or without loads
/// shared across 8 subgroup lanes, the register passes reading buffers or texel copies.
pub(super) fn backward_defines(
    head_dim: usize,
    share: bool,
    texels: bool,
) -> Vec<(&'static str, String)> {
    let mut defines = vec![
        ("HEAD_DIM", head_dim.to_string()),
        ("HEAD_DIM4", head_dim.div_ceil(4).to_string()),
        ("HEAD_CHUNKS", head_dim.div_ceil(64).to_string()),
        ("LOAD_FNS", io_fns(head_dim, texels)),
    ];
    defines.extend(register_code(head_dim, share));
    defines
}

/// The register kernels' generated statements (see the shader), unrolled over the head's
/// vec4s: each per-vec4 template is repeated for c = 0..head_dim/4 with `#` = c. The other
/// side's row is k#/v# (dq) or q#/o# (dk, dv); with `share`, vec4 c of it is lane c / PER's
/// `..l{c % PER}`, loaded by that lane and broadcast.
fn register_code(head_dim: usize, share: bool) -> Vec<(&'static str, String)> {
    let d4 = head_dim.div_ceil(4);
    let per = d4 / 8;
    let each = |template: &str| -> String {
        (0..d4)
            .map(|c| template.replace('#', &c.to_string()))
            .collect()
    };
    // Row vec4 c of a side: shared (broadcast from the lane that loaded it) or own load.
    let src = |name: &str, load: &str, base: &str, c: usize| match share {
        true => format!("subgroupBroadcast({name}l{}, {}u)", c % per, c / per),
        false => format!("{load}({base}, {c}u)"),
    };
    // Lane L's share of the row: vec4s L·PER .. L·PER + PER − 1.
    let lane_loads = |names: &[(&str, &str)], base: &str| -> String {
        let mut text = String::new();
        for t in 0..per * share as usize {
            for (name, load) in names {
                text +=
                    &format!("let {name}l{t} = {load}({base}, lane * {per}u + {t}u);\n        ");
            }
        }
        text
    };
    let dq_score = (0..d4)
        .map(|c| {
            format!(
                "let k{c} = {}; s4 = fma(qs[{c}], k{c}, s4); dp4 = fma(dos[{c}], {}, dp4);\n        ",
                src("k", "load_k4", "kv_base", c),
                src("v", "load_v4", "kv_base", c)
            )
        })
        .collect::<String>();
    let dkv_score = (0..d4)
        .map(|c| {
            format!(
                "let q{c} = {}; let o{c} = {}; s4 = fma(ks[{c}], q{c}, s4); dp4 = fma(vs[{c}], o{c}, dp4);\n            ",
                src("q", "load_q4", "qb", c),
                src("o", "load_do4", "qb", c)
            )
        })
        .collect::<String>();
    vec![
        (
            "LANE",
            match share {
                true => ", @builtin(subgroup_invocation_id) lane: u32".to_string(),
                false => String::new(),
            },
        ),
        (
            "DQ_INIT",
            each("qs[#] = load_q4(base, #u) * p.scale; dos[#] = load_do4(base, #u); acc[#] = vec4<f32>(0.0);\n    "),
        ),
        (
            "DQ_SCORE",
            lane_loads(&[("k", "load_k4"), ("v", "load_v4")], "kv_base") + &dq_score,
        ),
        ("DQ_ACC", each("acc[#] = fma(vec4<f32>(ds), k#, acc[#]);\n        ")),
        ("DQ_STORE", each("store_dq4(base, #u, acc[#] * p.scale);\n        ")),
        (
            "DKV_INIT",
            each("ks[#] = load_k4(base, #u) * p.scale; vs[#] = load_v4(base, #u); dks[#] = vec4<f32>(0.0); dvs[#] = vec4<f32>(0.0);\n    "),
        ),
        (
            "DKV_SCORE",
            lane_loads(&[("q", "load_q4"), ("o", "load_do4")], "qb") + &dkv_score,
        ),
        (
            "DKV_ACC",
            each("dvs[#] = fma(vec4<f32>(pj), o#, dvs[#]); dks[#] = fma(vec4<f32>(ds), q#, dks[#]);\n            "),
        ),
        (
            "DKV_STORE",
            each("store_dk4(base, #u, dks[#] * p.scale); store_dv4(base, #u, dvs[#]);\n        "),
        ),
    ]
}

/// The shader's `{{LOAD_FNS}}`: `load_{q,k,v,do}4(base, c)` reading dims 4c..4c+3 of a row
/// (vec4 views of bindings 3, 4, 5 and 1 when head_dim is a multiple of 4, else guarded
/// scalar loads) and `store_{dq,dk,dv}4(base, c, x)` writing the dims below head_dim. With
/// `texels` (head_dim a multiple of 4) the loads read `{q,k,v,do}_tex`, texel copies bound
/// at the same numbers; the workgroup passes, which index the buffers directly, are unchanged.
fn io_fns(head_dim: usize, texels: bool) -> String {
    let mut text = String::new();
    for (name, array, binding) in [
        ("q", "q", 3),
        ("k", "k", 4),
        ("v", "v", 5),
        ("do", "d_out", 1),
    ] {
        let body = if texels && head_dim.is_multiple_of(4) {
            let texel = format!("{name}_texel");
            text += &wgsl_load(binding, &format!("{name}_tex"), &texel);
            format!("return {texel}((base >> 2u) + c);")
        } else if head_dim.is_multiple_of(4) {
            text += &format!(
                "@group(0) @binding({binding}) var<storage, read> {array}4: array<vec4<f32>>;\n"
            );
            format!("return {array}4[(base >> 2u) + c];")
        } else {
            format!(
                "var r = vec4<f32>(0.0);\n    for (var t = 0u; t < 4u; t = t + 1u) {{\n        \
                 let d = c * 4u + t;\n        if (d < D) {{ r[t] = {array}[base + d]; }}\n    }}\n    return r;"
            )
        };
        text += &format!("fn load_{name}4(base: u32, c: u32) -> vec4<f32> {{\n    {body}\n}}\n");
    }
    for name in ["dq", "dk", "dv"] {
        text += &format!(
            "fn store_{name}4(base: u32, c: u32, x: vec4<f32>) {{\n    \
             for (var t = 0u; t < 4u; t = t + 1u) {{\n        \
             if (c * 4u + t < D) {{ {name}[base + c * 4u + t] = x[t]; }}\n    }}\n}}\n"
        );
    }
    text
}
