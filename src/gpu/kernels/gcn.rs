//! Launcher for shaders/gcn.wgsl: the topology-map encoder's graph layers.
//!
//! - [`gcn_layer`]: act(D^-1/2 Â D^-1/2 · H · W + bias) (the paper's layer 2, Kipf & Welling);
//! - [`propagate`]: act(D^-1/2 Â D^-1/2 · H + bias) alone;
//! - [`first_layer`]: y_i = act(W1 x_i + bias + Σ_j A_ij W2 x_j) (the paper's layer 1).
//!
//! Â = A + I when `add_self_loops` is set (exactly 1 added to each diagonal entry, whatever A
//! holds there), else Â = A. D = diag(Σ_j Â_ij), the row sums, used on both sides (for the
//! symmetric adjacency of an undirected map this is the usual D); a node of degree <= 0 gets
//! D^-1/2 = 0, so an isolated node without self-loops propagates zeros. Row i of A lists node
//! i's neighbours: A_ij weights j's message to i. W is f32 or f16, [f_in, f_out] or with
//! `transpose_w` [f_out, f_in] (a Linear weight), through the matmul launcher.
//! Shapes: dense A [n, n] with H [n, f], or a batch of graphs A [g, n, n] with H [g, n, f];
//! CSR: one graph (a batch is one block-diagonal CSR) with H [n, f].
use super::matmul::{matmul, MatmulOptions};
use super::{u32_of, Activation, ACTIVATIONS_WGSL};
use crate::gpu::error::{guard, GpuResult};
use crate::gpu::{grid_1d, DType, Defines, EntryPoint, KernelSpec, Recorder, Slot, Tensor};

const SOURCE: &str = include_str!("../../../shaders/gcn.wgsl");
const KERNEL: &str = "gcn";

/// The adjacency (dense entries, or the CSR arrays), t, D^-1/2, base, bias, out; an entry
/// leaves the slots it does not need unused.
const DENSE: &[Slot] = &[
    Slot::read("adj"),
    Slot::read("col_idx"),
    Slot::read("values"),
    Slot::read("t"),
    Slot::read("dinv"),
    Slot::read("base"),
    Slot::read("bias"),
    Slot::read_write("out"),
];
const CSR: &[Slot] = &[
    Slot::read("row_ptr"),
    Slot::read("col_idx"),
    Slot::read("values"),
    Slot::read("t"),
    Slot::read("dinv"),
    Slot::read("base"),
    Slot::read("bias"),
    Slot::read_write("out"),
];
const GCN_DEGREE_DENSE: EntryPoint = EntryPoint::new("gcn_degree_dense", DENSE);
const GCN_DEGREE_CSR: EntryPoint = EntryPoint::new("gcn_degree_csr", CSR);
const GCN_AGGREGATE_DENSE: EntryPoint = EntryPoint::new("gcn_aggregate_dense", DENSE);
const GCN_AGGREGATE_CSR: EntryPoint = EntryPoint::new("gcn_aggregate_csr", CSR);
/// Every entry point this launcher dispatches, for the WGSL variants test.
#[cfg(test)]
pub(super) const ENTRY_POINTS: &[EntryPoint] = &[
    GCN_DEGREE_DENSE,
    GCN_DEGREE_CSR,
    GCN_AGGREGATE_DENSE,
    GCN_AGGREGATE_CSR,
];

/// A graph's adjacency on the device.
#[derive(Clone, Copy, Debug)]
pub enum Adjacency<'a> {
    /// f32 [n, n], or [g, n, n] for a batch of g graphs of n nodes.
    Dense(&'a Tensor),
    /// Compressed sparse rows: `row_ptr` u32 [n + 1], `col_idx` u32 [nnz], `values` f32 [nnz]
    /// (None: every stored edge weighs 1). Columns >= n are skipped by the kernels.
    Csr {
        row_ptr: &'a Tensor,
        col_idx: &'a Tensor,
        values: Option<&'a Tensor>,
    },
}

#[derive(Clone, Copy, Debug, Default)]
pub struct GcnOptions {
    /// Â = A + I (Kipf & Welling). `first_layer` adds x_i's own W2 message when set.
    pub add_self_loops: bool,
    pub activation: Activation,
    /// W stored [f_out, f_in].
    pub transpose_w: bool,
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct GcnParams {
    n: u32,
    f: u32,
    graphs: u32,
    normalize: u32,
    self_loops: u32,
    has_values: u32,
    has_base: u32,
    has_bias: u32,
    act: u32,
    _pad: [u32; 3],
}

/// (graphs, n) of an adjacency, after checking its tensors.
#[track_caller]
pub(crate) fn graph_dims(adj: &Adjacency) -> GpuResult<(usize, usize)> {
    match *adj {
        Adjacency::Dense(a) => {
            guard(a.dtype() == DType::F32, KERNEL, || {
                format!("dense adjacency must be f32, got {a:?}")
            })?;
            guard(
                (a.rank() == 2 || a.rank() == 3) && a.dim(-1) == a.dim(-2),
                KERNEL,
                || format!("dense adjacency must be [n, n] or [g, n, n], got {a:?}"),
            )?;
            let g = if a.rank() == 3 { a.dim(0) } else { 1 };
            Ok((g, a.dim(-1)))
        }
        Adjacency::Csr {
            row_ptr,
            col_idx,
            values,
        } => {
            guard(
                row_ptr.dtype() == DType::U32 && row_ptr.rank() == 1 && row_ptr.numel() >= 1,
                KERNEL,
                || format!("CSR row_ptr must be u32 [n + 1], got {row_ptr:?}"),
            )?;
            guard(
                col_idx.dtype() == DType::U32 && col_idx.rank() == 1,
                KERNEL,
                || format!("CSR col_idx must be u32 [nnz], got {col_idx:?}"),
            )?;
            if let Some(v) = values {
                guard(
                    v.dtype() == DType::F32 && v.shape() == col_idx.shape(),
                    KERNEL,
                    || format!("CSR values must be f32 [nnz] like col_idx {col_idx:?}, got {v:?}"),
                )?;
            }
            Ok((1, row_ptr.numel() - 1))
        }
    }
}

/// Checks that node features `h` fit the graph: [n, f] or [g, n, f]; returns f.
#[track_caller]
pub(crate) fn check_features(what: &str, h: &Tensor, graphs: usize, n: usize) -> GpuResult<usize> {
    let ok = h.dtype() == DType::F32
        && match h.rank() {
            2 => graphs == 1 && h.dim(0) == n,
            3 => h.dim(0) == graphs && h.dim(1) == n,
            _ => false,
        };
    guard(ok, KERNEL, || {
        if graphs == 1 {
            format!("{what} must be f32 [n = {n}, f] for a graph of {n} nodes, got {h:?}")
        } else {
            format!("{what} must be f32 [g = {graphs}, n = {n}, f] for the adjacency's batch, got {h:?}")
        }
    })?;
    Ok(h.dim(-1))
}

/// D^-1/2 per node, f32 [g * n] (degrees from Â's row sums; 0 where the degree is <= 0).
#[track_caller]
pub fn inv_sqrt_degree(
    rec: &mut Recorder,
    adj: &Adjacency,
    add_self_loops: bool,
) -> GpuResult<Tensor> {
    let (graphs, n) = graph_dims(adj)?;
    let out = Tensor::empty(rec.gpu(), &[graphs * n], DType::F32)?;
    let (entry, has_values) = match adj {
        Adjacency::Dense(_) => (GCN_DEGREE_DENSE, false),
        Adjacency::Csr { values, .. } => (GCN_DEGREE_CSR, values.is_some()),
    };
    let params = params(
        n,
        0,
        graphs,
        false,
        add_self_loops,
        has_values,
        false,
        false,
        Activation::None,
    )?;
    launch(
        rec,
        entry,
        &params,
        adj,
        None,
        None,
        None,
        None,
        &out,
        graphs * n,
    )?;
    Ok(out)
}

#[allow(clippy::too_many_arguments)]
fn params(
    n: usize,
    f: usize,
    graphs: usize,
    normalize: bool,
    self_loops: bool,
    has_values: bool,
    has_base: bool,
    has_bias: bool,
    act: Activation,
) -> GpuResult<GcnParams> {
    u32_of(graphs * n * n.max(f), KERNEL, "graphs * n * max(n, f)")?;
    Ok(GcnParams {
        n: n as u32,
        f: f as u32,
        graphs: graphs as u32,
        normalize: normalize as u32,
        self_loops: self_loops as u32,
        has_values: has_values as u32,
        has_base: has_base as u32,
        has_bias: has_bias as u32,
        act: act.code(),
        _pad: [0; 3],
    })
}

#[allow(clippy::too_many_arguments)]
fn launch(
    rec: &mut Recorder,
    entry: EntryPoint,
    params: &GcnParams,
    adj: &Adjacency,
    t: Option<&Tensor>,
    dinv: Option<&Tensor>,
    base: Option<&Tensor>,
    bias: Option<&Tensor>,
    out: &Tensor,
    invocations: usize,
) -> GpuResult<()> {
    let (first, col_idx, values) = match *adj {
        Adjacency::Dense(a) => (a, a, a),
        Adjacency::Csr {
            row_ptr,
            col_idx,
            values,
        } => (row_ptr, col_idx, values.unwrap_or(col_idx)),
    };
    // Unused bindings get a stand-in (every one but `out` is read-only).
    let stand_in = first;
    let tensors = [
        first,
        col_idx,
        values,
        t.unwrap_or(stand_in),
        dinv.unwrap_or(stand_in),
        base.unwrap_or(stand_in),
        bias.unwrap_or(stand_in),
        out,
    ];
    let defines = vec![("ACTIVATIONS", ACTIVATIONS_WGSL.to_string())];
    let spec = KernelSpec {
        family: KERNEL,
        source: SOURCE,
        entry: entry.name,
        defines: Defines::Given(&defines),
        bindings: entry.bindings,
    };
    let groups = grid_1d(rec.gpu(), invocations.div_ceil(64) as u32);
    rec.dispatch(&spec, params, &tensors, groups)
}

/// out_i = act(base_i + bias + Σ_j c_ij t_j), c = D^-1/2 Â D^-1/2 (normalize) or Â.
#[allow(clippy::too_many_arguments)]
#[track_caller]
fn aggregate(
    rec: &mut Recorder,
    adj: &Adjacency,
    t: &Tensor,
    normalize: bool,
    self_loops: bool,
    base: Option<&Tensor>,
    bias: Option<&Tensor>,
    act: Activation,
) -> GpuResult<Tensor> {
    let (graphs, n) = graph_dims(adj)?;
    let f = check_features("features", t, graphs, n)?;
    if let Some(b) = base {
        guard(
            b.dtype() == DType::F32 && b.shape() == t.shape(),
            KERNEL,
            || {
                format!(
                    "base must be f32 {:?} like the features, got {b:?}",
                    t.shape()
                )
            },
        )?;
    }
    if let Some(b) = bias {
        guard(b.dtype() == DType::F32 && b.numel() == f, KERNEL, || {
            format!("bias must be f32 with f = {f} elements, got {b:?}")
        })?;
    }
    let dinv = if normalize {
        Some(inv_sqrt_degree(rec, adj, self_loops)?)
    } else {
        None
    };
    let out = Tensor::empty(rec.gpu(), t.shape(), DType::F32)?;
    if f == 0 || n == 0 {
        return Ok(out);
    }
    let (entry, has_values) = match adj {
        Adjacency::Dense(_) => (GCN_AGGREGATE_DENSE, false),
        Adjacency::Csr { values, .. } => (GCN_AGGREGATE_CSR, values.is_some()),
    };
    let params = params(
        n,
        f,
        graphs,
        normalize,
        self_loops,
        has_values,
        base.is_some(),
        bias.is_some(),
        act,
    )?;
    let invocations = graphs * n * f.div_ceil(4);
    launch(
        rec,
        entry,
        &params,
        adj,
        Some(t),
        dinv.as_ref(),
        base,
        bias,
        &out,
        invocations,
    )?;
    Ok(out)
}

/// act(D^-1/2 Â D^-1/2 · H + bias); H [n, f] or [g, n, f]; bias f32 [f].
#[track_caller]
pub fn propagate(
    rec: &mut Recorder,
    adj: &Adjacency,
    h: &Tensor,
    bias: Option<&Tensor>,
    opts: GcnOptions,
) -> GpuResult<Tensor> {
    aggregate(
        rec,
        adj,
        h,
        true,
        opts.add_self_loops,
        None,
        bias,
        opts.activation,
    )
}

/// act(D^-1/2 Â D^-1/2 · H · W + bias). Multiplies by W first when that narrows the
/// features (f_out < f_in), so the propagation moves the fewer columns.
#[track_caller]
pub fn gcn_layer(
    rec: &mut Recorder,
    adj: &Adjacency,
    h: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    opts: GcnOptions,
) -> GpuResult<Tensor> {
    let (graphs, n) = graph_dims(adj)?;
    let f_in = check_features("H", h, graphs, n)?;
    check_weight("W", w, f_in, opts.transpose_w)?;
    let f_out = if opts.transpose_w { w.dim(0) } else { w.dim(1) };
    let mm = MatmulOptions {
        transpose_b: opts.transpose_w,
        activation: Activation::None,
    };
    if f_out < f_in {
        let hw = matmul(rec, h, w, None, mm)?;
        propagate(rec, adj, &hw, bias, opts)
    } else {
        let ah = propagate(
            rec,
            adj,
            h,
            None,
            GcnOptions {
                activation: Activation::None,
                ..opts
            },
        )?;
        let mm = MatmulOptions {
            activation: opts.activation,
            ..mm
        };
        matmul(rec, &ah, w, bias, mm)
    }
}

#[track_caller]
pub(crate) fn check_weight(what: &str, w: &Tensor, f_in: usize, transpose: bool) -> GpuResult<()> {
    let k = if transpose { w.dim(-1) } else { w.dim(0) };
    guard(w.rank() == 2 && k == f_in, KERNEL, || {
        format!("{what} {w:?} (transpose_w = {transpose}) must have f_in = {f_in} inputs to match the features, not {k}")
    })
}

/// The paper's first layer: y_i = act(W1 x_i + bias + Σ_j A_ij W2 x_j) over row i's neighbours
/// (A unnormalized; with `add_self_loops` x_i's own W2 message is added too). X [n, f_in] or
/// [g, n, f_in]; W1, W2 [f_in, f_out] (or [f_out, f_in] with `transpose_w`); bias [f_out].
#[track_caller]
pub fn first_layer(
    rec: &mut Recorder,
    adj: &Adjacency,
    x: &Tensor,
    w1: &Tensor,
    w2: &Tensor,
    bias: Option<&Tensor>,
    opts: GcnOptions,
) -> GpuResult<Tensor> {
    let (graphs, n) = graph_dims(adj)?;
    let f_in = check_features("X", x, graphs, n)?;
    check_weight("W1", w1, f_in, opts.transpose_w)?;
    check_weight("W2", w2, f_in, opts.transpose_w)?;
    guard(w1.shape() == w2.shape(), KERNEL, || {
        format!("W1 {w1:?} and W2 {w2:?} must have the same shape")
    })?;
    let mm = MatmulOptions {
        transpose_b: opts.transpose_w,
        activation: Activation::None,
    };
    let own = matmul(rec, x, w1, bias, mm)?;
    let messages = matmul(rec, x, w2, None, mm)?;
    aggregate(
        rec,
        adj,
        &messages,
        false,
        opts.add_self_loops,
        Some(&own),
        None,
        opts.activation,
    )
}
