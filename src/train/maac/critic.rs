//! MAAC's centralised critic (Iqbal & Sha, "Actor-Attention-Critic", as a state-value
//! critic for the PPO backbone): every pursuer's observation is encoded by one shared
//! encoder; the critic of pursuer i attends from its own encoding (a query) to every other
//! pursuer's (keys), sums their values by those attention weights, and reads its value
//! from its own encoding beside that sum.
//!
//! For a step with pursuers 1..N and observations o_j (each `5 + 2K` wide):
//! e_j = ReLU(W_e o_j + b_e); q_j = W_q e_j; k_j = W_k e_j; v_j = ReLU(W_v e_j + b_v);
//! α_ij = softmax_{j≠i}(q_i·k_j / √D); x_i = Σ_{j≠i} α_ij v_j;
//! V_i = w_2·ReLU(W_1 [e_i, x_i] + b_1) + b_2.
//!
//! A hand-written forward and backward pass over flat `f32` buffers, as the Q-network's
//! (`net`), its products by `gemm` on one thread; the tests check the gradient against
//! candle's autodiff of the same critic.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::train::net::{matmul, Adam, NetError};

/// Encoder width.
pub const ENC: usize = 64;
/// Query and key width.
pub const QK: usize = 32;
/// Value width.
pub const VAL: usize = 64;
/// The head's hidden width.
pub const HID: usize = 64;

/// Where each parameter sits in the flat buffer, for observations `w` wide.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Layout {
    w: usize,
    enc_w: usize,
    enc_b: usize,
    q_w: usize,
    k_w: usize,
    v_w: usize,
    v_b: usize,
    h1_w: usize,
    h1_b: usize,
    h2_w: usize,
    h2_b: usize,
    len: usize,
}

impl Layout {
    fn of(w: usize) -> Layout {
        let enc_w = 0;
        let enc_b = enc_w + ENC * w;
        let q_w = enc_b + ENC;
        let k_w = q_w + QK * ENC;
        let v_w = k_w + QK * ENC;
        let v_b = v_w + VAL * ENC;
        let h1_w = v_b + VAL;
        let h1_b = h1_w + HID * (ENC + VAL);
        let h2_w = h1_b + HID;
        let h2_b = h2_w + HID;
        Layout {
            w,
            enc_w,
            enc_b,
            q_w,
            k_w,
            v_w,
            v_b,
            h1_w,
            h1_b,
            h2_w,
            h2_b,
            len: h2_b + 1,
        }
    }
}

/// The activations of one forward pass over `steps` steps of `n` pursuers each (rows
/// step-major: row `t·n + i` is pursuer i at step t).
#[derive(Default)]
struct Acts {
    e: Vec<f32>,
    q: Vec<f32>,
    k: Vec<f32>,
    v: Vec<f32>,
    /// α [rows, n] (the own column 0).
    alpha: Vec<f32>,
    /// [e, x] [rows, ENC + VAL].
    z: Vec<f32>,
    h: Vec<f32>,
    value: Vec<f32>,
}

/// The critic: its parameters and their optimiser.
pub struct Critic {
    lay: Layout,
    /// Pursuers a step.
    pub n: usize,
    params: Vec<f32>,
    grad: Vec<f32>,
    opt: Adam,
    acts: Acts,
}

/// Fills `x` with PyTorch's default `nn.Linear` initialisation (uniform ±1/√fan_in).
fn init(x: &mut [f32], fan_in: usize, rng: &mut ChaCha8Rng) {
    let b = 1.0 / (fan_in as f32).sqrt();
    x.iter_mut().for_each(|v| *v = rng.random_range(-b..b));
}

impl Critic {
    /// A critic for `n` pursuers with observations `w` wide, its weights drawn from
    /// `seed`.
    pub fn new(n: usize, w: usize, lr: f64, seed: u64) -> Result<Critic, NetError> {
        if n < 2 {
            return Err(NetError(format!(
                "the attention critic needs at least 2 pursuers, not {n}"
            )));
        }
        let lay = Layout::of(w);
        let mut p = vec![0.0; lay.len];
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(7);
        init(&mut p[lay.enc_w..lay.q_w], w, &mut rng);
        init(&mut p[lay.q_w..lay.v_b], ENC, &mut rng);
        init(&mut p[lay.v_b..lay.h1_w], ENC, &mut rng);
        init(&mut p[lay.h1_w..lay.h2_w], ENC + VAL, &mut rng);
        init(&mut p[lay.h2_w..], HID, &mut rng);
        Ok(Critic {
            lay,
            n,
            grad: vec![0.0; lay.len],
            opt: Adam::new(lay.len, lr),
            params: p,
            acts: Acts::default(),
        })
    }

    pub fn set_lr(&mut self, lr: f64) {
        self.opt.lr = lr;
    }

    fn check(&self, obs: &[f32]) -> Result<usize, NetError> {
        let row = self.n * self.lay.w;
        if obs.is_empty() || !obs.len().is_multiple_of(row) {
            return Err(NetError(format!(
                "{} values are no whole number of steps of {} pursuers' observations {} wide",
                obs.len(),
                self.n,
                self.lay.w
            )));
        }
        Ok(obs.len() / row)
    }

    /// Every pursuer's value at every step of `obs` ([steps, n, w]), [steps · n].
    pub fn values(&mut self, obs: &[f32]) -> Result<Vec<f32>, NetError> {
        let steps = self.check(obs)?;
        forward(&self.params, self.lay, self.n, obs, steps, &mut self.acts);
        Ok(self.acts.value.clone())
    }

    /// The loss `loss` gives for the values of `obs` ([steps, n, w]) and its gradient
    /// (kept for [`Self::step`]); `loss` gets the values [steps · n] and fills
    /// ∂loss/∂value (zeroed) beside them.
    pub fn gradient(
        &mut self,
        obs: &[f32],
        loss: impl FnOnce(&[f32], &mut [f32]) -> f32,
    ) -> Result<f32, NetError> {
        let steps = self.check(obs)?;
        forward(&self.params, self.lay, self.n, obs, steps, &mut self.acts);
        let mut dv = vec![0.0; self.acts.value.len()];
        let l = loss(&self.acts.value, &mut dv);
        self.grad.fill(0.0);
        backward(
            &self.params,
            self.lay,
            self.n,
            obs,
            &self.acts,
            &dv,
            &mut self.grad,
        );
        Ok(l)
    }

    /// One step of Adam on the last gradient, clipped to an L2 norm of `max_norm`.
    pub fn step(&mut self, max_norm: f64) {
        let norm = self
            .grad
            .iter()
            .map(|g| f64::from(*g) * f64::from(*g))
            .sum::<f64>()
            .sqrt();
        if norm > max_norm && norm.is_finite() {
            let c = (max_norm / norm) as f32;
            self.grad.iter_mut().for_each(|g| *g *= c);
        }
        self.opt.step(&mut self.params, &self.grad, 0..0);
    }

    /// Parameters, Adam's moments and step count, for a checkpoint.
    pub fn state(&self) -> CriticState {
        CriticState {
            params: self.params.clone(),
            adam_m: self.opt.m.clone(),
            adam_v: self.opt.v.clone(),
            adam_t: self.opt.t,
        }
    }

    /// A critic that goes on from `s`.
    pub fn restore(n: usize, w: usize, lr: f64, s: &CriticState) -> Result<Critic, NetError> {
        let mut c = Critic::new(n, w, lr, 0)?;
        let len = c.lay.len;
        for (what, v) in [
            ("parameters", &s.params),
            ("Adam m", &s.adam_m),
            ("Adam v", &s.adam_v),
        ] {
            if v.len() != len {
                return Err(NetError(format!(
                    "critic {what}: {} values, a critic of observations {w} wide has {len}",
                    v.len()
                )));
            }
        }
        c.params.clone_from(&s.params);
        c.opt.m.clone_from(&s.adam_m);
        c.opt.v.clone_from(&s.adam_v);
        c.opt.t = s.adam_t;
        Ok(c)
    }

    #[cfg(test)]
    fn grad(&self) -> &[f32] {
        &self.grad
    }
}

/// What a checkpoint keeps of the critic.
#[derive(Debug, Clone, PartialEq)]
pub struct CriticState {
    pub params: Vec<f32>,
    pub adam_m: Vec<f32>,
    pub adam_v: Vec<f32>,
    pub adam_t: u64,
}

/// y = x·Wᵀ (+ b, ReLU): `rows`×`inp` into `rows`×`out`.
fn dense(
    y: &mut Vec<f32>,
    x: &[f32],
    w: &[f32],
    b: Option<&[f32]>,
    (rows, inp, out): (usize, usize, usize),
    relu: bool,
) {
    y.resize(rows * out, 0.0);
    matmul((rows, out, inp), y, out, false, (x, inp, 1), (w, 1, inp));
    for r in y.chunks_exact_mut(out) {
        if let Some(b) = b {
            r.iter_mut().zip(b).for_each(|(v, b)| *v += b);
        }
        if relu {
            r.iter_mut().for_each(|v| *v = v.max(0.0));
        }
    }
}

fn forward(p: &[f32], l: Layout, n: usize, obs: &[f32], steps: usize, a: &mut Acts) {
    let rows = steps * n;
    let w = l.w;
    dense(
        &mut a.e,
        obs,
        &p[l.enc_w..l.enc_b],
        Some(&p[l.enc_b..l.q_w]),
        (rows, w, ENC),
        true,
    );
    dense(
        &mut a.q,
        &a.e,
        &p[l.q_w..l.k_w],
        None,
        (rows, ENC, QK),
        false,
    );
    dense(
        &mut a.k,
        &a.e,
        &p[l.k_w..l.v_w],
        None,
        (rows, ENC, QK),
        false,
    );
    dense(
        &mut a.v,
        &a.e,
        &p[l.v_w..l.v_b],
        Some(&p[l.v_b..l.h1_w]),
        (rows, ENC, VAL),
        true,
    );
    let scale = 1.0 / (QK as f32).sqrt();
    a.alpha.resize(rows * n, 0.0);
    a.z.resize(rows * (ENC + VAL), 0.0);
    for t in 0..steps {
        for i in 0..n {
            let r = t * n + i;
            let qi = &a.q[r * QK..(r + 1) * QK];
            let al = &mut a.alpha[r * n..(r + 1) * n];
            let mut max = f32::NEG_INFINITY;
            for (j, s) in al.iter_mut().enumerate() {
                if j == i {
                    *s = 0.0;
                    continue;
                }
                let kj = &a.k[(t * n + j) * QK..(t * n + j + 1) * QK];
                *s = qi.iter().zip(kj).map(|(x, y)| x * y).sum::<f32>() * scale;
                max = max.max(*s);
            }
            let mut zsum = 0.0;
            for (j, s) in al.iter_mut().enumerate() {
                if j != i {
                    *s = (*s - max).exp();
                    zsum += *s;
                }
            }
            al.iter_mut().for_each(|s| *s /= zsum);
            let z = &mut a.z[r * (ENC + VAL)..(r + 1) * (ENC + VAL)];
            z[..ENC].copy_from_slice(&a.e[r * ENC..(r + 1) * ENC]);
            let x = &mut z[ENC..];
            x.fill(0.0);
            for (j, &aj) in al.iter().enumerate() {
                if j != i {
                    let vj = &a.v[(t * n + j) * VAL..(t * n + j + 1) * VAL];
                    x.iter_mut().zip(vj).for_each(|(x, v)| *x += aj * v);
                }
            }
        }
    }
    dense(
        &mut a.h,
        &a.z,
        &p[l.h1_w..l.h1_b],
        Some(&p[l.h1_b..l.h2_w]),
        (rows, ENC + VAL, HID),
        true,
    );
    dense(
        &mut a.value,
        &a.h,
        &p[l.h2_w..l.h2_b],
        Some(&p[l.h2_b..]),
        (rows, HID, 1),
        false,
    );
}

/// dW += dyᵀ·x (`out`×`inp`), db += Σ dy, and, if `dx`, dx (+)= dy·W (the weight at
/// `gw`, in `p` as in `g`).
fn dense_back(
    g: &mut [f32],
    (gw, gb): (usize, Option<usize>),
    p: &[f32],
    x: &[f32],
    dy: &[f32],
    (rows, inp, out): (usize, usize, usize),
    dx: Option<(&mut [f32], bool)>,
) {
    let pw = gw;
    matmul(
        (out, inp, rows),
        &mut g[gw..gw + out * inp],
        inp,
        true,
        (dy, 1, out),
        (x, inp, 1),
    );
    if let Some(gb) = gb {
        for r in dy.chunks_exact(out) {
            g[gb..gb + out].iter_mut().zip(r).for_each(|(g, d)| *g += d);
        }
    }
    if let Some((dx, acc)) = dx {
        matmul(
            (rows, inp, out),
            dx,
            inp,
            acc,
            (dy, out, 1),
            (&p[pw..pw + out * inp], inp, 1),
        );
    }
}

fn relu_back(d: &mut [f32], y: &[f32]) {
    d.iter_mut().zip(y).for_each(|(d, &y)| {
        if y <= 0.0 {
            *d = 0.0
        }
    });
}

fn backward(p: &[f32], l: Layout, n: usize, obs: &[f32], a: &Acts, dvalue: &[f32], g: &mut [f32]) {
    let rows = dvalue.len();
    let steps = rows / n;
    // The head.
    let mut dh = vec![0.0; rows * HID];
    dense_back(
        g,
        (l.h2_w, Some(l.h2_b)),
        p,
        &a.h,
        dvalue,
        (rows, HID, 1),
        Some((&mut dh, false)),
    );
    relu_back(&mut dh, &a.h);
    let mut dz = vec![0.0; rows * (ENC + VAL)];
    dense_back(
        g,
        (l.h1_w, Some(l.h1_b)),
        p,
        &a.z,
        &dh,
        (rows, ENC + VAL, HID),
        Some((&mut dz, false)),
    );
    // The attention: x_i = Σ_j α_ij v_j, α_ij = softmax_j(q_i·k_j / √D).
    let scale = 1.0 / (QK as f32).sqrt();
    let mut de = vec![0.0; rows * ENC];
    let mut dq = vec![0.0; rows * QK];
    let mut dk = vec![0.0; rows * QK];
    let mut dv = vec![0.0; rows * VAL];
    let mut ds = vec![0.0; n];
    for t in 0..steps {
        for i in 0..n {
            let r = t * n + i;
            let dzr = &dz[r * (ENC + VAL)..(r + 1) * (ENC + VAL)];
            de[r * ENC..(r + 1) * ENC]
                .iter_mut()
                .zip(&dzr[..ENC])
                .for_each(|(d, z)| *d += z);
            let dx = &dzr[ENC..];
            let al = &a.alpha[r * n..(r + 1) * n];
            let mut inner = 0.0;
            for j in 0..n {
                if j == i {
                    ds[j] = 0.0;
                    continue;
                }
                let rj = t * n + j;
                let vj = &a.v[rj * VAL..(rj + 1) * VAL];
                ds[j] = dx.iter().zip(vj).map(|(x, v)| x * v).sum();
                inner += al[j] * ds[j];
                dv[rj * VAL..(rj + 1) * VAL]
                    .iter_mut()
                    .zip(dx)
                    .for_each(|(d, x)| *d += al[j] * x);
            }
            for j in 0..n {
                if j == i {
                    continue;
                }
                let rj = t * n + j;
                let d = al[j] * (ds[j] - inner) * scale;
                let (qi, kj) = (&a.q[r * QK..(r + 1) * QK], &a.k[rj * QK..(rj + 1) * QK]);
                dq[r * QK..(r + 1) * QK]
                    .iter_mut()
                    .zip(kj)
                    .for_each(|(g, k)| *g += d * k);
                dk[rj * QK..(rj + 1) * QK]
                    .iter_mut()
                    .zip(qi)
                    .for_each(|(g, q)| *g += d * q);
            }
        }
    }
    relu_back(&mut dv, &a.v);
    dense_back(
        g,
        (l.v_w, Some(l.v_b)),
        p,
        &a.e,
        &dv,
        (rows, ENC, VAL),
        Some((&mut de, true)),
    );
    dense_back(
        g,
        (l.q_w, None),
        p,
        &a.e,
        &dq,
        (rows, ENC, QK),
        Some((&mut de, true)),
    );
    dense_back(
        g,
        (l.k_w, None),
        p,
        &a.e,
        &dk,
        (rows, ENC, QK),
        Some((&mut de, true)),
    );
    relu_back(&mut de, &a.e);
    dense_back(
        g,
        (l.enc_w, Some(l.enc_b)),
        p,
        obs,
        &de,
        (rows, l.w, ENC),
        None,
    );
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Tensor, Var};

    fn obs(steps: usize, n: usize, w: usize, seed: u64) -> Vec<f32> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..steps * n * w)
            .map(|_| rng.random_range(-1.5f32..1.5))
            .collect()
    }

    /// The same critic on candle, from the same flat parameters: values, and the gradient
    /// of Σ c_r·V_r by autodiff.
    fn candle_reference(
        p: &[f32],
        l: Layout,
        n: usize,
        obs: &[f32],
        c: &[f32],
    ) -> (Vec<f32>, Vec<f32>) {
        let dev = Device::Cpu;
        let rows = c.len();
        let steps = rows / n;
        let var = |a: usize, b: usize, shape: &[usize]| {
            Var::from_tensor(&Tensor::from_slice(&p[a..b], shape, &dev).unwrap()).unwrap()
        };
        let enc_w = var(l.enc_w, l.enc_b, &[ENC, l.w]);
        let enc_b = var(l.enc_b, l.q_w, &[ENC]);
        let q_w = var(l.q_w, l.k_w, &[QK, ENC]);
        let k_w = var(l.k_w, l.v_w, &[QK, ENC]);
        let v_w = var(l.v_w, l.v_b, &[VAL, ENC]);
        let v_b = var(l.v_b, l.h1_w, &[VAL]);
        let h1_w = var(l.h1_w, l.h1_b, &[HID, ENC + VAL]);
        let h1_b = var(l.h1_b, l.h2_w, &[HID]);
        let h2_w = var(l.h2_w, l.h2_b, &[1, HID]);
        let h2_b = var(l.h2_b, l.len, &[1]);
        let x = Tensor::from_slice(obs, (rows, l.w), &dev).unwrap();
        let lin = |x: &Tensor, w: &Var, b: Option<&Var>| {
            let y = x.matmul(&w.as_tensor().t().unwrap()).unwrap();
            match b {
                Some(b) => y.broadcast_add(b.as_tensor()).unwrap(),
                None => y,
            }
        };
        let e = lin(&x, &enc_w, Some(&enc_b)).relu().unwrap();
        let q = lin(&e, &q_w, None);
        let k = lin(&e, &k_w, None);
        let v = lin(&e, &v_w, Some(&v_b)).relu().unwrap();
        let mut xs = Vec::new();
        for t in 0..steps {
            for i in 0..n {
                let r = t * n + i;
                let others: Vec<usize> = (0..n).filter(|&j| j != i).map(|j| t * n + j).collect();
                let idx = Tensor::from_slice(
                    &others.iter().map(|&o| o as u32).collect::<Vec<_>>(),
                    others.len(),
                    &dev,
                )
                .unwrap();
                let kj = k.index_select(&idx, 0).unwrap();
                let vj = v.index_select(&idx, 0).unwrap();
                let qi = q.narrow(0, r, 1).unwrap();
                let s = (qi.matmul(&kj.t().unwrap()).unwrap() / (QK as f64).sqrt()).unwrap();
                // The softmax of primitive operations: its autodiff is exact (candle's
                // fused softmax_last_dim's gradient is not, here).
                let s = candle_nn::ops::softmax(&s, 1).unwrap();
                xs.push(s.matmul(&vj).unwrap());
            }
        }
        let xcat = Tensor::cat(&xs, 0).unwrap();
        let z = Tensor::cat(&[&e, &xcat], 1).unwrap();
        let h = lin(&z, &h1_w, Some(&h1_b)).relu().unwrap();
        let val = lin(&h, &h2_w, Some(&h2_b)).reshape(rows).unwrap();
        let cw = Tensor::from_slice(c, rows, &dev).unwrap();
        let loss = (&val * &cw).unwrap().sum_all().unwrap();
        let grads = loss.backward().unwrap();
        let mut g = vec![0.0f32; l.len];
        for (v, a) in [
            (&enc_w, l.enc_w),
            (&enc_b, l.enc_b),
            (&q_w, l.q_w),
            (&k_w, l.k_w),
            (&v_w, l.v_w),
            (&v_b, l.v_b),
            (&h1_w, l.h1_w),
            (&h1_b, l.h1_b),
            (&h2_w, l.h2_w),
            (&h2_b, l.h2_b),
        ] {
            // None: no path from the parameter to the loss (one neighbour: the softmax
            // over it is constant), a zero gradient.
            if let Some(t) = grads.get(v.as_tensor()) {
                let gv: Vec<f32> = t
                    .flatten_all()
                    .unwrap()
                    .to_dtype(DType::F32)
                    .unwrap()
                    .to_vec1()
                    .unwrap();
                g[a..a + gv.len()].copy_from_slice(&gv);
            }
        }
        (val.to_vec1().unwrap(), g)
    }

    #[test]
    fn values_and_gradients_are_candles_autodiff() {
        for (n, w) in [(3, 9), (4, 11), (2, 7)] {
            let steps = 5;
            let mut c = Critic::new(n, w, 1e-3, 3 + n as u64).unwrap();
            let o = obs(steps, n, w, 11 + n as u64);
            let coef: Vec<f32> = (0..steps * n)
                .map(|r| ((r * 7 % 5) as f32 - 2.0) * 0.3)
                .collect();
            let (want_v, want_g) = candle_reference(&c.params, c.lay, n, &o, &coef);
            let got_v = c.values(&o).unwrap();
            for (a, b) in got_v.iter().zip(&want_v) {
                assert!((a - b).abs() < 1e-5 * (1.0 + b.abs()), "{a} vs {b}");
            }
            c.gradient(&o, |v, dv| {
                dv.copy_from_slice(&coef);
                v.iter().zip(&coef).map(|(v, c)| v * c).sum()
            })
            .unwrap();
            let scale = want_g.iter().fold(0.0f32, |m, g| m.max(g.abs()));
            assert!(scale > 0.0);
            for (i, (a, b)) in c.grad().iter().zip(&want_g).enumerate() {
                assert!(
                    (a - b).abs() <= 1e-4 * scale + 1e-5 * b.abs(),
                    "n {n}: parameter {i}: {a} vs {b} (scale {scale})"
                );
            }
        }
    }

    #[test]
    fn a_step_fits_the_values_and_a_restored_critic_goes_on_alike() {
        let (n, w) = (3, 9);
        let o = obs(8, n, w, 5);
        let target: Vec<f32> = (0..8 * n).map(|r| (r as f32 * 0.37).sin()).collect();
        let mut c = Critic::new(n, w, 3e-3, 1).unwrap();
        let mse = |v: &[f32], dv: &mut [f32]| {
            let m = v.len() as f32;
            let mut l = 0.0;
            for ((d, v), t) in dv.iter_mut().zip(v).zip(&target) {
                *d = (v - t) / m;
                l += 0.5 * (v - t) * (v - t) / m;
            }
            l
        };
        let first = c.gradient(&o, mse).unwrap();
        c.step(10.0);
        for _ in 0..200 {
            c.gradient(&o, mse).unwrap();
            c.step(10.0);
        }
        let mut r = Critic::restore(n, w, 3e-3, &c.state()).unwrap();
        let last = c.gradient(&o, mse).unwrap();
        assert!(last < 0.2 * first, "{first} -> {last}");
        c.step(10.0);
        r.gradient(&o, mse).unwrap();
        r.step(10.0);
        assert_eq!(c.state(), r.state());
        assert!(Critic::restore(n, 11, 3e-3, &c.state()).is_err());
        assert!(c.values(&o[..o.len() - 1]).is_err());
    }
}
