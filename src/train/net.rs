//! The attention Q-network (REFERENCE.md, "Network") and one learning step.
//!
//! Parameter names and shapes are the authors' (PyTorch `nn.Linear`: weight [out, in]):
//! `layer1` f_e (2→128, per neighbour), `key` (128→64), `attention` (64+128+5→1),
//! `layer2` (5+128→128), `layer3`/`layer5` the advantage stream (128→64→24),
//! `layer4`/`layer6` the value stream (128→64→1).
//!
//! A learning step ([`Learner::learn`]) runs no tensor library: it is a hand-written
//! forward and backward pass over flat `f32` buffers, its matrix products by `gemm` on the
//! calling thread (layer3 and layer4 as one 128×128 product), then Adam on the same
//! buffers. Each network makes one pass over [next_obs; obs]; the target network's stops at
//! the attention on obs, the only thing of it the KL needs. At batch 128 and K = 2 a step
//! costs about 1.1 ms on one core of the 2-core development machine (bench
//! `train/learn_step_batch_128`, the replay's sample and update included), against 4.4 to
//! 5.6 ms for the step on candle's autodiff it replaced; two thirds of it are the ~35 M
//! multiply-adds of the matrix products. [`QNet`], the candle forward, stays as the
//! reference, in the tests only (candle is a dev-dependency): they check the hand-written
//! gradients against its autodiff.

#[cfg(test)]
use candle_core::{Module, Tensor};
#[cfg(test)]
use candle_nn::{linear, Linear, VarBuilder};

use crate::policy::export::NetWeights;

/// Width of the local part of an observation.
pub const LOCAL: usize = 5;
/// Actions: the 24 (λ, η) pairs.
pub const ACTIONS: usize = 24;
const EMBED: usize = 128;
const KEY: usize = 64;
const HIDDEN: usize = 128;
const STREAM: usize = 64;

/// The network on candle: the reference forward pass (the learning step's until the
/// hand-written one replaced it), against whose autodiff the tests check the learner.
#[cfg(test)]
pub struct QNet {
    layer1: Linear,
    key: Linear,
    attention: Linear,
    layer2: Linear,
    layer3: Linear,
    layer4: Linear,
    layer5: Linear,
    layer6: Linear,
    mean_embedding: bool,
}

#[cfg(test)]
impl QNet {
    /// Creates (or looks up) the parameters under `vb`; `mean_embedding` averages the
    /// neighbours instead of attending (the attention layer is then unused).
    pub fn new(vb: VarBuilder, mean_embedding: bool) -> candle_core::Result<QNet> {
        Ok(QNet {
            layer1: linear(2, EMBED, vb.pp("layer1"))?,
            key: linear(EMBED, KEY, vb.pp("key"))?,
            attention: linear(KEY + EMBED + LOCAL, 1, vb.pp("attention"))?,
            layer2: linear(LOCAL + EMBED, HIDDEN, vb.pp("layer2"))?,
            layer3: linear(HIDDEN, STREAM, vb.pp("layer3"))?,
            layer4: linear(HIDDEN, STREAM, vb.pp("layer4"))?,
            layer5: linear(STREAM, ACTIONS, vb.pp("layer5"))?,
            layer6: linear(STREAM, 1, vb.pp("layer6"))?,
            mean_embedding,
        })
    }

    /// Q values [B, 24] and attention [B, K] for observations [B, 5 + 2K].
    ///
    /// The neighbours are laid out neighbour-major, row `j·B + i` being neighbour `j` of
    /// sample `i`: every product is then one 2-D matrix product and every per-neighbour
    /// slice a contiguous block, which keeps its many small operations cheap on the CPU
    /// (candle's reductions over a middle axis are slow).
    pub fn forward(&self, obs: &Tensor) -> candle_core::Result<(Tensor, Tensor)> {
        let (b, w) = obs.dims2()?;
        if w < LOCAL + 2 || !(w - LOCAL).is_multiple_of(2) {
            return Err(candle_core::Error::Msg(format!(
                "observations of width {w}: the network needs 5 + 2K, K ≥ 1"
            )));
        }
        let k = (w - LOCAL) / 2;
        let local = obs.narrow(1, 0, LOCAL)?;
        let columns = (0..k)
            .map(|j| obs.narrow(1, LOCAL + 2 * j, 2))
            .collect::<candle_core::Result<Vec<_>>>()?;
        let e = self.layer1.forward(&Tensor::cat(&columns, 0)?)?.relu()?; // [K·B, 128]
        let e_j = (0..k)
            .map(|j| e.narrow(0, j * b, b))
            .collect::<candle_core::Result<Vec<_>>>()?;
        let alpha_j: Vec<Tensor> = if self.mean_embedding {
            let uniform = Tensor::full(1.0 / k as f32, (b, 1), obs.device())?;
            vec![uniform; k]
        } else {
            let mean_e = (sum(&e_j)? / k as f64)?; // [B, 128]
            let key = self.key.forward(&e)?.relu()?; // [K·B, 64]
            let att_in = Tensor::cat(
                &[
                    key,
                    Tensor::cat(&vec![mean_e; k], 0)?,
                    Tensor::cat(&vec![local.clone(); k], 0)?,
                ],
                1,
            )?;
            let scores = self.attention.forward(&att_in)?; // [K·B, 1]
            let s_j = (0..k)
                .map(|j| scores.narrow(0, j * b, b))
                .collect::<candle_core::Result<Vec<_>>>()?;
            // Softmax over the neighbours; the shift by the maximum changes no value or
            // gradient, so it is left out of the graph.
            let mut max = s_j[0].detach();
            for s in &s_j[1..] {
                max = max.maximum(&s.detach())?;
            }
            let ex = s_j
                .iter()
                .map(|s| (s - &max)?.exp())
                .collect::<candle_core::Result<Vec<_>>>()?;
            let z = sum(&ex)?;
            ex.iter()
                .map(|x| x / &z)
                .collect::<candle_core::Result<Vec<_>>>()?
        };
        let weighted = sum(&e_j
            .iter()
            .zip(&alpha_j)
            .map(|(e, a)| e.broadcast_mul(a))
            .collect::<candle_core::Result<Vec<_>>>()?)?; // [B, 128]
        let h = self
            .layer2
            .forward(&Tensor::cat(&[local, weighted], 1)?)?
            .relu()?;
        let adv = self.layer5.forward(&self.layer3.forward(&h)?.relu()?)?;
        let val = self.layer6.forward(&self.layer4.forward(&h)?.relu()?)?;
        let q = adv
            .broadcast_sub(&adv.mean_keepdim(1)?)?
            .broadcast_add(&val)?;
        Ok((q, Tensor::cat(&alpha_j, 1)?))
    }
}

/// The element-wise sum of equally shaped tensors (at least one).
#[cfg(test)]
fn sum(ts: &[Tensor]) -> candle_core::Result<Tensor> {
    let mut acc = ts[0].clone();
    for t in &ts[1..] {
        acc = (acc + t)?;
    }
    Ok(acc)
}

/// What the learner refuses: weights or observations of the wrong shape.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{0}")]
pub struct NetError(pub String);

type Result<T> = std::result::Result<T, NetError>;

/// A batch of transitions, row-major.
pub struct Batch {
    pub obs: Vec<f32>,
    pub actions: Vec<u32>,
    pub rewards: Vec<f32>,
    pub next_obs: Vec<f32>,
    /// 1 when the pursuer's episode ended with this transition.
    pub done: Vec<f32>,
    /// Importance-sampling weights of the prioritised replay.
    pub weights: Vec<f32>,
    /// Observation width, 5 + 2K.
    pub width: usize,
}

/// Hyper-parameters of the learner (the reference's by default).
#[derive(Debug, Clone)]
pub struct LearnerConfig {
    pub gamma: f64,
    pub lr: f64,
    /// Weight of KL(α_target ‖ α_online) in the loss; 0 for the `no-kl` comparison.
    pub kl_weight: f64,
    /// Average the neighbour embeddings instead of attending (DACOOP, ME).
    pub mean_embedding: bool,
}

impl Default for LearnerConfig {
    fn default() -> Self {
        LearnerConfig {
            gamma: 0.99,
            lr: 3e-5,
            kl_weight: 0.05,
            mean_embedding: false,
        }
    }
}

/// What one learning step measured.
#[derive(Debug, Clone)]
pub struct StepReport {
    pub loss: f32,
    /// KL(α_target ‖ α_online) of the attention scores on the batch, mean over its
    /// samples: the regulariser's value, computed (and logged) for every algorithm that
    /// attends, whether or not its loss has the term; 0 with mean embedding.
    pub kl: f32,
    /// |TD error| per transition, for the replay's priorities.
    pub td_abs: Vec<f32>,
}

/// Everything a learner needs to go on exactly where it stopped.
#[derive(Debug, Clone, PartialEq)]
pub struct LearnerState {
    pub online: NetWeights,
    pub target: NetWeights,
    /// Adam's first and second moments per parameter, and its step count.
    pub adam_m: NetWeights,
    pub adam_v: NetWeights,
    pub adam_t: u64,
}

// ---------------------------------------------------------------------------------------
// The hand-written network: forward, backward and Adam over one flat buffer of parameters.
// ---------------------------------------------------------------------------------------

/// Width of the attention layer's input: key, mean embedding, local.
const ATT_IN: usize = KEY + EMBED + LOCAL;
/// Width of layer2's input: local, attention-weighted embedding.
const U: usize = LOCAL + EMBED;

// Offsets of the parameters in the flat buffer. layer3 and layer4 sit side by side (weights,
// then biases), so that the two streams' first layers are one 128×128 product.
const W1: usize = 0;
const B1: usize = W1 + EMBED * 2;
const WK: usize = B1 + EMBED;
const BK: usize = WK + KEY * EMBED;
const WA: usize = BK + KEY;
const BA: usize = WA + ATT_IN;
const W2: usize = BA + 1;
const B2: usize = W2 + HIDDEN * U;
const W34: usize = B2 + HIDDEN;
const B34: usize = W34 + 2 * STREAM * HIDDEN;
const W5: usize = B34 + 2 * STREAM;
const B5: usize = W5 + ACTIONS * STREAM;
const W6: usize = B5 + ACTIONS;
const B6: usize = W6 + STREAM;
const N_PARAMS: usize = B6 + 1;

/// Each parameter's name (the authors'), shape and offset in the flat buffer.
const SLOTS: [(&str, &[usize], usize); 16] = [
    ("layer1.weight", &[EMBED, 2], W1),
    ("layer1.bias", &[EMBED], B1),
    ("key.weight", &[KEY, EMBED], WK),
    ("key.bias", &[KEY], BK),
    ("attention.weight", &[1, ATT_IN], WA),
    ("attention.bias", &[1], BA),
    ("layer2.weight", &[HIDDEN, U], W2),
    ("layer2.bias", &[HIDDEN], B2),
    ("layer3.weight", &[STREAM, HIDDEN], W34),
    ("layer4.weight", &[STREAM, HIDDEN], W34 + STREAM * HIDDEN),
    ("layer3.bias", &[STREAM], B34),
    ("layer4.bias", &[STREAM], B34 + STREAM),
    ("layer5.weight", &[ACTIONS, STREAM], W5),
    ("layer5.bias", &[ACTIONS], B5),
    ("layer6.weight", &[1, STREAM], W6),
    ("layer6.bias", &[1], B6),
];

/// The parameters a mean-embedding network never uses (key and attention, contiguous):
/// they get no gradient, and Adam leaves them and their moments alone, as it did when the
/// gradients came from autodiff.
const UNUSED_WITH_MEAN: std::ops::Range<usize> = WK..W2;

/// `w` in the flat layout; errors name a missing or misshapen parameter.
fn flat_of(w: &NetWeights) -> Result<Vec<f32>> {
    let mut p = vec![0.0; N_PARAMS];
    for (name, shape, at) in SLOTS {
        let (s, data) = w
            .tensors
            .get(name)
            .ok_or_else(|| NetError(format!("no parameter {name}")))?;
        let len: usize = shape.iter().product();
        if s.as_slice() != shape || data.len() != len {
            return Err(NetError(format!(
                "parameter {name}: shape {s:?}, the network has {shape:?}"
            )));
        }
        p[at..at + len].copy_from_slice(data);
    }
    Ok(p)
}

/// A flat buffer as named tensors.
fn weights_of(p: &[f32]) -> NetWeights {
    let tensors = SLOTS
        .iter()
        .map(|&(name, shape, at)| {
            let len: usize = shape.iter().product();
            (name.to_string(), (shape.to_vec(), p[at..at + len].to_vec()))
        })
        .collect();
    NetWeights { tensors }
}

fn moment_of(w: &NetWeights, into: &mut [f32]) -> Result<()> {
    for (name, shape, at) in SLOTS {
        let len: usize = shape.iter().product();
        match w.tensors.get(name) {
            Some((_, data)) if data.len() == len => into[at..at + len].copy_from_slice(data),
            Some((_, data)) => {
                return Err(NetError(format!(
                    "Adam moment {name}: {} values, the parameter has {len}",
                    data.len()
                )))
            }
            None => return Err(NetError(format!("no Adam moment {name}"))),
        }
    }
    Ok(())
}

/// K for observations `w` wide, or the error the network gives for them.
fn neighbours(w: usize) -> Result<usize> {
    if w < LOCAL + 2 || !(w - LOCAL).is_multiple_of(2) {
        return Err(NetError(format!(
            "observations of width {w}: the network needs 5 + 2K, K ≥ 1"
        )));
    }
    Ok((w - LOCAL) / 2)
}

/// `dst` (m×n, row stride `ldd`) = `dst` if `acc` (else 0) + A·B, where A(i, l) is
/// `a[i·ars + l·acs]` and B(l, j) is `b[l·brs + j·bcs]`: any transposition is a choice of
/// strides. One thread, so the same inputs give the same bits.
pub(crate) fn matmul(
    (m, n, k): (usize, usize, usize),
    dst: &mut [f32],
    ldd: usize,
    acc: bool,
    (a, ars, acs): (&[f32], usize, usize),
    (b, brs, bcs): (&[f32], usize, usize),
) {
    if m == 0 || n == 0 {
        return;
    }
    assert!(dst.len() >= (m - 1) * ldd + n && ldd >= n);
    if k == 0 {
        if !acc {
            for r in 0..m {
                dst[r * ldd..r * ldd + n].fill(0.0);
            }
        }
        return;
    }
    assert!(a.len() > (m - 1) * ars + (k - 1) * acs);
    assert!(b.len() > (k - 1) * brs + (n - 1) * bcs);
    // SAFETY: the asserts above keep every element gemm reads or writes inside the slices;
    // `dst` is borrowed mutably, so it aliases neither input.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            ldd as isize,
            acc,
            a.as_ptr(),
            acs as isize,
            ars as isize,
            b.as_ptr(),
            bcs as isize,
            brs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        )
    }
}

/// x·W^T for rows `x` (`rows`×`inp`, row stride `ldx`) and a weight `w` (`out`×`inp`), into
/// `y` (`rows`×`out`).
fn linear_nt(y: &mut [f32], x: &[f32], ldx: usize, w: &[f32], rows: usize, inp: usize, out: usize) {
    matmul((rows, out, inp), y, out, false, (x, ldx, 1), (w, 1, inp));
}

/// Adds the bias to every row of `y` (`out` wide) and, if `relu`, clamps at zero.
fn bias_act(y: &mut [f32], b: &[f32], relu: bool) {
    for row in y.chunks_exact_mut(b.len()) {
        if relu {
            for (v, &bb) in row.iter_mut().zip(b) {
                let s = *v + bb;
                *v = if s > 0.0 { s } else { 0.0 };
            }
        } else {
            row.iter_mut().zip(b).for_each(|(v, &bb)| *v += bb);
        }
    }
}

/// `acc[c] += Σ_r y[r·ld + c]` over `rows` rows of `acc.len()` values.
fn col_sums(acc: &mut [f32], y: &[f32], rows: usize, ld: usize) {
    let n = acc.len();
    for r in 0..rows {
        for (a, &v) in acc.iter_mut().zip(&y[r * ld..r * ld + n]) {
            *a += v;
        }
    }
}

/// Zeroes the gradient `d` where the ReLU's output `y` is not positive.
fn relu_back(d: &mut [f32], y: &[f32]) {
    for (g, &v) in d.iter_mut().zip(y) {
        *g = if v > 0.0 { *g } else { 0.0 };
    }
}

/// a·b over eight running sums (so that it vectorises), then their sum.
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut acc = [0.0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for l in 0..8 {
            acc[l] += x[l] * y[l];
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// One forward pass's activations, kept for the backward pass. Rows are samples; the
/// neighbour rows are sample-major (row `i·K + j` is neighbour `j` of sample `i`).
#[derive(Default)]
struct Acts {
    k: usize,
    /// Neighbour inputs [R·K, 2].
    x: Vec<f32>,
    /// Embeddings f_e [R·K, 128].
    e: Vec<f32>,
    /// Keys [R·K, 64].
    key: Vec<f32>,
    /// Mean embedding [R, 128].
    mean_e: Vec<f32>,
    /// Attention [R, K].
    alpha: Vec<f32>,
    /// layer2's input, local and weighted embedding [F, 133].
    u: Vec<f32>,
    /// [F, 128].
    h: Vec<f32>,
    /// The two streams' hidden layers side by side [F, 64 + 64].
    a34: Vec<f32>,
    /// Q [F, 24].
    q: Vec<f32>,
}

/// The network `p` on `rows` observations `obs` (`w` wide): attention for all of them, Q
/// for the first `full` only (the rest are there for their attention).
fn forward(
    p: &[f32],
    obs: &[f32],
    w: usize,
    rows: usize,
    full: usize,
    mean_embedding: bool,
    a: &mut Acts,
) {
    let k = (w - LOCAL) / 2;
    let rk = rows * k;
    a.k = k;
    a.x.resize(rk * 2, 0.0);
    for r in 0..rows {
        a.x[r * 2 * k..(r + 1) * 2 * k].copy_from_slice(&obs[r * w + LOCAL..(r + 1) * w]);
    }
    // layer1, 2 → 128: two products a unit.
    let (w1, b1) = (&p[W1..B1], &p[B1..WK]);
    let c0: Vec<f32> = (0..EMBED).map(|o| w1[2 * o]).collect();
    let c1: Vec<f32> = (0..EMBED).map(|o| w1[2 * o + 1]).collect();
    a.e.resize(rk * EMBED, 0.0);
    for (row, x) in a.e.chunks_exact_mut(EMBED).zip(a.x.chunks_exact(2)) {
        for o in 0..EMBED {
            let s = x[0] * c0[o] + x[1] * c1[o] + b1[o];
            row[o] = if s > 0.0 { s } else { 0.0 };
        }
    }
    a.alpha.resize(rows * k, 0.0);
    if mean_embedding {
        a.alpha.fill(1.0 / k as f32);
    } else {
        let inv_k = (1.0 / k as f64) as f32;
        a.mean_e.resize(rows * EMBED, 0.0);
        for (m, es) in a
            .mean_e
            .chunks_exact_mut(EMBED)
            .zip(a.e.chunks_exact(k * EMBED))
        {
            m.copy_from_slice(&es[..EMBED]);
            for e in es.chunks_exact(EMBED).skip(1) {
                m.iter_mut().zip(e).for_each(|(m, e)| *m += e);
            }
            m.iter_mut().for_each(|m| *m *= inv_k);
        }
        a.key.resize(rk * KEY, 0.0);
        linear_nt(&mut a.key, &a.e, EMBED, &p[WK..BK], rk, EMBED, KEY);
        bias_act(&mut a.key, &p[BK..WA], true);
        let wa = &p[WA..BA];
        let (wa_key, wa_mean, wa_local) = (&wa[..KEY], &wa[KEY..KEY + EMBED], &wa[KEY + EMBED..]);
        for r in 0..rows {
            // The part of the score every neighbour shares (softmax ignores it, but it is
            // computed as the layer has it).
            let shared = dot(&a.mean_e[r * EMBED..(r + 1) * EMBED], wa_mean)
                + dot(&obs[r * w..r * w + LOCAL], wa_local)
                + p[BA];
            let s = &mut a.alpha[r * k..(r + 1) * k];
            for (j, s) in s.iter_mut().enumerate() {
                *s = dot(&a.key[(r * k + j) * KEY..(r * k + j + 1) * KEY], wa_key) + shared;
            }
            let max = s.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let mut z = 0.0;
            for s in s.iter_mut() {
                *s = (*s - max).exp();
                z += *s;
            }
            s.iter_mut().for_each(|s| *s /= z);
        }
    }
    a.u.resize(full * U, 0.0);
    for r in 0..full {
        let u = &mut a.u[r * U..(r + 1) * U];
        u[..LOCAL].copy_from_slice(&obs[r * w..r * w + LOCAL]);
        let weighted = &mut u[LOCAL..];
        let es = &a.e[r * k * EMBED..(r + 1) * k * EMBED];
        let al = &a.alpha[r * k..(r + 1) * k];
        weighted
            .iter_mut()
            .zip(&es[..EMBED])
            .for_each(|(v, e)| *v = e * al[0]);
        for (e, &aj) in es.chunks_exact(EMBED).zip(al).skip(1) {
            weighted.iter_mut().zip(e).for_each(|(v, e)| *v += e * aj);
        }
    }
    a.h.resize(full * HIDDEN, 0.0);
    linear_nt(&mut a.h, &a.u, U, &p[W2..B2], full, U, HIDDEN);
    bias_act(&mut a.h, &p[B2..W34], true);
    a.a34.resize(full * 2 * STREAM, 0.0);
    linear_nt(
        &mut a.a34,
        &a.h,
        HIDDEN,
        &p[W34..B34],
        full,
        HIDDEN,
        2 * STREAM,
    );
    bias_act(&mut a.a34, &p[B34..W5], true);
    a.q.resize(full * ACTIONS, 0.0);
    linear_nt(
        &mut a.q,
        &a.a34,
        2 * STREAM,
        &p[W5..B5],
        full,
        STREAM,
        ACTIONS,
    );
    bias_act(&mut a.q, &p[B5..W6], false);
    let (w6, b6) = (&p[W6..B6], p[B6]);
    let inv_actions = (1.0 / ACTIONS as f64) as f32;
    for (q, hid) in
        a.q.chunks_exact_mut(ACTIONS)
            .zip(a.a34.chunks_exact(2 * STREAM))
    {
        let val = dot(&hid[STREAM..], w6) + b6;
        let mean = q.iter().sum::<f32>() * inv_actions;
        q.iter_mut().for_each(|q| *q = *q - mean + val);
    }
}

/// The integrated embedding e_i = Σ_j α_ji e_ji of each of `obs`' rows (`width` wide):
/// the attention-weighted neighbour embedding layer2 reads beside the local part (the
/// mean embedding for a mean-embedding network, whose exported attention is zero and so
/// uniform), 128 numbers a row, row after row. The paper's TABLE variation measures how it
/// moves between team sizes.
pub fn integrated_embeddings(w: &NetWeights, obs: &[f32], width: usize) -> Result<Vec<f32>> {
    neighbours(width)?;
    if !obs.len().is_multiple_of(width) {
        return Err(NetError(format!(
            "{} values are no whole number of observations {width} wide",
            obs.len()
        )));
    }
    let p = flat_of(w)?;
    let n = obs.len() / width;
    let mut a = Acts::default();
    forward(&p, obs, width, n, n, false, &mut a);
    let mut out = Vec::with_capacity(n * EMBED);
    for u in a.u.chunks_exact(U) {
        out.extend_from_slice(&u[LOCAL..]);
    }
    Ok(out)
}

/// Width of [`integrated_embeddings`]' rows.
pub const EMBEDDING: usize = EMBED;

/// Gradient buffers of the backward pass, kept between steps.
#[derive(Default)]
struct Grads {
    dq: Vec<f32>,
    da34: Vec<f32>,
    dh: Vec<f32>,
    dw: Vec<f32>,
    de: Vec<f32>,
    dkey: Vec<f32>,
    ds: Vec<f32>,
    dsum: Vec<f32>,
}

/// Accumulates into `g` (flat layout, zeroed by the caller) the gradient of the loss for
/// the `n` samples whose activations start at row `at` of `a`, given ∂loss/∂Q in `b.dq`
/// [n, 24] (turned into ∂loss/∂A in place) and ∂loss/∂α `dalpha` [n, K] (the KL term's;
/// unused with mean embedding). ReLU passes no gradient where its output is 0, PyTorch's
/// rule (candle's autodiff passed it where the input was exactly 0).
#[allow(clippy::too_many_arguments)]
fn backward(
    p: &[f32],
    a: &Acts,
    at: usize,
    n: usize,
    dalpha: &[f32],
    mean_embedding: bool,
    b: &mut Grads,
    g: &mut [f32],
) {
    let k = a.k;
    let nk = n * k;
    let u = &a.u[at * U..(at + n) * U];
    let h = &a.h[at * HIDDEN..(at + n) * HIDDEN];
    let a34 = &a.a34[at * 2 * STREAM..(at + n) * 2 * STREAM];
    let e = &a.e[at * k * EMBED..(at + n) * k * EMBED];
    let x = &a.x[at * k * 2..(at + n) * k * 2];
    let alpha = &a.alpha[at * k..(at + n) * k];

    // The dueling head: Q = A − mean(A) + V.
    let inv_actions = (1.0 / ACTIONS as f64) as f32;
    b.da34.resize(n * 2 * STREAM, 0.0);
    let w6 = &p[W6..B6];
    for (i, dq) in b.dq.chunks_exact_mut(ACTIONS).enumerate() {
        let dval: f32 = dq.iter().sum();
        let dmean = dval * inv_actions;
        dq.iter_mut().for_each(|d| *d -= dmean);
        g[B6] += dval;
        let hid = &a34[i * 2 * STREAM..(i + 1) * 2 * STREAM];
        let d4 = &mut b.da34[i * 2 * STREAM + STREAM..(i + 1) * 2 * STREAM];
        for ((gw, d), (&wv, &hv)) in g[W6..B6]
            .iter_mut()
            .zip(d4.iter_mut())
            .zip(w6.iter().zip(&hid[STREAM..]))
        {
            *gw += dval * hv;
            *d = dval * wv;
        }
    }
    let dadv = &b.dq;
    // layer5: ∂W = dAᵀ·a3, ∂a3 = dA·W.
    matmul(
        (ACTIONS, STREAM, n),
        &mut g[W5..B5],
        STREAM,
        true,
        (dadv, 1, ACTIONS),
        (a34, 2 * STREAM, 1),
    );
    col_sums(&mut g[B5..W6], dadv, n, ACTIONS);
    matmul(
        (n, STREAM, ACTIONS),
        &mut b.da34,
        2 * STREAM,
        false,
        (dadv, ACTIONS, 1),
        (&p[W5..B5], STREAM, 1),
    );
    relu_back(&mut b.da34, a34);
    // layer3 and layer4.
    matmul(
        (2 * STREAM, HIDDEN, n),
        &mut g[W34..B34],
        HIDDEN,
        true,
        (&b.da34, 1, 2 * STREAM),
        (h, HIDDEN, 1),
    );
    col_sums(&mut g[B34..W5], &b.da34, n, 2 * STREAM);
    b.dh.resize(n * HIDDEN, 0.0);
    matmul(
        (n, HIDDEN, 2 * STREAM),
        &mut b.dh,
        HIDDEN,
        false,
        (&b.da34, 2 * STREAM, 1),
        (&p[W34..B34], HIDDEN, 1),
    );
    relu_back(&mut b.dh, h);
    // layer2; the local inputs need no gradient, the weighted embedding does.
    matmul(
        (HIDDEN, U, n),
        &mut g[W2..B2],
        U,
        true,
        (&b.dh, 1, HIDDEN),
        (u, U, 1),
    );
    col_sums(&mut g[B2..W34], &b.dh, n, HIDDEN);
    b.dw.resize(n * EMBED, 0.0);
    matmul(
        (n, EMBED, HIDDEN),
        &mut b.dw,
        EMBED,
        false,
        (&b.dh, HIDDEN, 1),
        (&p[W2 + LOCAL..B2], U, 1),
    );
    // The weighted sum Σ_j α_j e_j, and through α the softmax and the attention layer.
    b.de.resize(nk * EMBED, 0.0);
    for i in 0..n {
        let dw = &b.dw[i * EMBED..(i + 1) * EMBED];
        for j in 0..k {
            let aj = alpha[i * k + j];
            let de = &mut b.de[(i * k + j) * EMBED..(i * k + j + 1) * EMBED];
            de.iter_mut().zip(dw).for_each(|(d, w)| *d = w * aj);
        }
    }
    if !mean_embedding {
        let key = &a.key[at * k * KEY..(at + n) * k * KEY];
        let mean_e = &a.mean_e[at * EMBED..(at + n) * EMBED];
        let wa = &p[WA..BA];
        b.ds.resize(nk, 0.0);
        b.dsum.resize(n, 0.0);
        for i in 0..n {
            let dw = &b.dw[i * EMBED..(i + 1) * EMBED];
            let al = &alpha[i * k..(i + 1) * k];
            let ds = &mut b.ds[i * k..(i + 1) * k];
            for j in 0..k {
                ds[j] =
                    dot(dw, &e[(i * k + j) * EMBED..(i * k + j + 1) * EMBED]) + dalpha[i * k + j];
            }
            let inner: f32 = al.iter().zip(ds.iter()).map(|(a, d)| a * d).sum();
            ds.iter_mut()
                .zip(al)
                .for_each(|(d, &a)| *d = a * (*d - inner));
            b.dsum[i] = ds.iter().sum();
        }
        // The attention layer over [key, mean embedding, local].
        let (gwa, gba) = g[WA..W2].split_at_mut(ATT_IN);
        for (r, &d) in b.ds.iter().enumerate() {
            let kr = &key[r * KEY..(r + 1) * KEY];
            gwa[..KEY]
                .iter_mut()
                .zip(kr)
                .for_each(|(gw, &kv)| *gw += d * kv);
        }
        for i in 0..n {
            let d = b.dsum[i];
            let m = &mean_e[i * EMBED..(i + 1) * EMBED];
            gwa[KEY..KEY + EMBED]
                .iter_mut()
                .zip(m)
                .for_each(|(gw, &mv)| *gw += d * mv);
            let local = &u[i * U..i * U + LOCAL];
            gwa[KEY + EMBED..]
                .iter_mut()
                .zip(local)
                .for_each(|(gw, &lv)| *gw += d * lv);
            gba[0] += d;
        }
        b.dkey.resize(nk * KEY, 0.0);
        for (r, dk) in b.dkey.chunks_exact_mut(KEY).enumerate() {
            let d = b.ds[r];
            dk.iter_mut().zip(&wa[..KEY]).for_each(|(v, &w)| *v = d * w);
        }
        relu_back(&mut b.dkey, key);
        // key: ∂W = dKᵀ·e, ∂e += dK·W.
        matmul(
            (KEY, EMBED, nk),
            &mut g[WK..BK],
            EMBED,
            true,
            (&b.dkey, 1, KEY),
            (e, EMBED, 1),
        );
        col_sums(&mut g[BK..WA], &b.dkey, nk, KEY);
        matmul(
            (nk, EMBED, KEY),
            &mut b.de,
            EMBED,
            true,
            (&b.dkey, KEY, 1),
            (&p[WK..BK], EMBED, 1),
        );
        // The mean embedding, shared by the K scores.
        let inv_k = (1.0 / k as f64) as f32;
        let wa_mean = &wa[KEY..KEY + EMBED];
        for i in 0..n {
            let d = b.dsum[i] * inv_k;
            for j in 0..k {
                let de = &mut b.de[(i * k + j) * EMBED..(i * k + j + 1) * EMBED];
                de.iter_mut().zip(wa_mean).for_each(|(v, &w)| *v += d * w);
            }
        }
    }
    relu_back(&mut b.de, e);
    // layer1, 2 → 128.
    let (mut c0, mut c1) = ([0.0f32; EMBED], [0.0f32; EMBED]);
    let (gw1, gb1) = g[W1..WK].split_at_mut(2 * EMBED);
    for (de, x) in b.de.chunks_exact(EMBED).zip(x.chunks_exact(2)) {
        for o in 0..EMBED {
            c0[o] += de[o] * x[0];
            c1[o] += de[o] * x[1];
            gb1[o] += de[o];
        }
    }
    for o in 0..EMBED {
        gw1[2 * o] += c0[o];
        gw1[2 * o + 1] += c1[o];
    }
}

/// Adam as PyTorch has it (β 0.9, 0.999, ε 1e-8, no weight decay), with its state out in
/// the open for checkpoints: one plain loop over the flat parameters.
pub(crate) struct Adam {
    pub(crate) lr: f64,
    pub(crate) t: u64,
    pub(crate) m: Vec<f32>,
    pub(crate) v: Vec<f32>,
}

impl Adam {
    const B1: f32 = 0.9;
    const B2: f32 = 0.999;
    const EPS: f32 = 1e-8;

    /// Fresh moments for `n` parameters.
    pub(crate) fn new(n: usize, lr: f64) -> Adam {
        Adam {
            lr,
            t: 0,
            m: vec![0.0; n],
            v: vec![0.0; n],
        }
    }

    /// One step of the parameters `p`, whose gradient is `g`, but for those in `skip`.
    pub(crate) fn step(&mut self, p: &mut [f32], g: &[f32], skip: std::ops::Range<usize>) {
        self.t += 1;
        let bc1 = 1.0 - Self::B1.powi(self.t as i32);
        let bc2_sqrt = (1.0 - Self::B2.powi(self.t as i32)).sqrt();
        let step = self.lr as f32 / bc1;
        for r in [0..skip.start, skip.end..p.len()] {
            let (p, g) = (&mut p[r.clone()], &g[r.clone()]);
            let (m, v) = (&mut self.m[r.clone()], &mut self.v[r.clone()]);
            for j in 0..p.len() {
                m[j] = flush(Self::B1 * m[j] + (1.0 - Self::B1) * g[j]);
                v[j] = flush(Self::B2 * v[j] + (1.0 - Self::B2) * g[j] * g[j]);
                p[j] -= step * m[j] / (v[j].sqrt() / bc2_sqrt + Self::EPS);
            }
        }
    }
}

/// A subnormal moment as zero. The moments of a parameter whose gradient stays zero (a
/// dead unit) decay geometrically through the subnormal range, where every CPU operation
/// on them is many times slower: without this, Adam took a sixth of a learning step late
/// in a run. A moment below 1.2e-38 moves no parameter anyway (ε is 1e-8).
fn flush(x: f32) -> f32 {
    if x.abs() < f32::MIN_POSITIVE {
        0.0
    } else {
        x
    }
}

/// The online and target networks and the optimiser.
pub struct Learner {
    pub cfg: LearnerConfig,
    online: Vec<f32>,
    target: Vec<f32>,
    opt: Adam,
    /// The last step's gradient, flat.
    grad: Vec<f32>,
    work: Work,
}

/// The buffers of a learning step, kept so that a step allocates nothing.
#[derive(Default)]
struct Work {
    input: Vec<f32>,
    online: Acts,
    target: Acts,
    back: Grads,
    dalpha: Vec<f32>,
}

impl Learner {
    /// Networks starting from `init` (both online and target), Adam fresh.
    pub fn new(cfg: LearnerConfig, init: &NetWeights) -> Result<Learner> {
        let online = flat_of(init)?;
        let opt = Adam {
            lr: cfg.lr,
            t: 0,
            m: vec![0.0; N_PARAMS],
            v: vec![0.0; N_PARAMS],
        };
        Ok(Learner {
            cfg,
            target: online.clone(),
            online,
            opt,
            grad: vec![0.0; N_PARAMS],
            work: Work::default(),
        })
    }

    /// Adam's learning rate from the next step on.
    pub fn set_lr(&mut self, lr: f64) {
        self.cfg.lr = lr;
        self.opt.lr = lr;
    }

    /// Copies the online parameters into the target network.
    pub fn sync_target(&mut self) -> Result<()> {
        self.target.copy_from_slice(&self.online);
        Ok(())
    }

    /// Q values and attention of the online network for `n` observations.
    pub fn act(&self, obs: &[f32], width: usize) -> Result<(Vec<f32>, Vec<f32>)> {
        let k = neighbours(width)?;
        if !obs.len().is_multiple_of(width) {
            return Err(NetError(format!(
                "{} values are no whole number of observations {width} wide",
                obs.len()
            )));
        }
        let n = obs.len() / width;
        let mut a = Acts::default();
        forward(
            &self.online,
            obs,
            width,
            n,
            n,
            self.cfg.mean_embedding,
            &mut a,
        );
        a.alpha.truncate(n * k);
        Ok((a.q, a.alpha))
    }

    /// One step of Adam on the IS-weighted squared double-Q TD error plus the KL
    /// regulariser.
    pub fn learn(&mut self, b: &Batch) -> Result<StepReport> {
        let report = self.gradient(b)?;
        let skip = if self.cfg.mean_embedding {
            UNUSED_WITH_MEAN
        } else {
            0..0
        };
        self.opt.step(&mut self.online, &self.grad, skip);
        Ok(report)
    }

    /// The loss of a step on `b` and its gradient (into `self.grad`), parameters untouched.
    fn gradient(&mut self, b: &Batch) -> Result<StepReport> {
        let n = b.actions.len();
        let w = b.width;
        let k = neighbours(w)?;
        if b.obs.len() != n * w
            || b.next_obs.len() != n * w
            || b.rewards.len() != n
            || b.done.len() != n
            || b.weights.len() != n
        {
            return Err(NetError(format!(
                "a batch of {n} actions, observations {w} wide, holds {} observations, {} \
                 next, {} rewards, {} done flags and {} weights",
                b.obs.len(),
                b.next_obs.len(),
                b.rewards.len(),
                b.done.len(),
                b.weights.len()
            )));
        }
        if let Some(a) = b.actions.iter().find(|&&a| a as usize >= ACTIONS) {
            return Err(NetError(format!("action {a}: the network has {ACTIONS}")));
        }
        let me = self.cfg.mean_embedding;
        let kl = self.cfg.kl_weight > 0.0 && !me;
        let wk = &mut self.work;
        // One pass of each network over [next_obs; obs]. The online network's Q on next_obs
        // picks the double-Q action, on obs gives Q(s, a) (its activations there are the
        // ones the backward pass needs); the target network values the pick on next_obs,
        // and on obs gives only its attention, for the KL (none with mean embedding).
        wk.input.clear();
        wk.input.extend_from_slice(&b.next_obs);
        wk.input.extend_from_slice(&b.obs);
        forward(&self.online, &wk.input, w, 2 * n, 2 * n, me, &mut wk.online);
        let target_rows = if me { n } else { 2 * n };
        forward(
            &self.target,
            &wk.input,
            w,
            target_rows,
            n,
            me,
            &mut wk.target,
        );

        let gamma = self.cfg.gamma as f32;
        let (qo, qt) = (&wk.online.q, &wk.target.q);
        let mut td_abs = Vec::with_capacity(n);
        let mut td_loss = 0.0f32;
        wk.back.dq.clear();
        wk.back.dq.resize(n * ACTIONS, 0.0);
        for i in 0..n {
            let q_next = &qo[i * ACTIONS..(i + 1) * ACTIONS];
            let mut best = 0;
            for (c, &q) in q_next.iter().enumerate() {
                if q > q_next[best] {
                    best = c;
                }
            }
            let v_next = qt[i * ACTIONS + best];
            let not_done = 1.0 - b.done[i];
            let y = b.rewards[i] + (v_next * not_done) * gamma;
            let a = b.actions[i] as usize;
            let td = qo[(n + i) * ACTIONS + a] - y;
            td_loss += td * td * b.weights[i];
            td_abs.push(td.abs());
            wk.back.dq[i * ACTIONS + a] = 2.0 * td * b.weights[i] / n as f32;
        }
        let mut loss = td_loss / n as f32;

        // KL(α_target ‖ α_online) on obs, mean over the samples.
        const EPS: f32 = 1e-8;
        wk.dalpha.clear();
        wk.dalpha.resize(n * k, 0.0);
        let mut kl_value = 0.0;
        if !me {
            let pt = &wk.target.alpha[n * k..2 * n * k];
            let po = &wk.online.alpha[n * k..2 * n * k];
            let mut total = 0.0f32;
            for i in 0..n {
                let mut row = 0.0f32;
                for j in i * k..(i + 1) * k {
                    row += pt[j] * ((pt[j] + EPS).ln() - (po[j] + EPS).ln());
                }
                total += row;
            }
            kl_value = total / n as f32;
            if kl {
                let c = self.cfg.kl_weight as f32 / n as f32;
                for ((d, &p), &a) in wk.dalpha.iter_mut().zip(pt).zip(po) {
                    *d = -c * p / (a + EPS);
                }
                loss += kl_value * self.cfg.kl_weight as f32;
            }
        }

        self.grad.fill(0.0);
        backward(
            &self.online,
            &wk.online,
            n,
            n,
            &wk.dalpha,
            me,
            &mut wk.back,
            &mut self.grad,
        );
        Ok(StepReport {
            loss,
            kl: kl_value,
            td_abs,
        })
    }

    /// The online network's weights in the runtime's layout. With mean embedding the
    /// attention layer is zeroed, so that its softmax is uniform: the mean.
    pub fn weights(&self) -> Result<NetWeights> {
        let mut w = weights_of(&self.online);
        if self.cfg.mean_embedding {
            for (name, (_, data)) in w.tensors.iter_mut() {
                if name.starts_with("attention.") {
                    data.iter_mut().for_each(|x| *x = 0.0);
                }
            }
        }
        Ok(w)
    }

    /// The whole learner state, for a checkpoint.
    pub fn state(&self) -> Result<LearnerState> {
        Ok(LearnerState {
            online: weights_of(&self.online),
            target: weights_of(&self.target),
            adam_m: weights_of(&self.opt.m),
            adam_v: weights_of(&self.opt.v),
            adam_t: self.opt.t,
        })
    }

    /// A learner that goes on from `state`.
    pub fn restore(cfg: LearnerConfig, state: &LearnerState) -> Result<Learner> {
        let mut l = Learner::new(cfg, &state.online)?;
        l.target = flat_of(&state.target)?;
        moment_of(&state.adam_m, &mut l.opt.m)?;
        moment_of(&state.adam_v, &mut l.opt.v)?;
        l.opt.t = state.adam_t;
        Ok(l)
    }
}

/// The network as a policy (MAAC's actor): its 24 outputs are the logits of a
/// categorical distribution over the actions, and the runtime's greedy pick of the export
/// is the policy's mode. The same forward and backward passes as the Q-network's, with
/// Adam; with mean embedding (ME's observation model) the key and attention layers are
/// unused, as in the learner.
pub struct PolicyNet {
    pub mean_embedding: bool,
    params: Vec<f32>,
    opt: Adam,
    grad: Vec<f32>,
    acts: Acts,
    back: Grads,
    zeros: Vec<f32>,
}

impl PolicyNet {
    pub fn new(init: &NetWeights, lr: f64, mean_embedding: bool) -> Result<PolicyNet> {
        Ok(PolicyNet {
            mean_embedding,
            params: flat_of(init)?,
            opt: Adam {
                lr,
                t: 0,
                m: vec![0.0; N_PARAMS],
                v: vec![0.0; N_PARAMS],
            },
            grad: vec![0.0; N_PARAMS],
            acts: Acts::default(),
            back: Grads::default(),
            zeros: Vec::new(),
        })
    }

    pub fn set_lr(&mut self, lr: f64) {
        self.opt.lr = lr;
    }

    /// The flat parameters, for [`policy_logits`] on other threads.
    pub fn params(&self) -> &[f32] {
        &self.params
    }

    /// The loss `loss` gives for the logits of `obs` (`width` wide), and its gradient with
    /// respect to the parameters (kept for [`Self::step`]). `loss` gets the logits [n, 24]
    /// and fills ∂loss/∂logits (zeroed) beside them.
    pub fn gradient(
        &mut self,
        obs: &[f32],
        width: usize,
        loss: impl FnOnce(&[f32], &mut [f32]) -> f32,
    ) -> Result<f32> {
        let k = neighbours(width)?;
        if !obs.len().is_multiple_of(width) {
            return Err(NetError(format!(
                "{} values are no whole number of observations {width} wide",
                obs.len()
            )));
        }
        let n = obs.len() / width;
        let me = self.mean_embedding;
        forward(&self.params, obs, width, n, n, me, &mut self.acts);
        self.back.dq.clear();
        self.back.dq.resize(n * ACTIONS, 0.0);
        let l = loss(&self.acts.q, &mut self.back.dq);
        self.zeros.clear();
        self.zeros.resize(n * k, 0.0);
        self.grad.fill(0.0);
        backward(
            &self.params,
            &self.acts,
            0,
            n,
            &self.zeros,
            me,
            &mut self.back,
            &mut self.grad,
        );
        Ok(l)
    }

    /// The last gradient's L2 norm.
    pub fn grad_norm(&self) -> f64 {
        self.grad
            .iter()
            .map(|g| f64::from(*g) * f64::from(*g))
            .sum::<f64>()
            .sqrt()
    }

    /// One step of Adam on the last gradient, scaled down first to an L2 norm of at most
    /// `max_norm` (PPO's gradient clipping).
    pub fn step(&mut self, max_norm: f64) {
        let norm = self.grad_norm();
        if norm > max_norm && norm.is_finite() {
            let c = (max_norm / norm) as f32;
            self.grad.iter_mut().for_each(|g| *g *= c);
        }
        let skip = if self.mean_embedding {
            UNUSED_WITH_MEAN
        } else {
            0..0
        };
        self.opt.step(&mut self.params, &self.grad, skip);
    }

    /// The weights in the runtime's layout (the attention layer zeroed with mean
    /// embedding, so that the export averages, as the learner's do).
    pub fn weights(&self) -> NetWeights {
        let mut w = weights_of(&self.params);
        if self.mean_embedding {
            for (name, (_, data)) in w.tensors.iter_mut() {
                if name.starts_with("attention.") {
                    data.iter_mut().for_each(|x| *x = 0.0);
                }
            }
        }
        w
    }

    /// Parameters and Adam's state, as a learner's (the target is the network itself).
    pub fn state(&self) -> LearnerState {
        LearnerState {
            online: weights_of(&self.params),
            target: weights_of(&self.params),
            adam_m: weights_of(&self.opt.m),
            adam_v: weights_of(&self.opt.v),
            adam_t: self.opt.t,
        }
    }

    pub fn restore(state: &LearnerState, lr: f64, mean_embedding: bool) -> Result<PolicyNet> {
        let mut p = PolicyNet::new(&state.online, lr, mean_embedding)?;
        moment_of(&state.adam_m, &mut p.opt.m)?;
        moment_of(&state.adam_v, &mut p.opt.v)?;
        p.opt.t = state.adam_t;
        Ok(p)
    }
}

/// The logits [n, 24] of the policy network `params` ([`PolicyNet::params`]) for `obs`.
pub fn policy_logits(
    params: &[f32],
    obs: &[f32],
    width: usize,
    mean_embedding: bool,
) -> Result<Vec<f32>> {
    neighbours(width)?;
    if !obs.len().is_multiple_of(width) || params.len() != N_PARAMS {
        return Err(NetError(format!(
            "{} values are no whole number of observations {width} wide, or {} parameters \
             are not the network's {N_PARAMS}",
            obs.len(),
            params.len()
        )));
    }
    let n = obs.len() / width;
    let mut a = Acts::default();
    forward(params, obs, width, n, n, mean_embedding, &mut a);
    Ok(a.q)
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeMap;

    use super::*;
    use rand::{Rng, SeedableRng};

    fn batch(n: usize, k: usize, seed: u64) -> Batch {
        let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let w = LOCAL + 2 * k;
        let mut v = |m: usize| -> Vec<f32> { (0..m).map(|_| r.random_range(-1.0..1.0)).collect() };
        let obs = v(n * w);
        let next_obs = v(n * w);
        let rewards = v(n);
        Batch {
            obs,
            next_obs,
            rewards,
            actions: (0..n).map(|i| (i % ACTIONS) as u32).collect(),
            done: (0..n).map(|i| (i % 7 == 0) as u32 as f32).collect(),
            weights: vec![1.0; n],
            width: w,
        }
    }

    #[test]
    fn shapes_dueling_head_and_attention() {
        let l = Learner::new(LearnerConfig::default(), &NetWeights::random(1)).unwrap();
        for k in [1, 2, 5] {
            let b = batch(4, k, 1);
            let (q, a) = l.act(&b.obs, b.width).unwrap();
            assert_eq!(q.len(), 4 * ACTIONS);
            assert_eq!(a.len(), 4 * k);
            for row in a.chunks(k) {
                assert!((row.iter().sum::<f32>() - 1.0).abs() < 1e-5, "{row:?}");
            }
        }
        // No neighbour, or half of one, is an error rather than a panic or NaN.
        for w in [5, 8] {
            let e = l.act(&vec![0.0; 2 * w], w).unwrap_err().to_string();
            assert!(e.contains(&format!("width {w}")), "{e}");
        }
        // Swapping two neighbours swaps their attention and leaves Q unchanged.
        let b = batch(1, 2, 2);
        let mut swapped = b.obs.clone();
        swapped[5..7].copy_from_slice(&b.obs[7..9]);
        swapped[7..9].copy_from_slice(&b.obs[5..7]);
        let (q1, a1) = l.act(&b.obs, 9).unwrap();
        let (q2, a2) = l.act(&swapped, 9).unwrap();
        assert!((a1[0] - a2[1]).abs() < 1e-6 && (a1[1] - a2[0]).abs() < 1e-6);
        for (x, y) in q1.iter().zip(&q2) {
            assert!((x - y).abs() < 1e-5);
        }
    }

    #[test]
    fn the_loss_falls_on_a_fixed_batch() {
        let mut l = Learner::new(
            LearnerConfig {
                lr: 1e-3,
                ..LearnerConfig::default()
            },
            &NetWeights::random(2),
        )
        .unwrap();
        let b = batch(128, 2, 3);
        let first = l.learn(&b).unwrap().loss;
        let mut last = first;
        for _ in 0..200 {
            last = l.learn(&b).unwrap().loss;
        }
        assert!(last < first * 0.5, "loss {first} → {last}");
        let td = l.learn(&b).unwrap().td_abs;
        assert_eq!(td.len(), 128);
        assert!(td.iter().all(|x| x.is_finite()));
    }

    #[test]
    fn the_attention_kl_is_reported_with_and_without_its_loss_term() {
        let b = batch(64, 2, 5);
        for kl_weight in [0.05, 0.0] {
            let mut l = Learner::new(
                LearnerConfig {
                    lr: 1e-2,
                    kl_weight,
                    ..LearnerConfig::default()
                },
                &NetWeights::random(4),
            )
            .unwrap();
            // Target and online start equal: no divergence.
            let first = l.learn(&b).unwrap().kl;
            assert!(first.abs() < 1e-6, "kl_weight {kl_weight}: {first}");
            let mut later = 0.0;
            for _ in 0..20 {
                later = l.learn(&b).unwrap().kl;
            }
            assert!(
                later > 1e-7 && later.is_finite(),
                "kl_weight {kl_weight}: {later}"
            );
            l.sync_target().unwrap();
            let synced = l.learn(&b).unwrap().kl;
            assert!(synced.abs() < 1e-6, "kl_weight {kl_weight}: {synced}");
        }
        // Mean embedding attends uniformly: nothing to diverge.
        let mut me = Learner::new(
            LearnerConfig {
                lr: 1e-2,
                kl_weight: 0.0,
                mean_embedding: true,
                ..LearnerConfig::default()
            },
            &NetWeights::random(4),
        )
        .unwrap();
        for _ in 0..5 {
            assert_eq!(me.learn(&b).unwrap().kl, 0.0);
        }
    }

    #[test]
    fn syncing_makes_the_target_equal_the_online_network() {
        let mut l = Learner::new(
            LearnerConfig {
                lr: 1e-2,
                ..LearnerConfig::default()
            },
            &NetWeights::random(3),
        )
        .unwrap();
        let b = batch(32, 2, 4);
        l.learn(&b).unwrap();
        let diff = |l: &Learner| {
            let q = |p: &[f32]| {
                let mut a = Acts::default();
                forward(p, &b.obs, b.width, 32, 32, false, &mut a);
                a.q
            };
            q(&l.online)
                .iter()
                .zip(&q(&l.target))
                .fold(0.0f32, |m, (x, y)| m.max((x - y).abs()))
        };
        assert!(
            diff(&l) > 1e-4,
            "a step moved the online network away from the target"
        );
        l.sync_target().unwrap();
        assert_eq!(diff(&l), 0.0);
    }

    #[test]
    fn a_restored_learner_goes_on_exactly_as_the_original() {
        let cfg = LearnerConfig {
            lr: 1e-3,
            ..LearnerConfig::default()
        };
        let mut a = Learner::new(cfg.clone(), &NetWeights::random(4)).unwrap();
        let b1 = batch(64, 2, 5);
        let b2 = batch(64, 2, 6);
        for _ in 0..3 {
            a.learn(&b1).unwrap();
        }
        let saved = a.state().unwrap();
        assert_eq!(saved.adam_t, 3);
        let mut b = Learner::restore(cfg, &saved).unwrap();
        assert_eq!(b.state().unwrap(), saved);
        let (la, lb) = (a.learn(&b2).unwrap(), b.learn(&b2).unwrap());
        assert_eq!(la.loss, lb.loss);
        assert_eq!(a.weights().unwrap(), b.weights().unwrap());
        // A fresh Adam would have stepped differently.
        let mut c = Learner::new(a.cfg.clone(), &saved.online).unwrap();
        c.learn(&b2).unwrap();
        assert_ne!(c.weights().unwrap(), b.weights().unwrap());
    }

    #[test]
    fn adam_keeps_no_subnormal_moments() {
        let cfg = LearnerConfig {
            lr: 1e-3,
            ..LearnerConfig::default()
        };
        let mut state = Learner::new(cfg.clone(), &NetWeights::random(6))
            .unwrap()
            .state()
            .unwrap();
        let tiny = f32::MIN_POSITIVE / 64.0;
        assert!(tiny > 0.0 && !tiny.is_normal());
        for w in [&mut state.adam_m, &mut state.adam_v] {
            for (_, data) in w.tensors.values_mut() {
                data.iter_mut().for_each(|x| *x = tiny);
            }
        }
        let mut l = Learner::restore(cfg, &state).unwrap();
        // Inputs that leave some parameters without gradient: the neighbour columns are
        // zero, so layer1's weight gets none (its bias still learns).
        let mut b = batch(32, 2, 8);
        for row in b.obs.chunks_mut(9).chain(b.next_obs.chunks_mut(9)) {
            row[5..].iter_mut().for_each(|x| *x = 0.0);
        }
        l.learn(&b).unwrap();
        let after = l.state().unwrap();
        let mut zeros = 0;
        for w in [&after.adam_m, &after.adam_v] {
            for (name, (_, data)) in &w.tensors {
                assert!(
                    data.iter().all(|&x| x == 0.0 || x.is_normal()),
                    "{name} holds a subnormal moment"
                );
                zeros += data.iter().filter(|&&x| x == 0.0).count();
            }
        }
        assert!(zeros > 0, "some moments decayed from subnormal to zero");
    }

    #[test]
    fn integrated_embeddings_are_the_attention_weighted_neighbour_embeddings() {
        let w = NetWeights::random(8);
        let b = batch(5, 3, 2);
        let e = integrated_embeddings(&w, &b.obs, b.width).unwrap();
        assert_eq!(e.len(), 5 * EMBEDDING);
        let l = Learner::new(LearnerConfig::default(), &w).unwrap();
        let (_, alpha) = l.act(&b.obs, b.width).unwrap();
        // By hand: f_e = ReLU(W1 x + b1) per neighbour, weighted by the attention.
        let (w1, b1) = (&w.tensors["layer1.weight"].1, &w.tensors["layer1.bias"].1);
        for r in 0..5 {
            let o = &b.obs[r * b.width..(r + 1) * b.width];
            for c in 0..EMBEDDING {
                let want: f32 = (0..3)
                    .map(|j| {
                        let x = &o[LOCAL + 2 * j..LOCAL + 2 * j + 2];
                        let f = (w1[2 * c] * x[0] + w1[2 * c + 1] * x[1] + b1[c]).max(0.0);
                        alpha[r * 3 + j] * f
                    })
                    .sum();
                let got = e[r * EMBEDDING + c];
                assert!(
                    (got - want).abs() <= 1e-5 * want.abs().max(1.0),
                    "{r},{c}: {got} {want}"
                );
            }
        }
        assert!(integrated_embeddings(&w, &b.obs[..b.width - 1], b.width).is_err());
    }

    #[test]
    fn mean_embedding_attends_uniformly_and_exports_as_the_mean() {
        let cfg = LearnerConfig {
            mean_embedding: true,
            lr: 1e-3,
            ..LearnerConfig::default()
        };
        let mut l = Learner::new(cfg, &NetWeights::random(5)).unwrap();
        let b = batch(16, 3, 7);
        l.learn(&b).unwrap();
        let (_, a) = l.act(&b.obs, b.width).unwrap();
        assert!(a.iter().all(|&x| (x - 1.0 / 3.0).abs() < 1e-6), "{a:?}");
        let w = l.weights().unwrap();
        let att = &w.tensors["attention.weight"].1;
        assert!(att.iter().all(|&x| x == 0.0));
        // The attention layer is unused, so a step leaves it where it started.
        let init = NetWeights::random(5);
        assert_eq!(
            l.state().unwrap().online.tensors["attention.weight"],
            init.tensors["attention.weight"]
        );
        assert_ne!(w.tensors["layer1.weight"], init.tensors["layer1.weight"]);
    }

    /// Whether `got` is `want` within `rel` of the largest |want| (or of `scale`, if larger).
    fn close(got: &[f32], want: &[f32], rel: f32, scale: f32) -> std::result::Result<(), String> {
        assert_eq!(got.len(), want.len());
        let top = want.iter().fold(scale, |m, x| m.max(x.abs()));
        for (i, (g, w)) in got.iter().zip(want).enumerate() {
            let within = (g - w).abs() <= rel * top; // false for NaN
            if !within {
                return Err(format!("[{i}]: {g} against {w} (scale {top})"));
            }
        }
        Ok(())
    }

    fn configs() -> [(&'static str, LearnerConfig); 3] {
        let cfg = |kl_weight, mean_embedding| LearnerConfig {
            lr: 1e-3,
            kl_weight,
            mean_embedding,
            ..LearnerConfig::default()
        };
        [
            ("dacoop-a", cfg(0.05, false)),
            ("no-kl", cfg(0.0, false)),
            ("mean embedding", cfg(0.0, true)),
        ]
    }

    /// A state whose target network differs from the online one (so that the KL and its
    /// gradient are not zero), Adam fresh.
    fn split_state(seed: u64) -> LearnerState {
        let online = NetWeights::random(seed);
        let zeros = |w: &NetWeights| {
            let mut w = w.clone();
            w.tensors
                .values_mut()
                .for_each(|(_, d)| d.iter_mut().for_each(|x| *x = 0.0));
            w
        };
        LearnerState {
            adam_m: zeros(&online),
            adam_v: zeros(&online),
            target: NetWeights::random(seed + 100),
            online,
            adam_t: 0,
        }
    }

    /// A batch with uneven importance weights.
    fn weighted_batch(n: usize, k: usize, seed: u64) -> Batch {
        let mut b = batch(n, k, seed);
        b.weights = (0..n)
            .map(|i| 0.2 + 0.8 * ((i * 37) % 11) as f32 / 10.0)
            .collect();
        b
    }

    #[test]
    fn the_hand_written_gradient_is_candles_autodiff() {
        for (name, cfg) in configs() {
            for k in [2, 4] {
                let state = split_state(20 + k as u64);
                let mut ours = Learner::restore(cfg.clone(), &state).unwrap();
                let mut theirs = reference::Candle::restore(cfg.clone(), &state);
                let b = weighted_batch(128, k, 30 + k as u64);
                let (want, grads) = theirs.learn(&b);
                let got = ours.gradient(&b).unwrap();
                let what = format!("{name}, K = {k}");
                close(&[got.loss], &[want.loss], 1e-5, 0.0)
                    .map_err(|e| format!("{what}: loss {e}"))
                    .unwrap();
                close(&[got.kl], &[want.kl], 1e-4, 1e-6)
                    .map_err(|e| format!("{what}: kl {e}"))
                    .unwrap();
                close(&got.td_abs, &want.td_abs, 1e-5, 0.0)
                    .map_err(|e| format!("{what}: td {e}"))
                    .unwrap();
                if !cfg.mean_embedding {
                    assert!(want.kl > 1e-4, "{what}: the networks differ ({})", want.kl);
                }
                let ours_g = weights_of(&ours.grad);
                let attention_scale = |pname: &str| {
                    if pname.starts_with("attention.") {
                        grads["attention.weight"]
                            .iter()
                            .fold(0.0f32, |m, x| m.max(x.abs()))
                    } else {
                        0.0
                    }
                };
                for (pname, (_, g)) in &ours_g.tensors {
                    let Some(w) = grads.get(pname) else {
                        // No gradient in the graph: a parameter mean embedding never uses.
                        assert!(cfg.mean_embedding, "{what}: {pname} has no gradient");
                        assert!(pname.starts_with("key.") || pname.starts_with("attention."));
                        assert!(g.iter().all(|&x| x == 0.0), "{what}: {pname}");
                        continue;
                    };
                    // The softmax ignores the part of the score its K inputs share, so the
                    // attention bias's gradient (and the mean-embedding and local columns of
                    // its weight) is zero up to rounding: measured against the weight's.
                    let scale = attention_scale(pname);
                    assert!(
                        w.iter().any(|&x| x != 0.0),
                        "{what}: {pname} has a gradient"
                    );
                    close(g, w, 1e-4, scale)
                        .map_err(|e| format!("{what}: ∂{pname} {e}"))
                        .unwrap();
                }
                // And the step is the same Adam on that gradient. A first step moves a
                // parameter by about lr·sign(gradient): where the gradient stands clear of
                // rounding (a thousandth of the tensor's largest, the attention weight's for
                // the attention bias), by the same amount.
                let stepped = ours.learn(&b).unwrap();
                assert_eq!(stepped.loss, got.loss);
                let (o, t) = (ours.state().unwrap(), theirs.state());
                assert_eq!(o.adam_t, t.adam_t);
                for (pname, w) in &grads {
                    let top = w.iter().fold(attention_scale(pname), |m, x| m.max(x.abs()));
                    let start = &state.online.tensors[pname].1;
                    let (mine, want) = (&o.online.tensors[pname].1, &t.online.tensors[pname].1);
                    for i in 0..w.len() {
                        let (dm, dw) = (mine[i] - start[i], want[i] - start[i]);
                        let tol = if w[i].abs() > 1e-3 * top {
                            1e-3
                        } else {
                            2.0 + 1e-3
                        };
                        assert!(
                            (dm - dw).abs() <= tol * cfg.lr as f32,
                            "{what}: {pname}[{i}] moved {dm}, candle {dw}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn a_run_of_steps_tracks_candles() {
        for (name, cfg) in configs() {
            for k in [2, 4] {
                let state = split_state(40 + k as u64);
                let mut ours = Learner::restore(cfg.clone(), &state).unwrap();
                let mut theirs = reference::Candle::restore(cfg.clone(), &state);
                let batches = [weighted_batch(128, k, 50), weighted_batch(128, k, 51)];
                for step in 0..10 {
                    let b = &batches[step % 2];
                    let (got, (want, _)) = (ours.learn(b).unwrap(), theirs.learn(b));
                    let what = format!("{name}, K = {k}, step {step}");
                    close(&[got.loss], &[want.loss], 1e-4, 0.0)
                        .map_err(|e| format!("{what}: loss {e}"))
                        .unwrap();
                    close(&[got.kl], &[want.kl], 1e-3, 1e-6)
                        .map_err(|e| format!("{what}: kl {e}"))
                        .unwrap();
                    close(&got.td_abs, &want.td_abs, 1e-4, 0.0)
                        .map_err(|e| format!("{what}: td {e}"))
                        .unwrap();
                }
                let (q, a) = ours.act(&batches[0].obs, batches[0].width).unwrap();
                let (q_ref, a_ref) = theirs.forward(&batches[0].obs, batches[0].width);
                close(&q, &q_ref, 1e-4, 0.0).unwrap();
                close(&a, &a_ref, 1e-4, 0.0).unwrap();
            }
        }
    }

    #[test]
    fn act_is_candles_forward() {
        for (name, cfg) in configs() {
            let l = Learner::new(cfg.clone(), &NetWeights::random(9)).unwrap();
            let r = reference::Candle::restore(cfg, &l.state().unwrap());
            for k in [1, 2, 4, 5] {
                let b = batch(33, k, k as u64);
                let (q, a) = l.act(&b.obs, b.width).unwrap();
                let (q_ref, a_ref) = r.forward(&b.obs, b.width);
                close(&q, &q_ref, 1e-5, 0.0)
                    .map_err(|e| format!("{name}, K = {k}: q {e}"))
                    .unwrap();
                close(&a, &a_ref, 1e-5, 0.0)
                    .map_err(|e| format!("{name}, K = {k}: α {e}"))
                    .unwrap();
            }
        }
    }

    #[test]
    fn a_step_is_deterministic() {
        let mut a = Learner::restore(LearnerConfig::default(), &split_state(3)).unwrap();
        let mut b = Learner::restore(LearnerConfig::default(), &split_state(3)).unwrap();
        for s in 0..3 {
            let x = weighted_batch(128, 2, s);
            let (ra, rb) = (a.learn(&x).unwrap(), b.learn(&x).unwrap());
            assert_eq!((ra.loss, ra.kl, &ra.td_abs), (rb.loss, rb.kl, &rb.td_abs));
        }
        assert_eq!(a.state().unwrap(), b.state().unwrap());
    }

    /// The learning step as it was on candle's autodiff (forward through [`QNet`], `backward`,
    /// the same Adam): the reference the hand-written gradients are checked against.
    mod reference {
        use super::*;
        use candle_core::{DType, Device, Var};
        use candle_nn::VarMap;

        pub struct Candle {
            cfg: LearnerConfig,
            online_vars: Vec<(String, Var)>,
            online: QNet,
            target_vars: Vec<(String, Var)>,
            target: QNet,
            m: BTreeMap<String, Vec<f32>>,
            v: BTreeMap<String, Vec<f32>>,
            t: u64,
        }

        fn net(w: &NetWeights, me: bool) -> (Vec<(String, Var)>, QNet) {
            let map = VarMap::new();
            let net =
                QNet::new(VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu), me).unwrap();
            let data = map.data().lock().unwrap();
            let mut vars: Vec<(String, Var)> =
                data.iter().map(|(n, v)| (n.clone(), v.clone())).collect();
            vars.sort_by(|a, b| a.0.cmp(&b.0));
            for (name, var) in &vars {
                let (shape, d) = &w.tensors[name];
                var.set(&Tensor::from_slice(d, shape.as_slice(), &Device::Cpu).unwrap())
                    .unwrap();
            }
            (vars, net)
        }

        fn plain(w: &NetWeights) -> BTreeMap<String, Vec<f32>> {
            w.tensors
                .iter()
                .map(|(n, (_, d))| (n.clone(), d.clone()))
                .collect()
        }

        fn named(vars: &[(String, Var)]) -> NetWeights {
            let tensors = vars
                .iter()
                .map(|(n, v)| {
                    let t = v.as_tensor();
                    let d = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                    (n.clone(), (t.dims().to_vec(), d))
                })
                .collect();
            NetWeights { tensors }
        }

        impl Candle {
            pub fn restore(cfg: LearnerConfig, s: &LearnerState) -> Candle {
                let (online_vars, online) = net(&s.online, cfg.mean_embedding);
                let (target_vars, target) = net(&s.target, cfg.mean_embedding);
                Candle {
                    cfg,
                    online_vars,
                    online,
                    target_vars,
                    target,
                    m: plain(&s.adam_m),
                    v: plain(&s.adam_v),
                    t: s.adam_t,
                }
            }

            pub fn state(&self) -> LearnerState {
                let shaped = |ms: &BTreeMap<String, Vec<f32>>| {
                    let mut w = named(&self.online_vars);
                    for (n, (_, d)) in w.tensors.iter_mut() {
                        *d = ms[n].clone();
                    }
                    w
                };
                LearnerState {
                    online: named(&self.online_vars),
                    target: named(&self.target_vars),
                    adam_m: shaped(&self.m),
                    adam_v: shaped(&self.v),
                    adam_t: self.t,
                }
            }

            pub fn forward(&self, obs: &[f32], w: usize) -> (Vec<f32>, Vec<f32>) {
                let x = Tensor::from_slice(obs, (obs.len() / w, w), &Device::Cpu).unwrap();
                let (q, a) = self.online.forward(&x).unwrap();
                (
                    q.flatten_all().unwrap().to_vec1().unwrap(),
                    a.flatten_all().unwrap().to_vec1().unwrap(),
                )
            }

            /// One step; the report and the gradient of every parameter that has one.
            pub fn learn(&mut self, b: &Batch) -> (StepReport, BTreeMap<String, Vec<f32>>) {
                self.learn_(b).unwrap()
            }

            fn learn_(
                &mut self,
                b: &Batch,
            ) -> candle_core::Result<(StepReport, BTreeMap<String, Vec<f32>>)> {
                let n = b.actions.len();
                let dev = &Device::Cpu;
                let obs = Tensor::from_slice(&b.obs, (n, b.width), dev)?;
                let next = Tensor::from_slice(&b.next_obs, (n, b.width), dev)?;
                let actions = Tensor::from_slice(&b.actions, (n, 1), dev)?;
                let rewards = Tensor::from_slice(&b.rewards, n, dev)?;
                let done = Tensor::from_slice(&b.done, n, dev)?;
                let weights = Tensor::from_slice(&b.weights, n, dev)?;

                let kl = self.cfg.kl_weight > 0.0 && !self.cfg.mean_embedding;
                let (q_next_online, _) = self.online.forward(&next)?;
                let best = q_next_online.argmax_keepdim(1)?;
                let (q_target, alpha_target) = if kl {
                    self.target.forward(&Tensor::cat(&[&next, &obs], 0)?)?
                } else {
                    self.target.forward(&next)?
                };
                let v_next = q_target.narrow(0, 0, n)?.gather(&best, 1)?.squeeze(1)?;
                let not_done = done.affine(-1.0, 1.0)?;
                let y = (rewards + (v_next * not_done)?.affine(self.cfg.gamma, 0.0)?)?.detach();

                let (q, alpha) = self.online.forward(&obs)?;
                let q_sa = q.gather(&actions, 1)?.squeeze(1)?;
                let td = (q_sa - y)?;
                let mut loss = (td.sqr()? * &weights)?.mean_all()?;
                let kl_of = |alpha_t: &Tensor, alpha: &Tensor| -> candle_core::Result<Tensor> {
                    let p = alpha_t.detach();
                    let eps = 1e-8;
                    (&p * ((p.affine(1.0, eps)?.log()? - alpha.affine(1.0, eps)?.log()?)?))?
                        .sum(1)?
                        .mean_all()
                };
                let kl_value = if kl {
                    let kl = kl_of(&alpha_target.narrow(0, n, n)?, &alpha)?;
                    loss = (loss + kl.affine(self.cfg.kl_weight, 0.0)?)?;
                    kl.to_scalar()?
                } else if self.cfg.mean_embedding {
                    0.0
                } else {
                    let (_, alpha_t) = self.target.forward(&obs)?;
                    kl_of(&alpha_t, &alpha.detach())?.to_scalar()?
                };

                let grads = loss.backward()?;
                self.t += 1;
                let (b1, b2, eps) = (Adam::B1, Adam::B2, Adam::EPS);
                let bc1 = 1.0 - b1.powi(self.t as i32);
                let bc2_sqrt = (1.0 - b2.powi(self.t as i32)).sqrt();
                let step = self.cfg.lr as f32 / bc1;
                let mut out = BTreeMap::new();
                for (name, var) in &self.online_vars {
                    let Some(g) = grads.get(var.as_tensor()) else {
                        continue;
                    };
                    let g = g.flatten_all()?.to_vec1::<f32>()?;
                    let t = var.as_tensor();
                    let mut p = t.flatten_all()?.to_vec1::<f32>()?;
                    let (m, v) = (self.m.get_mut(name).unwrap(), self.v.get_mut(name).unwrap());
                    for j in 0..p.len() {
                        m[j] = flush(b1 * m[j] + (1.0 - b1) * g[j]);
                        v[j] = flush(b2 * v[j] + (1.0 - b2) * g[j] * g[j]);
                        p[j] -= step * m[j] / (v[j].sqrt() / bc2_sqrt + eps);
                    }
                    var.set(&Tensor::from_vec(p, t.dims(), t.device())?)?;
                    out.insert(name.clone(), g);
                }
                let report = StepReport {
                    loss: loss.to_scalar()?,
                    kl: kl_value,
                    td_abs: td.abs()?.to_vec1()?,
                };
                Ok((report, out))
            }
        }
    }
}
