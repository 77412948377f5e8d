//! Launcher for shaders/attention.wgsl: scaled dot-product attention with an online softmax
//! (causal or key-length masks, grouped-query heads, cross-attention, batches of sequences of
//! different lengths), and the [`KvCache`] that decode steps append to.
//!
//! Layouts (row-major, f32):
//! - q and the output: `[batch, q_len, n_heads, head_dim]`;
//! - k and v: `[batch, kv_cap, n_kv_heads, head_dim]`, storage buffers or texel tensors
//!   ([`KvRef`], gpu::kernels::kv_store; a [`KvCache`] holds buffers with `kv_cap = max_len`); `n_heads` is a multiple of `n_kv_heads` and query head `h` reads KV
//!   head `h / (n_heads / n_kv_heads)`;
//! - `seq` (optional): u32 `[batch, 2]` holding `(kv_len, q_offset)` per sequence: query row
//!   `i` sits at position `q_offset + i`, sees keys `j < kv_len` and, when causal, only
//!   `j <= q_offset + i`. Without `seq` every sequence has `kv_len = kv_cap`, `q_offset = 0`.
//! - packed ([`attention_packed`]): q and the output are `[rows, n_heads, head_dim]`, the new
//!   rows of every sequence back to back (no padding to the longest), with `row_seq` u32
//!   `[rows, 2]` = (sequence, index among its new rows); `seq` is required.
//! - log-sum-exp (optional, for a later backward pass): f32 `[batch, q_len, n_heads]`,
//!   `ln Σ_j exp(scale · q·k_j)` over the visible keys. A row that sees no key gets output 0
//!   and log-sum-exp -inf.
use super::attention_wgsl::{scores_slots, AttentionShader};
pub use super::kv_store::{seq_info, KvCache, KvRef, KvStore};
use super::u32_of;
use crate::gpu::error::{guard, GpuResult};
use crate::gpu::{
    grid_1d, Binding, Bindings, DType, Defines, KernelSpec, Recorder, Slot, Tensor, TexelTensor,
    Variant,
};

const SOURCE: &str = include_str!("../../../shaders/attention.wgsl");
const KERNEL: &str = "attention";

#[derive(Clone, Copy, Debug, Default)]
pub struct AttentionOptions {
    /// Query row i sees only keys at positions <= q_offset + i.
    pub causal: bool,
    /// Score scale; `None` is 1/sqrt(head_dim).
    pub scale: Option<f32>,
    /// An upper bound on any query row's visible keys (the longest `kv_len`), when the caller
    /// knows one: it sizes the score buffer and grid of the few-rows path on CPU adapters,
    /// which otherwise cover the whole cache (`kv_cap`). A bound below a row's real count is
    /// refused with an error.
    pub max_keys: Option<usize>,
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct AttentionParams {
    batch: u32,
    q_len: u32,
    n_heads: u32,
    n_kv_heads: u32,
    kv_cap: u32,
    causal: u32,
    has_seq: u32,
    write_lse: u32,
    scale: f32,
    group: u32,
    packed: u32,
    /// Row stride of the few-rows path's score buffer (keys it can hold per row and head).
    score_stride: u32,
}

/// Query rows (all sequences) up to which CPU adapters take the two-pass scores path
/// (attention_scores + attention_weigh) instead of giving each (row, head) one invocation:
/// decode and short steps. A one-token decode step of SmolLM2 at 512 keys took 1.96 ms per
/// layer the old way, 9 lanes on one core.
const FEW_ROWS_MAX: usize = 64;
/// As in shaders/attention_scores.wgsl: keys per invocation of attention_scores (the score
/// stride is a multiple of it) and the workgroup sizes of both passes.
const SCORE_KEYS: usize = 8;
const SCORE_WG: usize = 8;
const WEIGH_WG: usize = 8;

/// softmax(scale · q kᵀ + mask) v, per sequence and head. See the module docs for layouts.
#[track_caller]
pub fn attention<'a>(
    rec: &mut Recorder,
    q: &Tensor,
    k: impl Into<KvRef<'a>>,
    v: impl Into<KvRef<'a>>,
    seq: Option<&Tensor>,
    opts: AttentionOptions,
) -> GpuResult<Tensor> {
    Ok(record(rec, q, k.into(), v.into(), seq, None, opts, false)?.0)
}

/// [`attention`] over packed query rows: q `[rows, n_heads, head_dim]` holds the new rows of
/// all sequences back to back and `row_seq` u32 `[rows, 2]` names each row's (sequence, index
/// among its new rows); row `i` of sequence `b` sits at position `q_offset[b] + i`.
#[track_caller]
pub fn attention_packed<'a>(
    rec: &mut Recorder,
    q: &Tensor,
    k: impl Into<KvRef<'a>>,
    v: impl Into<KvRef<'a>>,
    seq: &Tensor,
    row_seq: &Tensor,
    opts: AttentionOptions,
) -> GpuResult<Tensor> {
    guard(q.rank() == 3, KERNEL, || {
        format!("packed q must be f32 [rows, heads, head_dim], got {q:?}")
    })?;
    guard(
        row_seq.dtype() == DType::U32 && row_seq.shape() == [q.dim(0), 2],
        KERNEL,
        || {
            format!(
                "row_seq must be u32 [rows = {}, 2], got {row_seq:?}",
                q.dim(0)
            )
        },
    )?;
    let q4 = q.reshape(&[1, q.dim(0), q.dim(1), q.dim(2)])?;
    let (k, v) = (k.into(), v.into());
    let out = record(rec, &q4, k, v, Some(seq), Some(row_seq), opts, false)?.0;
    out.reshape(q.shape())
}

/// [`attention`] that also returns the per-row log-sum-exp `[batch, q_len, n_heads]`.
#[track_caller]
pub fn attention_with_lse<'a>(
    rec: &mut Recorder,
    q: &Tensor,
    k: impl Into<KvRef<'a>>,
    v: impl Into<KvRef<'a>>,
    seq: Option<&Tensor>,
    opts: AttentionOptions,
) -> GpuResult<(Tensor, Tensor)> {
    let (out, lse) = record(rec, q, k.into(), v.into(), seq, None, opts, true)?;
    Ok((out, lse.expect("lse requested")))
}

/// `row_seq`: packed mode (q is `[1, rows, ..]`, each row's sequence read from the table).
#[track_caller]
#[allow(clippy::too_many_arguments)]
fn record(
    rec: &mut Recorder,
    q: &Tensor,
    k: KvRef,
    v: KvRef,
    seq: Option<&Tensor>,
    row_seq: Option<&Tensor>,
    opts: AttentionOptions,
    want_lse: bool,
) -> GpuResult<(Tensor, Option<Tensor>)> {
    guard(q.dtype() == DType::F32 && q.rank() == 4, KERNEL, || {
        format!("q must be f32 [batch, len, heads, head_dim], got {q:?}")
    })?;
    for (name, t) in [("k", k), ("v", v)] {
        guard(t.is_f32() && t.shape().len() == 4, KERNEL, || {
            format!("{name} must be f32 [batch, len, heads, head_dim], got {t:?}")
        })?;
    }
    let (batch, q_len, n_heads, head_dim) = (q.dim(0), q.dim(1), q.dim(2), q.dim(3));
    let ks = k.shape();
    let (kv_cap, n_kv_heads) = (ks[1], ks[2]);
    guard(
        ks == v.shape() && k.is_texture() == v.is_texture(),
        KERNEL,
        || format!("k {k:?} and v {v:?} must have the same shape and kind"),
    )?;
    guard(
        !k.is_texture() || head_dim.is_multiple_of(4),
        KERNEL,
        || format!("k and v in textures need head_dim a multiple of 4, got {head_dim}"),
    )?;
    // Packed rows belong to the sequences of k (q's batch is 1).
    let kv_batch = if row_seq.is_some() { ks[0] } else { batch };
    guard(ks[0] == kv_batch, KERNEL, || {
        format!("q {q:?} has batch {batch} but k {k:?} has batch {}", ks[0])
    })?;
    guard(ks[3] == head_dim && head_dim > 0, KERNEL, || {
        format!(
            "head_dim differs: q {q:?} has {head_dim}, k {k:?} has {}",
            ks[3]
        )
    })?;
    guard(n_kv_heads > 0 && n_heads % n_kv_heads == 0, KERNEL, || {
        format!("n_heads = {n_heads} (q {q:?}) must be a multiple of n_kv_heads = {n_kv_heads} (k {k:?})")
    })?;
    if let Some(s) = seq {
        guard(
            s.dtype() == DType::U32 && s.shape() == [kv_batch, 2],
            KERNEL,
            || format!("seq must be u32 [batch = {kv_batch}, 2] (kv_len, q_offset), got {s:?}"),
        )?;
    }
    let gpu = rec.gpu();
    // CPU adapters read keys and values faster from texel tensors (gpu::texel_tensor): ones
    // handed over in buffers (the training blocks, the map encoder) are copied into texel
    // tensors first, a copy far cheaper than the per-lane loads of every row it saves.
    let kv_texels = match (k, v) {
        (KvRef::Buffer(kb), KvRef::Buffer(vb))
            if gpu.registry.texture_weights() && head_dim.is_multiple_of(4) =>
        {
            rec.texel_copy(kb).zip(rec.texel_copy(vb))
        }
        _ => None,
    };
    let (k, v) = match &kv_texels {
        Some((kt, vt)) => (KvRef::Texture(kt), KvRef::Texture(vt)),
        None => (k, v),
    };
    let lse = if want_lse {
        Tensor::empty(gpu, &[batch, q_len, n_heads], DType::F32)?
    } else {
        // The binding must exist; one word nobody writes.
        Tensor::empty(gpu, &[1], DType::F32)?
    };
    let rows = u32_of(batch * q_len * n_heads, KERNEL, "batch*q_len*n_heads")?;
    u32_of(
        kv_batch * kv_cap * n_kv_heads * head_dim,
        KERNEL,
        "k elements",
    )?;
    u32_of(batch * q_len * n_heads * head_dim, KERNEL, "q elements")?;
    let mut params = AttentionParams {
        batch: batch as u32,
        q_len: q_len as u32,
        n_heads: n_heads as u32,
        n_kv_heads: n_kv_heads as u32,
        kv_cap: kv_cap as u32,
        causal: opts.causal as u32,
        has_seq: seq.is_some() as u32,
        write_lse: want_lse as u32,
        scale: opts.scale.unwrap_or(1.0 / (head_dim as f32).sqrt()),
        group: (n_heads / n_kv_heads) as u32,
        packed: row_seq.is_some() as u32,
        score_stride: 0,
    };
    let variant = gpu.registry.variant(KERNEL);
    // Lanes share k/v loads when 8 lanes can split a head's vec4s evenly and sequences have
    // 8 query rows or more on average (prefill); with fewer (decode) lanes rarely share a
    // sequence and the plain register loop is faster.
    let subgroup = variant == Variant::Register
        && gpu.registry.subgroup_loads()
        && head_dim.is_multiple_of(32)
        && batch * q_len >= 8 * kv_batch;
    // The few-rows path's scores: [rows · n_heads, score_stride] f32. Past the adapter's
    // binding limit (a very long cache) the register loop, which stores none, takes over.
    let score_stride = opts
        .max_keys
        .unwrap_or(kv_cap)
        .clamp(1, kv_cap.max(1))
        .next_multiple_of(SCORE_KEYS);
    let score_bytes = rows as u64 * score_stride as u64 * 4;
    let few_rows = variant == Variant::Register
        && !subgroup
        && batch * q_len <= FEW_ROWS_MAX
        && score_bytes <= gpu.limits.max_storage_buffer_binding_size;
    params.score_stride = score_stride as u32;
    // The few-rows weighting pass writes whole vec4s of a head: it can fill a texel copy of
    // the output for the O projection to read.
    let out_texels = few_rows && gpu.registry.texel_activations() && head_dim.is_multiple_of(4);
    let out = match out_texels {
        true => Tensor::empty_activation(gpu, q.shape())?,
        false => Tensor::empty(gpu, q.shape(), DType::F32)?,
    };
    let out_texels = out.texels().is_some();
    // q written with a texel copy (the fused QKV projection's) is read from it.
    let q_texels = q
        .texels()
        .filter(|t| few_rows && head_dim.is_multiple_of(4) && t.numel() == q.numel());
    // The scores too, so the weighting pass reads them with texel loads.
    let score_texels = few_rows
        && gpu.registry.texel_activations()
        && TexelTensor::fits(gpu, &[rows as usize, score_stride]);
    let shader = AttentionShader {
        head_dim,
        group: n_heads / n_kv_heads,
        subgroup,
        few_rows,
        kv_textures: k.is_texture(),
        q_texels: q_texels.is_some(),
        out_texels,
        score_texels,
    };
    let build = || shader.defines();
    let key = format!("{shader:?}");
    // Without seq or row_seq, q stands in for the unused (read-only) bindings.
    let seq_t = seq.unwrap_or(q);
    let row_seq_t = row_seq.unwrap_or(q);
    let ((k_bind, k_access), (v_bind, v_access)) = (k.read_binding(), v.read_binding());
    let t = Binding::Tensor;
    let mut tensors = vec![
        match q_texels {
            Some(texels) => Binding::Texture(texels.view()),
            None => t(q),
        },
        k_bind,
        v_bind,
        t(seq_t),
        t(&out),
        t(&lse),
        t(row_seq_t),
    ];
    debug_assert!(shader.bindings(None)[1..3]
        .iter()
        .map(|slot| slot.access)
        .eq([k_access, v_access]));
    let (scores_buffer, scores_texels): (Tensor, Option<TexelTensor>);
    // Each pass with its own bindings: the scores pass writes binding 8, the weighting pass
    // reads it (read-only and write-only texture views cannot share one dispatch).
    let passes = if few_rows {
        let score_shape = [rows as usize, score_stride];
        scores_texels = match score_texels {
            true => TexelTensor::zeros(gpu, &score_shape),
            false => None,
        };
        scores_buffer = match scores_texels {
            // The binding-8 slot of the buffer layout is unused then; any tensor fills it.
            Some(_) => Tensor::empty(gpu, &[1], DType::F32)?,
            None => Tensor::empty(gpu, &score_shape, DType::F32)?,
        };
        let (write, read) = scores_slots(scores_texels.is_some());
        tensors.push(match &scores_texels {
            Some(t) => Binding::Texture(t.view()),
            None => Binding::Tensor(&scores_buffer),
        });
        if let Some(t) = out.texels() {
            tensors.push(Binding::Texture(t.view()));
        }
        let with_scores = |slot: Slot| shader.bindings(Some(slot));
        // y: (query row, KV head) pairs, at most FEW_ROWS_MAX · n_kv_heads.
        let pairs = u32_of(batch * q_len * n_kv_heads, KERNEL, "rows · KV heads")?;
        vec![
            (
                "attention_scores",
                [
                    (score_stride / SCORE_KEYS).div_ceil(SCORE_WG) as u32,
                    pairs,
                    1,
                ],
                with_scores(write),
            ),
            (
                "attention_weigh",
                [head_dim.div_ceil(4).div_ceil(WEIGH_WG) as u32, pairs, 1],
                with_scores(read),
            ),
        ]
    } else {
        let groups = match variant {
            Variant::Register => rows.div_ceil(64),
            Variant::Workgroup => rows,
        };
        let entry = match variant {
            Variant::Register if subgroup => "attention_subgroup",
            Variant::Register => "attention_register",
            Variant::Workgroup => "attention_workgroup",
        };
        vec![(entry, grid_1d(gpu, groups), shader.bindings(None))]
    };
    for (entry, groups, bindings) in passes {
        let spec = KernelSpec {
            family: KERNEL,
            source: SOURCE,
            entry,
            defines: Defines::Generated {
                key: key.clone(),
                build: &build,
            },
            bindings: Bindings(&bindings),
        };
        rec.dispatch_bindings(&spec, &params, &tensors, groups)?;
    }
    Ok((out, want_lse.then_some(lse)))
}
