//! Small dense neural networks with analytic backpropagation on `faer`: the
//! layers and the Adam optimiser the VTAE latent kind is built from.
//!
//! Activations are matrices with one **column per sample** (features × batch,
//! column-major), so a layer is `pre = W·X + b` with `W` (out × in) and every
//! product of the forward and backward passes is one blocked `faer` matmul
//! (`W·X`, `dPre·Xᵀ`, `Wᵀ·dPre`). All parameters of a network live in one flat
//! `f64` buffer, each layer owning a range of it (`W` column-major, then `b`,
//! then its scalar scale when it has one), so Adam, serialization and
//! finite-difference checks see a plain vector. Initialization follows
//! PyTorch's `nn.Linear` default (`W` and `b` uniform in ±1/√fan_in) from the
//! caller's seeded RNG, so a network is a function of its seed.

use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatMut, MatRef, Par};
use rand::{Rng, RngCore};

/// Negative slope of the leaky ReLU (PyTorch's default).
pub const LEAKY_SLOPE: f64 = 0.01;

/// What follows a layer's affine map.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Activation {
    /// A learnable scalar scale `s`, then the leaky ReLU: `leaky(s · pre)`.
    ScaledLeaky {
        /// Initial value of `s`.
        init: f64,
    },
    /// A fixed factor `c`: `c · pre` (no parameter).
    Fixed(f64),
}

/// One dense layer: its shape, activation and place in the parameter buffer.
#[derive(Debug, Clone, PartialEq)]
pub struct Dense {
    /// Input features.
    pub n_in: usize,
    /// Output features.
    pub n_out: usize,
    /// The activation after the affine map.
    pub activation: Activation,
    /// First index of the layer's parameters in the network's buffer.
    offset: usize,
}

impl Dense {
    /// A layer whose parameters start at `*offset`; advances `*offset` past them.
    pub fn new(n_in: usize, n_out: usize, activation: Activation, offset: &mut usize) -> Dense {
        let layer = Dense {
            n_in,
            n_out,
            activation,
            offset: *offset,
        };
        *offset += layer.n_params();
        layer
    }

    /// Number of parameters: `W`, `b` and the scale if the activation has one.
    pub fn n_params(&self) -> usize {
        self.n_out * self.n_in
            + self.n_out
            + usize::from(matches!(self.activation, Activation::ScaledLeaky { .. }))
    }

    /// The layer's range of the parameter buffer.
    pub fn param_range(&self) -> std::ops::Range<usize> {
        self.offset..self.offset + self.n_params()
    }

    /// Index of the learnable scale in the parameter buffer, if the layer has one.
    pub fn scale_index(&self) -> Option<usize> {
        matches!(self.activation, Activation::ScaledLeaky { .. }).then(|| self.s_index())
    }

    fn w_range(&self) -> std::ops::Range<usize> {
        self.offset..self.offset + self.n_out * self.n_in
    }

    fn b_range(&self) -> std::ops::Range<usize> {
        let start = self.offset + self.n_out * self.n_in;
        start..start + self.n_out
    }

    fn s_index(&self) -> usize {
        self.offset + self.n_out * self.n_in + self.n_out
    }

    /// The weight matrix `W` (out × in) in `params`.
    pub fn weights<'a>(&self, params: &'a [f64]) -> MatRef<'a, f64> {
        MatRef::from_column_major_slice(&params[self.w_range()], self.n_out, self.n_in)
    }

    /// Writes the initial parameters into `params`: `W`, `b` ~ U(±1/√n_in), the
    /// scale at its initial value.
    pub fn init(&self, params: &mut [f64], rng: &mut dyn RngCore) {
        let bound = 1.0 / (self.n_in as f64).sqrt();
        for v in &mut params[self.w_range()] {
            *v = rng.random_range(-bound..bound);
        }
        for v in &mut params[self.b_range()] {
            *v = rng.random_range(-bound..bound);
        }
        if let Activation::ScaledLeaky { init } = self.activation {
            params[self.s_index()] = init;
        }
    }

    /// Forward pass of a batch `x` (n_in × B): the affine output `pre` and the
    /// activation `out` (both n_out × B).
    pub fn forward(&self, params: &[f64], x: MatRef<'_, f64>) -> (Mat<f64>, Mat<f64>) {
        let b = &params[self.b_range()];
        let mut pre = Mat::from_fn(self.n_out, x.ncols(), |i, _| b[i]);
        matmul(
            pre.as_mut(),
            Accum::Add,
            self.weights(params),
            x,
            1.0,
            Par::Seq,
        );
        let out = match self.activation {
            Activation::ScaledLeaky { .. } => {
                let s = params[self.s_index()];
                Mat::from_fn(pre.nrows(), pre.ncols(), |i, j| leaky(s * pre[(i, j)]))
            }
            Activation::Fixed(c) => Mat::from_fn(pre.nrows(), pre.ncols(), |i, j| c * pre[(i, j)]),
        };
        (pre, out)
    }

    /// Backward pass: given the layer's input `x`, its `pre` and the gradient
    /// `d_out` of the loss by its output, adds the parameter gradients to
    /// `grad` and returns the gradient by `x` when `need_input` (`d_out` is
    /// consumed as scratch).
    pub fn backward(
        &self,
        params: &[f64],
        x: MatRef<'_, f64>,
        pre: MatRef<'_, f64>,
        mut d_out: Mat<f64>,
        grad: &mut [f64],
        need_input: bool,
    ) -> Option<Mat<f64>> {
        // d_out becomes dL/dpre in place, fused with the scale's gradient.
        match self.activation {
            Activation::ScaledLeaky { .. } => {
                let s = params[self.s_index()];
                let mut ds = 0.0;
                for j in 0..d_out.ncols() {
                    let col = d_out.col_mut(j).try_as_col_major_mut().expect("contiguous");
                    let p = pre.col(j).try_as_col_major().expect("contiguous");
                    for (g, &p) in col.as_slice_mut().iter_mut().zip(p.as_slice()) {
                        let a = s * p;
                        let da = if a > 0.0 { *g } else { LEAKY_SLOPE * *g };
                        ds += da * p;
                        *g = da * s;
                    }
                }
                grad[self.s_index()] += ds;
            }
            Activation::Fixed(c) => {
                if c != 1.0 {
                    d_out
                        .col_iter_mut()
                        .for_each(|col| col.iter_mut().for_each(|g| *g *= c));
                }
            }
        }
        let db = &mut grad[self.b_range()];
        for j in 0..d_out.ncols() {
            for (i, b) in db.iter_mut().enumerate() {
                *b += d_out[(i, j)];
            }
        }
        matmul(
            MatMut::from_column_major_slice_mut(&mut grad[self.w_range()], self.n_out, self.n_in),
            Accum::Add,
            d_out.as_ref(),
            x.transpose(),
            1.0,
            Par::Seq,
        );
        need_input.then(|| {
            let mut dx = Mat::zeros(self.n_in, d_out.ncols());
            matmul(
                dx.as_mut(),
                Accum::Replace,
                self.weights(params).transpose(),
                d_out.as_ref(),
                1.0,
                Par::Seq,
            );
            dx
        })
    }
}

fn leaky(a: f64) -> f64 {
    if a > 0.0 {
        a
    } else {
        LEAKY_SLOPE * a
    }
}

/// A chain of dense layers with the activations of its last forward pass.
#[derive(Debug)]
pub struct Trace {
    /// The chain's input and every layer's output (layers + 1 matrices).
    pub acts: Vec<Mat<f64>>,
    /// Every layer's affine output.
    pub pres: Vec<Mat<f64>>,
}

impl Trace {
    /// The chain's output.
    pub fn output(&self) -> &Mat<f64> {
        self.acts.last().expect("a trace holds its input")
    }
}

/// Forward pass of `layers` in order from `x`.
pub fn forward_chain(layers: &[Dense], params: &[f64], x: Mat<f64>) -> Trace {
    let mut acts = Vec::with_capacity(layers.len() + 1);
    let mut pres = Vec::with_capacity(layers.len());
    acts.push(x);
    for layer in layers {
        let (pre, out) = layer.forward(params, acts.last().expect("input").as_ref());
        pres.push(pre);
        acts.push(out);
    }
    Trace { acts, pres }
}

/// Backward pass of `layers` through `trace` from the gradient by the chain's
/// output; adds to `grad` and returns the gradient by its input when `need_input`.
pub fn backward_chain(
    layers: &[Dense],
    params: &[f64],
    trace: &Trace,
    d_out: Mat<f64>,
    grad: &mut [f64],
    need_input: bool,
) -> Option<Mat<f64>> {
    let mut d = d_out;
    for (k, layer) in layers.iter().enumerate().rev() {
        let need = k > 0 || need_input;
        match layer.backward(
            params,
            trace.acts[k].as_ref(),
            trace.pres[k].as_ref(),
            d,
            grad,
            need,
        ) {
            Some(dx) => d = dx,
            None => return None,
        }
    }
    Some(d)
}

/// A 2-D convolution with a square odd kernel, stride 1 and zero padding that
/// keeps the image size, followed by the leaky ReLU. Samples are columns of
/// `channels × height × width` values, channel-major then row-major
/// (`index = (c·height + y)·width + x`). Its parameters, in the network's
/// buffer from `offset`: the kernels `W[o][i][ky][kx]` (row-major), then `b[o]`.
/// Initialization as PyTorch's `nn.Conv2d`: U(±1/√(c_in·k²)).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Conv2d {
    /// Input channels.
    pub channels_in: usize,
    /// Output channels.
    pub channels_out: usize,
    /// Image height (input and output).
    pub height: usize,
    /// Image width (input and output).
    pub width: usize,
    /// Kernel side (odd).
    pub kernel: usize,
    offset: usize,
}

impl Conv2d {
    /// A layer whose parameters start at `*offset`; advances `*offset` past them.
    pub fn new(
        channels_in: usize,
        channels_out: usize,
        (height, width): (usize, usize),
        kernel: usize,
        offset: &mut usize,
    ) -> Conv2d {
        assert!(kernel % 2 == 1, "the kernel side must be odd");
        let layer = Conv2d {
            channels_in,
            channels_out,
            height,
            width,
            kernel,
            offset: *offset,
        };
        *offset += layer.n_params();
        layer
    }

    /// Number of parameters: kernels and biases.
    pub fn n_params(&self) -> usize {
        self.channels_out * (self.channels_in * self.kernel * self.kernel + 1)
    }

    /// Values of one input sample.
    pub fn n_in(&self) -> usize {
        self.channels_in * self.height * self.width
    }

    /// Values of one output sample.
    pub fn n_out(&self) -> usize {
        self.channels_out * self.height * self.width
    }

    /// Multiply-adds of one sample's forward pass.
    pub fn macs_per_sample(&self) -> usize {
        self.n_out() * self.channels_in * self.kernel * self.kernel
    }

    fn w_len(&self) -> usize {
        self.channels_out * self.channels_in * self.kernel * self.kernel
    }

    /// Writes the initial parameters into `params`.
    pub fn init(&self, params: &mut [f64], rng: &mut dyn RngCore) {
        let bound = 1.0 / ((self.channels_in * self.kernel * self.kernel) as f64).sqrt();
        for v in &mut params[self.offset..self.offset + self.n_params()] {
            *v = rng.random_range(-bound..bound);
        }
    }

    /// Calls `f(weight_index, input_index, output_index)` for every kernel tap that lands inside the image: the one loop nest the forward
    /// and backward passes share.
    fn for_each_tap(&self, mut f: impl FnMut(usize, usize, usize)) {
        let (h, w, k) = (self.height, self.width, self.kernel);
        let r = k / 2;
        for o in 0..self.channels_out {
            for i in 0..self.channels_in {
                for ky in 0..k {
                    for kx in 0..k {
                        let wi = ((o * self.channels_in + i) * k + ky) * k + kx;
                        let ys = (r.saturating_sub(ky))..(h + r - ky).min(h);
                        let xs = (r.saturating_sub(kx))..(w + r - kx).min(w);
                        for y in ys {
                            let iy = y + ky - r;
                            let out_row = (o * h + y) * w;
                            let in_row = (i * h + iy) * w;
                            for x in xs.clone() {
                                f(wi, in_row + x + kx - r, out_row + x);
                            }
                        }
                    }
                }
            }
        }
    }

    /// Forward pass of a batch `x` (n_in × B): the affine output `pre` and the
    /// leaky-ReLU output (both n_out × B).
    pub fn forward(&self, params: &[f64], x: MatRef<'_, f64>) -> (Mat<f64>, Mat<f64>) {
        let weights = &params[self.offset..self.offset + self.w_len()];
        let bias = &params[self.offset + self.w_len()..self.offset + self.n_params()];
        let plane = self.height * self.width;
        let mut pre = Mat::from_fn(self.n_out(), x.ncols(), |i, _| bias[i / plane]);
        for j in 0..x.ncols() {
            let input = column(x, j);
            let out = pre.col_as_slice_mut(j);
            self.for_each_tap(|wi, ii, oi| out[oi] += weights[wi] * input[ii]);
        }
        let out = Mat::from_fn(pre.nrows(), pre.ncols(), |i, j| leaky(pre[(i, j)]));
        (pre, out)
    }

    /// Backward pass: given the input `x`, `pre` and the gradient `d_out` by the
    /// layer's output, adds the parameter gradients to `grad` and returns the
    /// gradient by `x` when `need_input`.
    pub fn backward(
        &self,
        params: &[f64],
        x: MatRef<'_, f64>,
        pre: MatRef<'_, f64>,
        mut d_out: Mat<f64>,
        grad: &mut [f64],
        need_input: bool,
    ) -> Option<Mat<f64>> {
        let plane = self.height * self.width;
        let (w_grad, b_grad) =
            grad[self.offset..self.offset + self.n_params()].split_at_mut(self.w_len());
        for j in 0..d_out.ncols() {
            let p = column(pre, j);
            let d = d_out.col_as_slice_mut(j);
            for (k, g) in d.iter_mut().enumerate() {
                if p[k] <= 0.0 {
                    *g *= LEAKY_SLOPE;
                }
                b_grad[k / plane] += *g;
            }
            let input = column(x, j);
            let d = &*d;
            self.for_each_tap(|wi, ii, oi| w_grad[wi] += d[oi] * input[ii]);
        }
        need_input.then(|| {
            let weights = &params[self.offset..self.offset + self.w_len()];
            let mut dx = Mat::zeros(self.n_in(), d_out.ncols());
            for j in 0..d_out.ncols() {
                let d = column(d_out.as_ref(), j);
                let out = dx.col_as_slice_mut(j);
                self.for_each_tap(|wi, ii, oi| out[ii] += weights[wi] * d[oi]);
            }
            dx
        })
    }
}

/// Column `j` of a column-major matrix as a slice.
fn column<'a>(m: MatRef<'a, f64>, j: usize) -> &'a [f64] {
    m.col(j)
        .try_as_col_major()
        .expect("activations are contiguous columns")
        .as_slice()
}

/// 2 × 2 max pooling with stride 2 of `channels` planes of `height × width`
/// (an odd last row or column is dropped), in the layout of [`Conv2d`].
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MaxPool2 {
    /// Planes.
    pub channels: usize,
    /// Input height.
    pub height: usize,
    /// Input width.
    pub width: usize,
}

impl MaxPool2 {
    /// Values of one output sample.
    pub fn n_out(&self) -> usize {
        self.channels * (self.height / 2) * (self.width / 2)
    }

    /// The pooled batch and, per output value, the input index it took.
    pub fn forward(&self, x: MatRef<'_, f64>) -> (Mat<f64>, Vec<usize>) {
        let (h2, w2) = (self.height / 2, self.width / 2);
        let mut out = Mat::zeros(self.n_out(), x.ncols());
        let mut taken = Vec::with_capacity(self.n_out() * x.ncols());
        for j in 0..x.ncols() {
            let input = column(x, j);
            let col = out.col_as_slice_mut(j);
            for c in 0..self.channels {
                for y in 0..h2 {
                    for xx in 0..w2 {
                        let base = (c * self.height + 2 * y) * self.width + 2 * xx;
                        let best = [base, base + 1, base + self.width, base + self.width + 1]
                            .into_iter()
                            .fold(base, |b, i| if input[i] > input[b] { i } else { b });
                        col[(c * h2 + y) * w2 + xx] = input[best];
                        taken.push(best);
                    }
                }
            }
        }
        (out, taken)
    }

    /// The gradient by the input from the gradient by the output.
    pub fn backward(&self, taken: &[usize], d_out: MatRef<'_, f64>) -> Mat<f64> {
        let n_in = self.channels * self.height * self.width;
        let mut dx = Mat::zeros(n_in, d_out.ncols());
        for j in 0..d_out.ncols() {
            let d = column(d_out, j);
            let col = dx.col_as_slice_mut(j);
            for (k, &g) in d.iter().enumerate() {
                col[taken[j * d.len() + k]] += g;
            }
        }
        dx
    }
}

/// Adam (Kingma & Ba) with PyTorch's update: bias-corrected moments, ε added
/// to the corrected root second moment.
#[derive(Debug, Clone, PartialEq)]
pub struct Adam {
    /// Step size.
    pub learning_rate: f64,
    /// Decay of the first moment.
    pub beta1: f64,
    /// Decay of the second moment.
    pub beta2: f64,
    /// Denominator offset.
    pub epsilon: f64,
    step: i32,
    m: Vec<f64>,
    v: Vec<f64>,
}

impl Adam {
    /// An optimiser of `n` parameters with zero moments.
    pub fn new(n: usize, learning_rate: f64, beta1: f64, beta2: f64) -> Adam {
        Adam {
            learning_rate,
            beta1,
            beta2,
            epsilon: 1e-8,
            step: 0,
            m: vec![0.0; n],
            v: vec![0.0; n],
        }
    }

    /// One step of `params` against `grad`.
    pub fn step(&mut self, params: &mut [f64], grad: &[f64]) {
        self.step = self.step.saturating_add(1);
        let c1 = 1.0 - self.beta1.powi(self.step);
        let c2 = 1.0 - self.beta2.powi(self.step);
        let (b1, b2) = (self.beta1, self.beta2);
        let rate = self.learning_rate / c1;
        let c2_sqrt = c2.sqrt();
        for ((p, g), (m, v)) in params
            .iter_mut()
            .zip(grad)
            .zip(self.m.iter_mut().zip(self.v.iter_mut()))
        {
            *m = b1 * *m + (1.0 - b1) * g;
            *v = b2 * *v + (1.0 - b2) * g * g;
            *p -= rate * *m / (v.sqrt() / c2_sqrt + self.epsilon);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    /// Loss ½‖chain(x) − y‖² and its gradient, for the finite-difference check.
    fn loss(layers: &[Dense], params: &[f64], x: &Mat<f64>, y: &Mat<f64>) -> (f64, Vec<f64>) {
        let trace = forward_chain(layers, params, x.clone());
        let out = trace.output();
        let d = Mat::from_fn(out.nrows(), out.ncols(), |i, j| out[(i, j)] - y[(i, j)]);
        let l = 0.5
            * d.col_iter()
                .flat_map(|c| c.iter())
                .map(|v| v * v)
                .sum::<f64>();
        let mut grad = vec![0.0; params.len()];
        backward_chain(layers, params, &trace, d, &mut grad, false);
        (l, grad)
    }

    #[test]
    fn chain_gradient_matches_finite_differences() {
        let mut offset = 0;
        let layers = [
            Dense::new(5, 4, Activation::ScaledLeaky { init: 0.7 }, &mut offset),
            Dense::new(4, 3, Activation::ScaledLeaky { init: -0.4 }, &mut offset),
            Dense::new(3, 2, Activation::Fixed(3.0), &mut offset),
        ];
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut params = vec![0.0; offset];
        for l in &layers {
            l.init(&mut params, &mut rng);
        }
        let x = Mat::from_fn(5, 6, |i, j| ((i * 7 + j * 3) % 5) as f64 - 2.0);
        let y = Mat::from_fn(2, 6, |i, j| (i as f64 - j as f64) * 0.3);
        let (_, grad) = loss(&layers, &params, &x, &y);
        for k in 0..params.len() {
            let h = 1e-6;
            let mut p = params.clone();
            p[k] += h;
            let up = loss(&layers, &p, &x, &y).0;
            p[k] -= 2.0 * h;
            let down = loss(&layers, &p, &x, &y).0;
            let fd = (up - down) / (2.0 * h);
            assert!(
                (fd - grad[k]).abs() <= 1e-6 * (1.0 + fd.abs()),
                "parameter {k}: analytic {} vs finite difference {fd}",
                grad[k]
            );
        }
    }

    #[test]
    fn adam_matches_the_hand_computed_first_steps() {
        // With bias correction the first step moves every parameter by lr·sign(g).
        let mut adam = Adam::new(2, 0.1, 0.5, 0.999);
        let mut p = vec![1.0, -2.0];
        adam.step(&mut p, &[3.0, -0.5]);
        assert!(
            (p[0] - 0.9).abs() < 1e-7 && (p[1] + 1.9).abs() < 1e-7,
            "{p:?}"
        );
        // Second step of the first parameter, by the formula.
        let before = p[0];
        adam.step(&mut p, &[1.0, 0.0]);
        let m0 = 0.5 * 1.5 + 0.5 * 1.0;
        let v0 = 0.999 * 0.009 + 0.001 * 1.0;
        let want0 = before - 0.1 * (m0 / 0.75) / ((v0 / (1.0 - 0.999f64.powi(2))).sqrt() + 1e-8);
        assert!((p[0] - want0).abs() < 1e-12, "{} vs {want0}", p[0]);
    }

    /// Loss ½‖pool(conv₂(pool(conv₁(x))))‖-style chain against `y` and its
    /// parameter and input gradients.
    fn conv_loss(
        layers: &[Conv2d; 2],
        pools: &[MaxPool2; 2],
        params: &[f64],
        x: &Mat<f64>,
        y: &Mat<f64>,
    ) -> (f64, Vec<f64>, Mat<f64>) {
        let (pre1, out1) = layers[0].forward(params, x.as_ref());
        let (p1, t1) = pools[0].forward(out1.as_ref());
        let (pre2, out2) = layers[1].forward(params, p1.as_ref());
        let (p2, t2) = pools[1].forward(out2.as_ref());
        let d = Mat::from_fn(p2.nrows(), p2.ncols(), |i, j| p2[(i, j)] - y[(i, j)]);
        let l = 0.5
            * d.col_iter()
                .flat_map(|c| c.iter())
                .map(|v| v * v)
                .sum::<f64>();
        let mut grad = vec![0.0; params.len()];
        let d2 = pools[1].backward(&t2, d.as_ref());
        let dp1 = layers[1]
            .backward(params, p1.as_ref(), pre2.as_ref(), d2, &mut grad, true)
            .expect("input gradient");
        let d1 = pools[0].backward(&t1, dp1.as_ref());
        let dx = layers[0]
            .backward(params, x.as_ref(), pre1.as_ref(), d1, &mut grad, true)
            .expect("input gradient");
        (l, grad, dx)
    }

    #[test]
    fn conv_pool_gradient_matches_finite_differences() {
        let mut offset = 0;
        let layers = [
            Conv2d::new(2, 3, (6, 8), 3, &mut offset),
            Conv2d::new(3, 2, (3, 4), 3, &mut offset),
        ];
        let pools = [
            MaxPool2 {
                channels: 3,
                height: 6,
                width: 8,
            },
            MaxPool2 {
                channels: 2,
                height: 3,
                width: 4,
            },
        ];
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut params = vec![0.0; offset];
        layers.iter().for_each(|l| l.init(&mut params, &mut rng));
        // Distinct inputs, so no pooling window has a tie a step of h could flip.
        let x = Mat::from_fn(layers[0].n_in(), 3, |i, j| {
            ((i * 37 + j * 11) % 97) as f64 / 97.0 - 0.4
        });
        let y = Mat::from_fn(pools[1].n_out(), 3, |i, j| (i as f64 - j as f64) * 0.1);
        let (_, grad, dx) = conv_loss(&layers, &pools, &params, &x, &y);
        let h = 1e-6;
        let check = |analytic: f64, up: f64, down: f64, what: String| {
            let fd = (up - down) / (2.0 * h);
            assert!(
                (fd - analytic).abs() <= 1e-5 * (1.0 + fd.abs()),
                "{what}: analytic {analytic} vs finite difference {fd}"
            );
        };
        for k in 0..params.len() {
            let mut p = params.clone();
            p[k] += h;
            let up = conv_loss(&layers, &pools, &p, &x, &y).0;
            p[k] -= 2.0 * h;
            let down = conv_loss(&layers, &pools, &p, &x, &y).0;
            check(grad[k], up, down, format!("parameter {k}"));
        }
        for i in (0..x.nrows()).step_by(5) {
            let mut xp = x.clone();
            xp[(i, 1)] += h;
            let up = conv_loss(&layers, &pools, &params, &xp, &y).0;
            xp[(i, 1)] -= 2.0 * h;
            let down = conv_loss(&layers, &pools, &params, &xp, &y).0;
            check(dx[(i, 1)], up, down, format!("input {i}"));
        }
    }

    #[test]
    fn conv_of_a_centred_delta_kernel_is_the_identity() {
        let mut offset = 0;
        let conv = Conv2d::new(1, 1, (4, 5), 3, &mut offset);
        let mut params = vec![0.0; offset];
        params[4] = 1.0; // the centre tap; bias 0
        let x = Mat::from_fn(20, 1, |i, _| i as f64 - 3.0);
        let (pre, out) = conv.forward(&params, x.as_ref());
        for i in 0..20 {
            assert_eq!(pre[(i, 0)], x[(i, 0)]);
            assert_eq!(out[(i, 0)], leaky(x[(i, 0)]));
        }
        // A right-shift kernel reads the left neighbour, zero at the border.
        let mut params = vec![0.0; offset];
        params[3] = 1.0;
        let (pre, _) = conv.forward(&params, x.as_ref());
        assert_eq!(pre[(0, 0)], 0.0);
        assert_eq!(pre[(6, 0)], x[(5, 0)]);
    }
}
