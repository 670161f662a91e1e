//! The frozen EfficientNet-Lite0 backbone (`sago-gold fetch-backbone efficientnet-lite0`):
//! its feature map after any of the seven stages, as GOLD's cached features.
//!
//! Lite0 is EfficientNet-B0 made for integer hardware: ReLU6 everywhere instead of swish, no
//! squeeze-excitation, and the stem (32 channels) and head fixed. Every convolution pads
//! TensorFlow's "same" way (efficientnet_pytorch's `Conv2dStaticSamePadding`: at stride 2
//! on an even side a 3×3 pads 0 rows before and 1 after, a 5×5 1 and 2), and every BatchNorm is
//! folded into its convolution's weight and bias by the converter, so a block is
//!
//! ```text
//! x [Cin, H, W] ─► expand 1×1 (GEMM, ReLU6; not in stage 1) ─► depthwise k×k stride s
//!   (`nn_depthwise`, ReLU6) ─► project 1×1 (GEMM) ─► + x when s = 1 and Cin = Cout
//! ```
//!
//! The forward resizes the image to `image_size` (bilinear), normalises it as the weights
//! expect ([`INPUT_MEAN`], [`INPUT_STD`]) while copying it into a zero border for the stem's
//! "same" padding (the normalisation cannot be folded into the stem: the border is zero
//! after normalising, not before), then runs the stem (im2col + GEMM, ReLU6) and the blocks
//! up to `out_stage`. The output [N, C] is that stage's map, row-major over the grid.
//! CPU twin: [`crate::reference::effnet::forward`].

use std::collections::BTreeMap;

use crate::error::{Error, Result};
use crate::gold::HostTensor;
use crate::nn::{
    upload, Act, BiasAxis, Conv2d, DType, Depthwise, Gather, GemmShape, Graph, Padding, Scatter,
    Tensor,
};
use crate::vk::Context;

/// One stage of the network: `repeats` blocks, the first with `stride`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct StageSpec {
    pub repeats: usize,
    pub kernel: usize,
    pub stride: usize,
    /// Expansion ratio of the 1×1 convolution (1: no expansion).
    pub expand: usize,
    pub out: usize,
}

const fn stage(
    repeats: usize,
    kernel: usize,
    stride: usize,
    expand: usize,
    out: usize,
) -> StageSpec {
    StageSpec {
        repeats,
        kernel,
        stride,
        expand,
        out,
    }
}

/// EfficientNet-Lite0's stages (B0's table at width and depth 1.0): repeats, kernel,
/// stride of the first block, expansion, output channels.
pub const LITE0_STAGES: [StageSpec; 7] = [
    stage(1, 3, 1, 1, 16),
    stage(2, 3, 2, 6, 24),
    stage(2, 5, 2, 6, 40),
    stage(3, 3, 2, 6, 80),
    stage(3, 5, 1, 6, 112),
    stage(4, 5, 2, 6, 192),
    stage(1, 3, 1, 6, 320),
];

/// Channels of the stride-2 3×3 stem.
pub const STEM_CHANNELS: usize = 32;
/// The input normalisation of efficientnet-lite's preprocessing (mean 127, std 128 on
/// 0–255 RGB), for RGB in [0, 1]: (x − 127/255) / (128/255).
pub const INPUT_MEAN: [f32; 3] = [127.0 / 255.0; 3];
pub const INPUT_STD: [f32; 3] = [128.0 / 255.0; 3];

/// One block as the forward runs it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct BlockSpec {
    /// Stage, 1..=7.
    pub stage: usize,
    pub cin: usize,
    /// Channels after the expansion (= cin without one).
    pub mid: usize,
    pub cout: usize,
    pub kernel: usize,
    pub stride: usize,
}

impl BlockSpec {
    /// Whether the block has its 1×1 expansion (ratio ≠ 1).
    pub fn expands(&self) -> bool {
        self.mid != self.cin
    }

    pub fn residual(&self) -> bool {
        self.stride == 1 && self.cin == self.cout
    }
}

/// Input size and output stage.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct EffNetConfig {
    pub image_size: usize,
    /// The stage whose output is the feature map, 1..=7.
    pub out_stage: usize,
}

impl EffNetConfig {
    pub fn lite0(image_size: usize, out_stage: usize) -> Self {
        EffNetConfig {
            image_size,
            out_stage,
        }
    }

    /// Every block of the network, in order.
    pub fn blocks(&self) -> Vec<BlockSpec> {
        let mut out = vec![];
        let mut cin = STEM_CHANNELS;
        for (i, s) in LITE0_STAGES.iter().enumerate() {
            for r in 0..s.repeats {
                out.push(BlockSpec {
                    stage: i + 1,
                    cin,
                    mid: cin * s.expand,
                    cout: s.out,
                    kernel: s.kernel,
                    stride: if r == 0 { s.stride } else { 1 },
                });
                cin = s.out;
            }
        }
        out
    }

    /// The blocks up to the end of `out_stage`.
    pub fn used_blocks(&self) -> Vec<BlockSpec> {
        self.blocks()
            .into_iter()
            .filter(|b| b.stage <= self.out_stage)
            .collect()
    }

    /// Channels of the feature map.
    pub fn channels(&self) -> usize {
        LITE0_STAGES[self.out_stage.clamp(1, 7) - 1].out
    }

    /// Side of the feature map: the input side through every stride-2 "same" convolution
    /// (⌈n / 2⌉ each).
    pub fn grid(&self) -> usize {
        self.used_blocks()
            .iter()
            .filter(|b| b.stride == 2)
            .fold(self.image_size.div_ceil(2), |n, _| n.div_ceil(2))
    }

    pub fn check(&self) -> Result<()> {
        if !(1..=LITE0_STAGES.len()).contains(&self.out_stage) {
            return Err(Error::Invalid(format!(
                "EfficientNet-Lite0: stage {} (its layer), 1..=7 expected",
                self.out_stage
            )));
        }
        if self.image_size == 0 {
            return Err(Error::Invalid(
                "EfficientNet-Lite0: image size must be positive".into(),
            ));
        }
        Ok(())
    }

    /// Every tensor of the converted file the forward can read, and its shape (all seven
    /// stages, whatever `out_stage`, so that one file serves every layer).
    pub fn expected_tensors(&self) -> Vec<(String, Vec<usize>)> {
        let mut t = vec![
            ("stem.weight".to_string(), vec![STEM_CHANNELS, 3, 3, 3]),
            ("stem.bias".into(), vec![STEM_CHANNELS]),
        ];
        for (i, b) in self.blocks().iter().enumerate() {
            let p = format!("blocks.{i}");
            if b.expands() {
                t.push((format!("{p}.expand.weight"), vec![b.mid, b.cin]));
                t.push((format!("{p}.expand.bias"), vec![b.mid]));
            }
            t.push((
                format!("{p}.depthwise.weight"),
                vec![b.mid, b.kernel, b.kernel],
            ));
            t.push((format!("{p}.depthwise.bias"), vec![b.mid]));
            t.push((format!("{p}.project.weight"), vec![b.cout, b.mid]));
            t.push((format!("{p}.project.bias"), vec![b.cout]));
        }
        t
    }
}

/// EfficientNet weights checked against a configuration.
#[derive(Clone, Debug)]
pub struct EffNetWeights {
    pub config: EffNetConfig,
    pub tensors: BTreeMap<String, HostTensor>,
}

impl EffNetWeights {
    /// Checks every tensor; the error lists all missing and mis-shaped ones.
    pub fn new(
        config: EffNetConfig,
        all: &BTreeMap<String, HostTensor>,
        what: &str,
    ) -> Result<Self> {
        config.check()?;
        let tensors = super::take_expected(
            all,
            "",
            config.expected_tensors(),
            &format!("{what}: not EfficientNet-Lite0 weights"),
        )?;
        Ok(EffNetWeights { config, tensors })
    }

    pub fn get(&self, name: &str) -> &[f32] {
        self.tensors
            .get(name)
            .map(|t| t.data.as_slice())
            .unwrap_or(&[])
    }
}

/// A 1×1 convolution: W [out][in], bias [out].
pub struct Pointwise {
    pub weight: Tensor,
    pub bias: Tensor,
}

pub struct EffNetBlock {
    pub spec: BlockSpec,
    pub expand: Option<Pointwise>,
    pub depthwise: Depthwise,
    pub project: Pointwise,
}

/// The network on the device, up to its output stage.
pub struct EffNet {
    pub config: EffNetConfig,
    pub stem: Conv2d,
    /// −mean / std per channel, the normalisation's shift.
    pub shift: Tensor,
    pub blocks: Vec<EffNetBlock>,
}

/// Activations of one forward.
pub struct EffNetForward {
    /// Resized input [1, 3, S, S], RGB in [0, 1].
    pub input: Tensor,
    /// Output of each block run, [1, C, h, w].
    pub blocks: Vec<Tensor>,
    /// The output stage's map as rows [grid², C].
    pub features: Tensor,
}

impl EffNet {
    pub fn upload(ctx: &Context, w: &EffNetWeights) -> Result<Self> {
        let cfg = w.config.clone();
        let t = |n: &str, shape: &[usize]| {
            upload(ctx, &format!("effnet.{n}"), shape, w.get(n), DType::F32)
        };
        let stem = Conv2d {
            name: "effnet.stem".into(),
            in_channels: 3,
            out_channels: STEM_CHANNELS,
            kernel: 3,
            stride: 2,
            pad: 0,
            weight: t("stem.weight", &[STEM_CHANNELS, 27])?,
            bias: Some(t("stem.bias", &[STEM_CHANNELS])?),
        };
        let shift: Vec<f32> = (0..3).map(|c| -INPUT_MEAN[c] / INPUT_STD[c]).collect();
        let shift = upload(ctx, "effnet.input_shift", &[3], &shift, DType::F32)?;
        let mut blocks = vec![];
        for (i, b) in cfg.used_blocks().into_iter().enumerate() {
            let p = format!("blocks.{i}");
            let pw = |part: &str, o: usize, n: usize| -> Result<Pointwise> {
                Ok(Pointwise {
                    weight: t(&format!("{p}.{part}.weight"), &[o, n])?,
                    bias: t(&format!("{p}.{part}.bias"), &[o])?,
                })
            };
            let expand = match b.expands() {
                true => Some(pw("expand", b.mid, b.cin)?),
                false => None,
            };
            let kk = b.kernel * b.kernel;
            blocks.push(EffNetBlock {
                spec: b,
                expand,
                depthwise: Depthwise {
                    name: format!("effnet.{p}.depthwise"),
                    channels: b.mid,
                    kernel: b.kernel,
                    stride: b.stride,
                    pad: Padding::Same,
                    weight: t(&format!("{p}.depthwise.weight"), &[b.mid, kk])?,
                    bias: Some(t(&format!("{p}.depthwise.bias"), &[b.mid])?),
                },
                project: pw("project", b.cout, b.mid)?,
            });
        }
        Ok(EffNet {
            config: cfg,
            stem,
            shift,
            blocks,
        })
    }

    /// y [C_out, hw] = act(W x + b) for x [1, C_in, h, w].
    fn pointwise(g: &mut Graph, name: &str, x: &Tensor, p: &Pointwise, act: Act) -> Result<Tensor> {
        let (cin, h, w) = (x.shape[1], x.shape[2], x.shape[3]);
        let cout = p.weight.shape[0];
        let y = g.tensor(name, &[1, cout, h, w])?;
        let mut s = GemmShape::dense(cout, h * w, cin, false, false);
        s.bias = Some(BiasAxis::Rows);
        s.act = act;
        g.gemm(&s, &p.weight, x, Some(&p.bias), &y, name)?;
        Ok(y)
    }

    /// Records the forward pass of an image [1, 3, H, W] (RGB in [0, 1]).
    pub fn forward(&self, g: &mut Graph, image: &Tensor) -> Result<EffNetForward> {
        let s = self.config.image_size;
        let input = g.resize("effnet.resized", image, s, s)?;
        // Normalised into the interior of a zero border: the stem's "same" padding.
        let (out, top) = Padding::Same.resolve(s, 3, 2).unwrap_or((0, 0));
        let side = (out.max(1) - 1) * 2 + 3;
        let padded = g.tensor("effnet.padded", &[1, 3, side, side])?;
        g.rec.fill(&padded.buf, 0);
        for (c, std) in INPUT_STD.iter().enumerate() {
            let plane = Gather {
                off: c * s * s,
                ..Gather::identity()
            };
            let shift = Gather {
                off: c,
                mstride: 0,
                ..Gather::identity()
            };
            g.eltwise_to(
                &format!("effnet.normalise.{c}"),
                s * s,
                (&input, plane, 1.0 / std),
                Some((&self.shift, shift, 1.0)),
                Act::None,
                &padded,
                Scatter {
                    div: s,
                    stride: side,
                    off: (c * side + top) * side + top,
                },
            )?;
        }
        let (_cols, mut x) = g.conv2d("effnet.stem", &padded, &self.stem, Act::Relu6)?;
        let mut outs = vec![];
        for (i, b) in self.blocks.iter().enumerate() {
            let pf = |n: &str| format!("effnet.blocks.{i}.{n}");
            let h = match &b.expand {
                Some(e) => Self::pointwise(g, &pf("expand"), &x, e, Act::Relu6)?,
                None => x.clone(),
            };
            let d = g.depthwise(&pf("depthwise"), &h, &b.depthwise, Act::Relu6)?;
            let p = Self::pointwise(g, &pf("project"), &d, &b.project, Act::None)?;
            x = if b.spec.residual() {
                g.add(&pf("residual"), &x, &p)?
            } else {
                p
            };
            outs.push(x.clone());
        }
        let (c, h, w) = (x.shape[1], x.shape[2], x.shape[3]);
        let features = g.transpose("effnet.features", &x.reshape(&[c, h * w])?)?;
        Ok(EffNetForward {
            input,
            blocks: outs,
            features,
        })
    }
}

/// Random weights of every tensor [`EffNetConfig::expected_tensors`] names (tests,
/// benchmarks): uniform with the variance 2 / fan-in that keeps ReLU activations at scale,
/// biases within ±0.1; from the counter-based stream of [`crate::nn::random`].
pub fn random_weights(seed: u32) -> BTreeMap<String, HostTensor> {
    let mut out = BTreeMap::new();
    let mut k = 0u32;
    for (name, shape) in EffNetConfig::lite0(224, 7).expected_tensors() {
        let n: usize = shape.iter().product();
        let fan: usize = shape[1..].iter().product::<usize>().max(1);
        let a = if shape.len() > 1 {
            (6.0 / fan as f64).sqrt()
        } else {
            0.1
        };
        let data = (0..n)
            .map(|_| {
                k = k.wrapping_add(1);
                (a * (2.0 * crate::nn::random::uniform(seed, k) - 1.0)) as f32
            })
            .collect();
        out.insert(name, HostTensor { shape, data });
    }
    out
}
