//! EfficientNet-Lite0's weights on the host: the architecture table, every tensor checked
//! for presence and shape, batch norm folded into the preceding conv (eps 1e-3), weights in
//! the layouts the conv kernels read (HWIO, [kh, kw, c], [cin, cout]).
use super::{BN_EPS, HEAD_CHANNELS, NUM_CLASSES, STEM_CHANNELS};
use crate::model::error::ModelResult;
use crate::model::loaders::torch_pth::TorchCheckpoint;

/// One stage of MBConv blocks: EfficientNet-B0's table, which Lite0 shares.
struct Stage {
    expand: usize,
    kernel: usize,
    stride: usize,
    cin: usize,
    cout: usize,
    repeats: usize,
}

const STAGES: [Stage; 7] = [
    Stage {
        expand: 1,
        kernel: 3,
        stride: 1,
        cin: 32,
        cout: 16,
        repeats: 1,
    },
    Stage {
        expand: 6,
        kernel: 3,
        stride: 2,
        cin: 16,
        cout: 24,
        repeats: 2,
    },
    Stage {
        expand: 6,
        kernel: 5,
        stride: 2,
        cin: 24,
        cout: 40,
        repeats: 2,
    },
    Stage {
        expand: 6,
        kernel: 3,
        stride: 2,
        cin: 40,
        cout: 80,
        repeats: 3,
    },
    Stage {
        expand: 6,
        kernel: 5,
        stride: 1,
        cin: 80,
        cout: 112,
        repeats: 3,
    },
    Stage {
        expand: 6,
        kernel: 5,
        stride: 2,
        cin: 112,
        cout: 192,
        repeats: 4,
    },
    Stage {
        expand: 6,
        kernel: 3,
        stride: 1,
        cin: 192,
        cout: 320,
        repeats: 1,
    },
];

/// A conv with batch norm folded in: `weight` in `shape` (the kernel's layout), bias [cout].
#[derive(Clone, Debug)]
pub struct HostConv {
    pub shape: Vec<usize>,
    pub weight: Vec<f32>,
    pub bias: Vec<f32>,
}

/// One MBConv block: optional 1x1 expansion (ReLU6), depthwise kxk (ReLU6), 1x1 projection
/// (linear), identity skip when the stride is 1 and the channels match.
#[derive(Clone, Debug)]
pub struct HostBlock {
    pub expand: Option<HostConv>,
    /// Weight [k, k, channels].
    pub depthwise: HostConv,
    pub stride: usize,
    pub project: HostConv,
    pub residual: bool,
}

/// The whole network's folded weights: stem HWIO [3, 3, 3, 32] (stride 2), 16 blocks, head
/// [320, 1280], classifier [1280, 1000] (transposed from PyTorch's [1000, 1280]).
#[derive(Clone, Debug)]
pub struct FoldedWeights {
    pub stem: HostConv,
    pub blocks: Vec<HostBlock>,
    pub head: HostConv,
    pub fc: HostConv,
}

impl FoldedWeights {
    pub fn from_checkpoint(ckpt: &TorchCheckpoint) -> ModelResult<Self> {
        let l = Loader { ckpt };
        let stem = l.conv_bn("_conv_stem", "_bn0", [STEM_CHANNELS, 3, 3, 3], Layout::Hwio)?;
        let mut blocks = Vec::new();
        for st in &STAGES {
            for r in 0..st.repeats {
                let p = format!("_blocks.{}", blocks.len());
                let (cin, stride) = if r == 0 {
                    (st.cin, st.stride)
                } else {
                    (st.cout, 1)
                };
                let mid = cin * st.expand;
                let expand = if st.expand == 1 {
                    None
                } else {
                    let (conv, bn) = (format!("{p}._expand_conv"), format!("{p}._bn0"));
                    Some(l.conv_bn(&conv, &bn, [mid, cin, 1, 1], Layout::Pointwise)?)
                };
                let (dw, bn) = (format!("{p}._depthwise_conv"), format!("{p}._bn1"));
                let k = st.kernel;
                let depthwise = l.conv_bn(&dw, &bn, [mid, 1, k, k], Layout::Depthwise)?;
                let (pj, bn) = (format!("{p}._project_conv"), format!("{p}._bn2"));
                let project = l.conv_bn(&pj, &bn, [st.cout, mid, 1, 1], Layout::Pointwise)?;
                blocks.push(HostBlock {
                    expand,
                    depthwise,
                    stride,
                    project,
                    residual: stride == 1 && cin == st.cout,
                });
            }
        }
        let last = STAGES[STAGES.len() - 1].cout;
        let head = l.conv_bn(
            "_conv_head",
            "_bn1",
            [HEAD_CHANNELS, last, 1, 1],
            Layout::Pointwise,
        )?;
        let fc_w = ckpt.get_shaped("_fc.weight", &[NUM_CLASSES, HEAD_CHANNELS])?;
        let fc_b = ckpt.get_shaped("_fc.bias", &[NUM_CLASSES])?;
        // [1000, 1280] -> [1280, 1000]: the [k, n] layout the texture matmul path reads.
        let mut fc_t = vec![0.0f32; NUM_CLASSES * HEAD_CHANNELS];
        for o in 0..NUM_CLASSES {
            for i in 0..HEAD_CHANNELS {
                fc_t[i * NUM_CLASSES + o] = fc_w.data[o * HEAD_CHANNELS + i];
            }
        }
        let fc = HostConv {
            shape: vec![HEAD_CHANNELS, NUM_CLASSES],
            weight: fc_t,
            bias: fc_b.data.clone(),
        };
        Ok(Self {
            stem,
            blocks,
            head,
            fc,
        })
    }
}

/// Which layout the folded weight takes on the device.
#[derive(Clone, Copy)]
enum Layout {
    /// OIHW -> HWIO [kh, kw, cin, cout] for conv2d.
    Hwio,
    /// [c, 1, kh, kw] -> [kh, kw, c] for depthwise_conv2d.
    Depthwise,
    /// [cout, cin, 1, 1] -> [cin, cout] for the pointwise matmul.
    Pointwise,
}

struct Loader<'a> {
    ckpt: &'a TorchCheckpoint,
}

impl Loader<'_> {
    /// Conv weight `conv` (PyTorch OIHW, shape checked) with batch norm `bn` folded in.
    fn conv_bn(
        &self,
        conv: &str,
        bn: &str,
        oihw: [usize; 4],
        layout: Layout,
    ) -> ModelResult<HostConv> {
        let [o, i, kh, kw] = oihw;
        let w = self.ckpt.get_shaped(&format!("{conv}.weight"), &oihw)?;
        let vec = |name: &str| -> ModelResult<Vec<f64>> {
            let t = self.ckpt.get_shaped(&format!("{bn}.{name}"), &[o])?;
            Ok(t.data.iter().map(|&v| v as f64).collect())
        };
        let (gamma, beta, mean, var) = (
            vec("weight")?,
            vec("bias")?,
            vec("running_mean")?,
            vec("running_var")?,
        );
        let scale: Vec<f64> = gamma
            .iter()
            .zip(&var)
            .map(|(g, v)| g / (v + BN_EPS).sqrt())
            .collect();
        let bias: Vec<f32> = (0..o)
            .map(|c| (beta[c] - mean[c] * scale[c]) as f32)
            .collect();
        let at = |co: usize, ci: usize, y: usize, x: usize| {
            w.data[((co * i + ci) * kh + y) * kw + x] as f64 * scale[co]
        };
        let (data, shape): (Vec<f32>, Vec<usize>) = match layout {
            Layout::Hwio => {
                let mut d = vec![0.0; o * i * kh * kw];
                for y in 0..kh {
                    for x in 0..kw {
                        for ci in 0..i {
                            for co in 0..o {
                                d[((y * kw + x) * i + ci) * o + co] = at(co, ci, y, x) as f32;
                            }
                        }
                    }
                }
                (d, vec![kh, kw, i, o])
            }
            Layout::Depthwise => {
                let mut d = vec![0.0; o * kh * kw];
                for y in 0..kh {
                    for x in 0..kw {
                        for c in 0..o {
                            d[(y * kw + x) * o + c] = at(c, 0, y, x) as f32;
                        }
                    }
                }
                (d, vec![kh, kw, o])
            }
            Layout::Pointwise => {
                let mut d = vec![0.0; o * i];
                for ci in 0..i {
                    for co in 0..o {
                        d[ci * o + co] = at(co, ci, 0, 0) as f32;
                    }
                }
                (d, vec![i, o])
            }
        };
        Ok(HostConv {
            shape,
            weight: data,
            bias,
        })
    }
}
