//! Backward of the launchers in [`super::gcn`], with shaders/gcn_backward.wgsl:
//!
//! - [`propagate_backward`], [`gcn_layer_backward`], [`first_layer_backward`]: input, weight
//!   and bias gradients of [`propagate`](super::gcn::propagate),
//!   [`gcn_layer`](super::gcn::gcn_layer) and [`first_layer`](super::gcn::first_layer), called
//!   with the forward's own arguments plus its output and dY;
//! - [`InEdges`]: a CSR adjacency's transpose, built once on the host, which the CSR backward
//!   gathers over (C = D^-1/2 Â D^-1/2 with row degrees is not symmetric for a directed graph,
//!   so dH = Cᵀ dZ needs each node's in-edges).
//!
//! The activation's derivative is read from the saved output, so only `None`, `Relu` and
//! `Relu6` are supported (SiLU and GELU would need the pre-activation); others give an error.
//! Gradients are f32 in the parameter's own layout (`transpose_w` included, f16 W too).
//! Reductions over nodes run in a fixed order (no float atomics): the same inputs give the
//! same bits every run.
use super::elementwise::add;
use super::gcn::{check_features, check_weight, graph_dims, inv_sqrt_degree};
use super::gcn::{Adjacency, GcnOptions};
pub use super::gcn_in_edges::InEdges;
use super::matmul::{matmul, MatmulOptions};
use super::{u32_of, Activation};
use crate::gpu::error::{guard, shape_error, GpuResult};
use crate::gpu::{grid_1d, DType, Defines, EntryPoint, KernelSpec, Recorder, Slot, Tensor};

const SOURCE: &str = include_str!("../../../shaders/gcn_backward.wgsl");
const KERNEL: &str = "gcn_backward";

/// The adjacency (dense entries, or the CSR of Aᵀ), in_src, in_edge, values, t, D^-1/2, x,
/// out; an entry leaves the slots it does not need unused.
const DENSE: &[Slot] = &[
    Slot::read("adj"),
    Slot::read("in_src"),
    Slot::read("in_edge"),
    Slot::read("values"),
    Slot::read("t"),
    Slot::read("dinv"),
    Slot::read("x"),
    Slot::read_write("out"),
];
const CSR: &[Slot] = &[
    Slot::read("in_ptr"),
    Slot::read("in_src"),
    Slot::read("in_edge"),
    Slot::read("values"),
    Slot::read("t"),
    Slot::read("dinv"),
    Slot::read("x"),
    Slot::read_write("out"),
];
const GCN_ACT_BACKWARD: EntryPoint = EntryPoint::new("gcn_act_backward", DENSE);
const GCN_AGGREGATE_T_DENSE: EntryPoint = EntryPoint::new("gcn_aggregate_t_dense", DENSE);
const GCN_AGGREGATE_T_CSR: EntryPoint = EntryPoint::new("gcn_aggregate_t_csr", CSR);
const GCN_WEIGHT_GRAD: EntryPoint = EntryPoint::new("gcn_weight_grad", DENSE);
/// Every entry point this launcher dispatches, for the WGSL variants test.
#[cfg(test)]
pub(super) const ENTRY_POINTS: &[EntryPoint] = &[
    GCN_ACT_BACKWARD,
    GCN_AGGREGATE_T_DENSE,
    GCN_AGGREGATE_T_CSR,
    GCN_WEIGHT_GRAD,
];

/// Gradients of [`propagate`](super::gcn::propagate).
pub struct PropagateGrads {
    /// dL/dH, H's shape.
    pub d_input: Tensor,
    /// dL/dbias [f]; Some when the forward had a bias.
    pub d_bias: Option<Tensor>,
}

/// Gradients of [`gcn_layer`](super::gcn::gcn_layer).
pub struct GcnLayerGrads {
    pub d_input: Tensor,
    /// W's shape and layout ([f_in, f_out], or [f_out, f_in] with `transpose_w`), f32.
    pub d_weight: Tensor,
    pub d_bias: Option<Tensor>,
}

/// Gradients of [`first_layer`](super::gcn::first_layer).
pub struct FirstLayerGrads {
    pub d_x: Tensor,
    /// Of W1, the self term; W1's layout, f32.
    pub d_w_self: Tensor,
    /// Of W2, the neighbour messages; W2's layout, f32.
    pub d_w_neighbour: Tensor,
    pub d_bias: Option<Tensor>,
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct GcnBackwardParams {
    n: u32,
    f: u32,
    graphs: u32,
    normalize: u32,
    self_loops: u32,
    has_values: u32,
    act: u32,
    rows: u32,
    f_in: u32,
    f_out: u32,
    has_x: u32,
    transpose_out: u32,
}

/// The tensors of one dispatch besides `t` and `out`; unset ones get `t` as a stand-in.
#[derive(Default)]
struct Operands<'a> {
    adj: Option<&'a Tensor>,
    in_src: Option<&'a Tensor>,
    in_edge: Option<&'a Tensor>,
    values: Option<&'a Tensor>,
    dinv: Option<&'a Tensor>,
    x: Option<&'a Tensor>,
}

fn launch(
    rec: &mut Recorder,
    entry: EntryPoint,
    params: &GcnBackwardParams,
    ops: Operands,
    t: &Tensor,
    out: &Tensor,
    workgroups: usize,
) -> GpuResult<()> {
    let tensors = [
        ops.adj.unwrap_or(t),
        ops.in_src.unwrap_or(t),
        ops.in_edge.unwrap_or(t),
        ops.values.unwrap_or(t),
        t,
        ops.dinv.unwrap_or(t),
        ops.x.unwrap_or(t),
        out,
    ];
    let spec = KernelSpec {
        family: KERNEL,
        source: SOURCE,
        entry: entry.name,
        defines: Defines::Given(&[]),
        bindings: entry.bindings,
    };
    let groups = grid_1d(rec.gpu(), u32_of(workgroups, KERNEL, "workgroups")?);
    rec.dispatch(&spec, params, &tensors, groups)
}

fn zero_params() -> GcnBackwardParams {
    bytemuck::Zeroable::zeroed()
}

/// dZ = dY · act'(Y), Y the forward's output; dY itself without an activation.
fn act_backward(
    rec: &mut Recorder,
    act: Activation,
    output: &Tensor,
    d_output: &Tensor,
) -> GpuResult<Tensor> {
    if act == Activation::None {
        return Ok(d_output.clone());
    }
    let count = output.numel();
    let params = GcnBackwardParams {
        act: act.code(),
        rows: u32_of(count, KERNEL, "output elements")?,
        ..zero_params()
    };
    let out = Tensor::empty(rec.gpu(), output.shape(), DType::F32)?;
    let ops = Operands {
        x: Some(output),
        ..Default::default()
    };
    launch(
        rec,
        GCN_ACT_BACKWARD,
        &params,
        ops,
        d_output,
        &out,
        count.div_ceil(64),
    )?;
    Ok(out)
}

/// out_j = Σ_i c_ij t_i: the transpose of the forward's aggregation, dinv from Â's row sums.
fn aggregate_t(
    rec: &mut Recorder,
    adj: &Adjacency,
    in_edges: Option<&InEdges>,
    t: &Tensor,
    normalize: bool,
    self_loops: bool,
) -> GpuResult<Tensor> {
    let (graphs, n) = graph_dims(adj)?;
    let f = t.dim(-1);
    u32_of(graphs * n * n.max(f), KERNEL, "graphs * n * max(n, f)")?;
    let dinv = if normalize {
        Some(inv_sqrt_degree(rec, adj, self_loops)?)
    } else {
        None
    };
    let out = Tensor::empty(rec.gpu(), t.shape(), DType::F32)?;
    let mut params = GcnBackwardParams {
        n: n as u32,
        f: f as u32,
        graphs: graphs as u32,
        normalize: normalize as u32,
        self_loops: self_loops as u32,
        ..zero_params()
    };
    let mut ops = Operands {
        dinv: dinv.as_ref(),
        ..Default::default()
    };
    let entry = match (*adj, in_edges) {
        (Adjacency::Dense(a), _) => {
            ops.adj = Some(a);
            GCN_AGGREGATE_T_DENSE
        }
        (Adjacency::Csr { values, .. }, Some(inv)) => {
            params.has_values = values.is_some() as u32;
            (ops.adj, ops.in_src, ops.in_edge, ops.values) =
                (Some(&inv.row_ptr), Some(&inv.src), Some(&inv.edge), values);
            GCN_AGGREGATE_T_CSR
        }
        (Adjacency::Csr { .. }, None) => unreachable!("checked by check_in_edges"),
    };
    let invocations = graphs * n * f.div_ceil(4);
    launch(rec, entry, &params, ops, t, &out, invocations.div_ceil(64))?;
    Ok(out)
}

/// Xᵀ·T over all rows ([f_in, f_out], or [f_out, f_in] with `transpose_out`); without X the
/// column sums of T, [f_out] (a bias gradient).
fn weight_grad(
    rec: &mut Recorder,
    x: Option<&Tensor>,
    t: &Tensor,
    transpose_out: bool,
) -> GpuResult<Tensor> {
    let f_out = t.dim(-1);
    let rows = t.numel() / f_out.max(1);
    let f_in = x.map_or(1, |x| x.dim(-1));
    let shape = match (x, transpose_out) {
        (None, _) => vec![f_out],
        (Some(_), false) => vec![f_in, f_out],
        (Some(_), true) => vec![f_out, f_in],
    };
    u32_of(rows * f_in.max(f_out), KERNEL, "rows * max(f_in, f_out)")?;
    let params = GcnBackwardParams {
        rows: rows as u32,
        f_in: f_in as u32,
        f_out: f_out as u32,
        has_x: x.is_some() as u32,
        transpose_out: transpose_out as u32,
        ..zero_params()
    };
    let out = Tensor::empty(rec.gpu(), &shape, DType::F32)?;
    let ops = Operands {
        x,
        ..Default::default()
    };
    launch(rec, GCN_WEIGHT_GRAD, &params, ops, t, &out, f_in * f_out)?;
    Ok(out)
}

#[track_caller]
fn check_activation(act: Activation) -> GpuResult<()> {
    guard(
        matches!(act, Activation::None | Activation::Relu | Activation::Relu6),
        KERNEL,
        || {
            format!(
                "the backward reads act' from the saved output, which works for None, Relu and \
                 Relu6 only, not {act:?}; record the forward with Activation::None and apply \
                 {act:?} as its own op"
            )
        },
    )
}

/// A CSR adjacency needs its [`InEdges`], built from the same arrays.
#[track_caller]
fn check_in_edges(adj: &Adjacency, in_edges: Option<&InEdges>, n: usize) -> GpuResult<()> {
    if let Adjacency::Csr { col_idx, .. } = adj {
        let Some(inv) = in_edges else {
            return Err(shape_error(
                KERNEL,
                "a CSR adjacency needs its in-edges: pass Some(&InEdges::from_csr(..)) built \
                 from the forward's row_ptr and col_idx",
            ));
        };
        guard(
            inv.row_ptr.numel() == n + 1 && inv.nnz == col_idx.numel(),
            KERNEL,
            || {
                format!(
                    "in-edges {:?} of {} edges do not belong to the CSR adjacency of n = {n} nodes \
                     and col_idx {col_idx:?}",
                    inv.row_ptr, inv.nnz
                )
            },
        )?;
    }
    Ok(())
}

/// The forward's output and dY: f32 of the shape the forward returns.
#[track_caller]
fn check_output(output: &Tensor, d_output: &Tensor, shape: &[usize]) -> GpuResult<()> {
    for (what, t) in [("output", output), ("d_output", d_output)] {
        guard(
            t.dtype() == DType::F32 && t.shape() == shape,
            KERNEL,
            || format!("{what} must be f32 {shape:?}, the forward's output shape, got {t:?}"),
        )?;
    }
    Ok(())
}

#[track_caller]
fn check_bias(bias: Option<&Tensor>, f: usize) -> GpuResult<()> {
    if let Some(b) = bias {
        guard(b.dtype() == DType::F32 && b.numel() == f, KERNEL, || {
            format!("bias must be f32 with f = {f} elements, got {b:?}")
        })?;
    }
    Ok(())
}

/// `shape` with its last dimension replaced.
fn with_last(shape: &[usize], last: usize) -> Vec<usize> {
    let mut s = shape.to_vec();
    *s.last_mut().expect("features have rank >= 2") = last;
    s
}

/// Backward of [`propagate`](super::gcn::propagate): the forward's `adj`, `bias` and `opts`,
/// `in_edges` for a CSR adjacency (unused for a dense one), its `output` and dL/d`output`.
/// dH = Cᵀ dZ and dbias = Σ_nodes dZ, dZ = d_output · act'(output).
#[allow(clippy::too_many_arguments)]
#[track_caller]
pub fn propagate_backward(
    rec: &mut Recorder,
    adj: &Adjacency,
    in_edges: Option<&InEdges>,
    bias: Option<&Tensor>,
    opts: GcnOptions,
    output: &Tensor,
    d_output: &Tensor,
) -> GpuResult<PropagateGrads> {
    let (graphs, n) = graph_dims(adj)?;
    let f = check_features("output", output, graphs, n)?;
    check_output(output, d_output, output.shape())?;
    check_bias(bias, f)?;
    check_activation(opts.activation)?;
    check_in_edges(adj, in_edges, n)?;
    let dz = act_backward(rec, opts.activation, output, d_output)?;
    let d_bias = bias
        .map(|_| weight_grad(rec, None, &dz, false))
        .transpose()?;
    let d_input = aggregate_t(rec, adj, in_edges, &dz, true, opts.add_self_loops)?;
    Ok(PropagateGrads { d_input, d_bias })
}

/// Backward of [`gcn_layer`](super::gcn::gcn_layer), Y = act(C·H·W + b): the forward's
/// arguments, `in_edges` for a CSR adjacency, its `output` and dL/d`output`.
/// With G = Cᵀ dZ: dH = G·Wᵀ, dW = Hᵀ·G, dbias = Σ_nodes dZ (one order for both forward orders:
/// it moves f_out columns through the graph once and needs nothing recomputed).
#[allow(clippy::too_many_arguments)]
#[track_caller]
pub fn gcn_layer_backward(
    rec: &mut Recorder,
    adj: &Adjacency,
    in_edges: Option<&InEdges>,
    h: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    opts: GcnOptions,
    output: &Tensor,
    d_output: &Tensor,
) -> GpuResult<GcnLayerGrads> {
    let (graphs, n) = graph_dims(adj)?;
    let f_in = check_features("H", h, graphs, n)?;
    check_weight("W", w, f_in, opts.transpose_w)?;
    let f_out = if opts.transpose_w { w.dim(0) } else { w.dim(1) };
    check_output(output, d_output, &with_last(h.shape(), f_out))?;
    check_bias(bias, f_out)?;
    check_activation(opts.activation)?;
    check_in_edges(adj, in_edges, n)?;
    let dz = act_backward(rec, opts.activation, output, d_output)?;
    let d_bias = bias
        .map(|_| weight_grad(rec, None, &dz, false))
        .transpose()?;
    let g = aggregate_t(rec, adj, in_edges, &dz, true, opts.add_self_loops)?;
    let d_weight = weight_grad(rec, Some(h), &g, opts.transpose_w)?;
    let d_input = matmul(rec, &g, w, None, times_w_transposed(opts))?;
    Ok(GcnLayerGrads {
        d_input,
        d_weight,
        d_bias,
    })
}

/// G·Wᵀ through the forward matmul: W [f_in, f_out] read as a transposed B, and vice versa.
fn times_w_transposed(opts: GcnOptions) -> MatmulOptions {
    MatmulOptions {
        transpose_b: !opts.transpose_w,
        activation: Activation::None,
    }
}

/// Backward of [`first_layer`](super::gcn::first_layer), Y = act(X·W1 + b + Â·X·W2): the
/// forward's arguments, `in_edges` for a CSR adjacency, its `output` and dL/d`output`.
/// With M = Âᵀ dZ: dX = dZ·W1ᵀ + M·W2ᵀ, dW1 = Xᵀ·dZ, dW2 = Xᵀ·M, dbias = Σ_nodes dZ.
#[allow(clippy::too_many_arguments)]
#[track_caller]
pub fn first_layer_backward(
    rec: &mut Recorder,
    adj: &Adjacency,
    in_edges: Option<&InEdges>,
    x: &Tensor,
    w1: &Tensor,
    w2: &Tensor,
    bias: Option<&Tensor>,
    opts: GcnOptions,
    output: &Tensor,
    d_output: &Tensor,
) -> GpuResult<FirstLayerGrads> {
    let (graphs, n) = graph_dims(adj)?;
    let f_in = check_features("X", x, graphs, n)?;
    check_weight("W1", w1, f_in, opts.transpose_w)?;
    check_weight("W2", w2, f_in, opts.transpose_w)?;
    guard(w1.shape() == w2.shape(), KERNEL, || {
        format!("W1 {w1:?} and W2 {w2:?} must have the same shape")
    })?;
    let f_out = if opts.transpose_w {
        w1.dim(0)
    } else {
        w1.dim(1)
    };
    check_output(output, d_output, &with_last(x.shape(), f_out))?;
    check_bias(bias, f_out)?;
    check_activation(opts.activation)?;
    check_in_edges(adj, in_edges, n)?;
    let dz = act_backward(rec, opts.activation, output, d_output)?;
    let d_bias = bias
        .map(|_| weight_grad(rec, None, &dz, false))
        .transpose()?;
    let d_w_self = weight_grad(rec, Some(x), &dz, opts.transpose_w)?;
    let m = aggregate_t(rec, adj, in_edges, &dz, false, opts.add_self_loops)?;
    let d_w_neighbour = weight_grad(rec, Some(x), &m, opts.transpose_w)?;
    let mm = times_w_transposed(opts);
    let from_self = matmul(rec, &dz, w1, None, mm)?;
    let from_neighbours = matmul(rec, &m, w2, None, mm)?;
    let d_x = add(rec, &from_self, &from_neighbours)?;
    Ok(FirstLayerGrads {
        d_x,
        d_w_self,
        d_w_neighbour,
        d_bias,
    })
}
