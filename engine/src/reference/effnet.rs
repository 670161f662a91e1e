//! The EfficientNet-Lite0 forward of [`crate::gold::effnet`] written out with plain loops:
//! the resize, then the normalisation as written (not folded), then every convolution as
//! a direct one with the "same" padding's zeros before and after (`nn::conv2d_grouped`),
//! ReLU6 and the residual sums. The test oracle of the device forward.

use super::nn as r;
use crate::gold::effnet::{EffNetWeights, INPUT_MEAN, INPUT_STD, STEM_CHANNELS};
use crate::nn::{Act, Padding};

/// The feature map [grid², C] (rows over the grid) of an image [3][H][W] in [0, 1], and
/// the grid side.
pub fn forward(w: &EffNetWeights, image: &[f32], h: usize, wd: usize) -> (Vec<f32>, usize) {
    let s = w.config.image_size;
    let mut x = r::resize(image, 3, h, wd, s, s);
    for (c, plane) in x.chunks_mut(s * s).enumerate() {
        for v in plane {
            *v = (*v - INPUT_MEAN[c]) / INPUT_STD[c];
        }
    }
    // A convolution with "same" padding over x [C][n][n].
    let conv =
        |x: &[f32], cin: usize, n: usize, name: &str, cout: usize, groups, k, stride, act| {
            let (out, before) = Padding::Same.resolve(n, k, stride).unwrap_or((0, 0));
            let y = r::conv2d_grouped(
                x,
                (1, cin, n, n),
                w.get(&format!("{name}.weight")),
                Some(w.get(&format!("{name}.bias"))),
                (cout, groups),
                (k, stride),
                (before, before),
                (out, out),
                act,
            );
            (y, out)
        };
    let (mut x, mut n) = conv(&x, 3, s, "stem", STEM_CHANNELS, 1, 3, 2, Act::Relu6);
    for (i, b) in w.config.used_blocks().iter().enumerate() {
        let p = format!("blocks.{i}");
        let h = if b.expands() {
            conv(
                &x,
                b.cin,
                n,
                &format!("{p}.expand"),
                b.mid,
                1,
                1,
                1,
                Act::Relu6,
            )
            .0
        } else {
            x.clone()
        };
        let (d, m) = conv(
            &h,
            b.mid,
            n,
            &format!("{p}.depthwise"),
            b.mid,
            b.mid,
            b.kernel,
            b.stride,
            Act::Relu6,
        );
        let (mut y, _) = conv(
            &d,
            b.mid,
            m,
            &format!("{p}.project"),
            b.cout,
            1,
            1,
            1,
            Act::None,
        );
        if b.residual() {
            for (o, &v) in y.iter_mut().zip(&x) {
                *o += v;
            }
        }
        x = y;
        n = m;
    }
    let c = w.config.channels();
    let mut out = vec![0.0; n * n * c];
    for ch in 0..c {
        for p in 0..n * n {
            out[p * c + ch] = x[ch * n * n + p];
        }
    }
    (out, n)
}
