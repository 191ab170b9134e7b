//! The attention Q-network (REFERENCE.md, "Network") and one learning step.
//!
//! Parameter names and shapes are the authors' (PyTorch `nn.Linear`: weight [out, in]):
//! `layer1` f_e (2→128, per neighbour), `key` (128→64), `attention` (64+128+5→1),
//! `layer2` (5+128→128), `layer3`/`layer5` the advantage stream (128→64→24),
//! `layer4`/`layer6` the value stream (128→64→1).

use std::collections::BTreeMap;

use candle_core::{DType, Device, Module, Tensor, Var};
use candle_nn::{linear, Linear, VarBuilder, VarMap};

use crate::policy::export::NetWeights;

/// Width of the local part of an observation.
pub const LOCAL: usize = 5;
/// Actions: the 24 (λ, η) pairs.
pub const ACTIONS: usize = 24;
const EMBED: usize = 128;
const KEY: usize = 64;
const HIDDEN: usize = 128;
const STREAM: usize = 64;

/// The network's layers.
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
    /// slice a contiguous block, which keeps a learning step's many small operations
    /// cheap on the CPU (candle's reductions over a middle axis are slow).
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
fn sum(ts: &[Tensor]) -> candle_core::Result<Tensor> {
    let mut acc = ts[0].clone();
    for t in &ts[1..] {
        acc = (acc + t)?;
    }
    Ok(acc)
}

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

/// Adam as PyTorch has it (β 0.9, 0.999, ε 1e-8, no weight decay), with its state out in
/// the open for checkpoints. The gradients come from candle's autodiff; the update itself
/// is one plain loop per parameter, far cheaper than a dozen tensor operations each.
struct Adam {
    lr: f64,
    t: u64,
    vars: Vec<(String, Var)>,
    m: Vec<Vec<f32>>,
    v: Vec<Vec<f32>>,
}

impl Adam {
    const B1: f32 = 0.9;
    const B2: f32 = 0.999;
    const EPS: f32 = 1e-8;

    fn new(vars: &VarMap, lr: f64) -> Adam {
        let vars = sorted_vars(vars);
        let zeros = |v: &Var| vec![0.0; v.as_tensor().elem_count()];
        Adam {
            lr,
            t: 0,
            m: vars.iter().map(|(_, v)| zeros(v)).collect(),
            v: vars.iter().map(|(_, v)| zeros(v)).collect(),
            vars,
        }
    }

    fn step(&mut self, loss: &Tensor) -> candle_core::Result<()> {
        let grads = loss.backward()?;
        self.t += 1;
        let bc1 = 1.0 - Self::B1.powi(self.t as i32);
        let bc2_sqrt = (1.0 - Self::B2.powi(self.t as i32)).sqrt();
        let step = self.lr as f32 / bc1;
        for (i, (_, var)) in self.vars.iter().enumerate() {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            let g = g.flatten_all()?.to_vec1::<f32>()?;
            let t = var.as_tensor();
            let mut p = t.flatten_all()?.to_vec1::<f32>()?;
            let (m, v) = (&mut self.m[i], &mut self.v[i]);
            for j in 0..p.len() {
                m[j] = flush(Self::B1 * m[j] + (1.0 - Self::B1) * g[j]);
                v[j] = flush(Self::B2 * v[j] + (1.0 - Self::B2) * g[j] * g[j]);
                p[j] -= step * m[j] / (v[j].sqrt() / bc2_sqrt + Self::EPS);
            }
            var.set(&Tensor::from_vec(p, t.dims(), t.device())?)?;
        }
        Ok(())
    }

    /// The moments `ms` (`m` or `v`) in the checkpoint layout.
    fn moments(&self, ms: &[Vec<f32>]) -> NetWeights {
        let tensors = self
            .vars
            .iter()
            .zip(ms)
            .map(|((n, var), m)| (n.clone(), (var.as_tensor().dims().to_vec(), m.clone())))
            .collect();
        NetWeights { tensors }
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

fn sorted_vars(vars: &VarMap) -> Vec<(String, Var)> {
    let data = vars.data().lock().unwrap_or_else(|p| p.into_inner());
    let mut v: Vec<(String, Var)> = data.iter().map(|(n, v)| (n.clone(), v.clone())).collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

fn to_weights(named: &[(String, Tensor)]) -> candle_core::Result<NetWeights> {
    let mut tensors = BTreeMap::new();
    for (name, t) in named {
        tensors.insert(
            name.clone(),
            (t.dims().to_vec(), t.flatten_all()?.to_vec1::<f32>()?),
        );
    }
    Ok(NetWeights { tensors })
}

fn tensor_of(w: &NetWeights, name: &str, dev: &Device) -> candle_core::Result<Tensor> {
    let (shape, data) = w
        .tensors
        .get(name)
        .ok_or_else(|| candle_core::Error::Msg(format!("no parameter {name}")))?;
    Tensor::from_slice(data, shape.as_slice(), dev)
}

fn moment_of(w: &NetWeights, name: &str, len: usize) -> candle_core::Result<Vec<f32>> {
    match w.tensors.get(name) {
        Some((_, data)) if data.len() == len => Ok(data.clone()),
        Some((_, data)) => Err(candle_core::Error::Msg(format!(
            "Adam moment {name}: {} values, the parameter has {len}",
            data.len()
        ))),
        None => Err(candle_core::Error::Msg(format!("no Adam moment {name}"))),
    }
}

fn load_vars(vars: &[(String, Var)], w: &NetWeights, dev: &Device) -> candle_core::Result<()> {
    for (name, var) in vars {
        let t = tensor_of(w, name, dev)?;
        if t.dims() != var.as_tensor().dims() {
            return Err(candle_core::Error::Msg(format!(
                "parameter {name}: shape {:?}, the network has {:?}",
                t.dims(),
                var.as_tensor().dims()
            )));
        }
        var.set(&t)?;
    }
    Ok(())
}

/// The online and target networks and the optimiser.
pub struct Learner {
    pub cfg: LearnerConfig,
    online_vars: Vec<(String, Var)>,
    online: QNet,
    target_vars: Vec<(String, Var)>,
    target: QNet,
    opt: Adam,
    device: Device,
}

impl Learner {
    /// Networks starting from `init` (both online and target), Adam fresh.
    pub fn new(cfg: LearnerConfig, init: &NetWeights) -> candle_core::Result<Learner> {
        let device = Device::Cpu;
        let online_map = VarMap::new();
        let online = QNet::new(
            VarBuilder::from_varmap(&online_map, DType::F32, &device),
            cfg.mean_embedding,
        )?;
        let target_map = VarMap::new();
        let target = QNet::new(
            VarBuilder::from_varmap(&target_map, DType::F32, &device),
            cfg.mean_embedding,
        )?;
        let online_vars = sorted_vars(&online_map);
        let target_vars = sorted_vars(&target_map);
        load_vars(&online_vars, init, &device)?;
        load_vars(&target_vars, init, &device)?;
        let opt = Adam::new(&online_map, cfg.lr);
        Ok(Learner {
            cfg,
            online_vars,
            online,
            target_vars,
            target,
            opt,
            device,
        })
    }

    /// Adam's learning rate from the next step on.
    pub fn set_lr(&mut self, lr: f64) {
        self.cfg.lr = lr;
        self.opt.lr = lr;
    }

    /// Copies the online parameters into the target network.
    pub fn sync_target(&mut self) -> candle_core::Result<()> {
        for ((_, o), (_, t)) in self.online_vars.iter().zip(&self.target_vars) {
            t.set(&o.as_tensor().copy()?)?;
        }
        Ok(())
    }

    /// Q values and attention of the online network for `n` observations.
    pub fn act(&self, obs: &[f32], width: usize) -> candle_core::Result<(Vec<f32>, Vec<f32>)> {
        let n = obs.len() / width;
        let x = Tensor::from_slice(obs, (n, width), &self.device)?;
        let (q, a) = self.online.forward(&x)?;
        Ok((q.flatten_all()?.to_vec1()?, a.flatten_all()?.to_vec1()?))
    }

    /// One step of Adam on the IS-weighted squared double-Q TD error plus the KL
    /// regulariser.
    pub fn learn(&mut self, b: &Batch) -> candle_core::Result<StepReport> {
        let n = b.actions.len();
        let dev = &self.device;
        let obs = Tensor::from_slice(&b.obs, (n, b.width), dev)?;
        let next = Tensor::from_slice(&b.next_obs, (n, b.width), dev)?;
        let actions = Tensor::from_slice(&b.actions, (n, 1), dev)?;
        let rewards = Tensor::from_slice(&b.rewards, n, dev)?;
        let done = Tensor::from_slice(&b.done, n, dev)?;
        let weights = Tensor::from_slice(&b.weights, n, dev)?;

        // Double-Q target: the online network picks, the target network values. The target
        // network's attention on `obs`, for the KL term, comes from the same pass.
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
            // Logged only: a pass of its own, so that the target values above are
            // computed exactly as before.
            let (_, alpha_t) = self.target.forward(&obs)?;
            kl_of(&alpha_t, &alpha.detach())?.to_scalar()?
        };
        self.opt.step(&loss)?;
        Ok(StepReport {
            loss: loss.to_scalar()?,
            kl: kl_value,
            td_abs: td.abs()?.to_vec1()?,
        })
    }

    /// The online network's weights in the runtime's layout. With mean embedding the
    /// attention layer is zeroed, so that its softmax is uniform: the mean.
    pub fn weights(&self) -> candle_core::Result<NetWeights> {
        let named: Vec<(String, Tensor)> = self
            .online_vars
            .iter()
            .map(|(n, v)| (n.clone(), v.as_tensor().clone()))
            .collect();
        let mut w = to_weights(&named)?;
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
    pub fn state(&self) -> candle_core::Result<LearnerState> {
        let named = |vars: &[(String, Var)]| -> Vec<(String, Tensor)> {
            vars.iter()
                .map(|(n, v)| (n.clone(), v.as_tensor().clone()))
                .collect()
        };
        Ok(LearnerState {
            online: to_weights(&named(&self.online_vars))?,
            target: to_weights(&named(&self.target_vars))?,
            adam_m: self.opt.moments(&self.opt.m),
            adam_v: self.opt.moments(&self.opt.v),
            adam_t: self.opt.t,
        })
    }

    /// A learner that goes on from `state`.
    pub fn restore(cfg: LearnerConfig, state: &LearnerState) -> candle_core::Result<Learner> {
        let mut l = Learner::new(cfg, &state.online)?;
        load_vars(&l.target_vars, &state.target, &l.device)?;
        for (i, (name, _)) in l.opt.vars.iter().enumerate() {
            l.opt.m[i] = moment_of(&state.adam_m, name, l.opt.m[i].len())?;
            l.opt.v[i] = moment_of(&state.adam_v, name, l.opt.v[i].len())?;
        }
        l.opt.t = state.adam_t;
        Ok(l)
    }
}

#[cfg(test)]
mod tests {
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
        let x = Tensor::from_slice(&b.obs, (32, b.width), &Device::Cpu).unwrap();
        let diff = |l: &Learner| {
            let (a, _) = l.online.forward(&x).unwrap();
            let (t, _) = l.target.forward(&x).unwrap();
            (a - t)
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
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
}
