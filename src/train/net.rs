//! The attention Q-network (REFERENCE.md, "Network") and one learning step.
//!
//! Parameter names and shapes are the authors' (PyTorch `nn.Linear`: weight [out, in]):
//! `layer1` f_e (2→128, per neighbour), `key` (128→64), `attention` (64+128+5→1),
//! `layer2` (5+128→128), `layer3`/`layer5` the advantage stream (128→64→24),
//! `layer4`/`layer6` the value stream (128→64→1).

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{linear, Linear, Optimizer, VarBuilder, VarMap};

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
}

impl QNet {
    /// Creates (or looks up) the parameters under `vb`.
    pub fn new(vb: VarBuilder) -> candle_core::Result<QNet> {
        Ok(QNet {
            layer1: linear(2, EMBED, vb.pp("layer1"))?,
            key: linear(EMBED, KEY, vb.pp("key"))?,
            attention: linear(KEY + EMBED + LOCAL, 1, vb.pp("attention"))?,
            layer2: linear(LOCAL + EMBED, HIDDEN, vb.pp("layer2"))?,
            layer3: linear(HIDDEN, STREAM, vb.pp("layer3"))?,
            layer4: linear(HIDDEN, STREAM, vb.pp("layer4"))?,
            layer5: linear(STREAM, ACTIONS, vb.pp("layer5"))?,
            layer6: linear(STREAM, 1, vb.pp("layer6"))?,
        })
    }

    /// Q values [B, 24] and attention [B, K] for observations [B, 5 + 2K].
    pub fn forward(&self, obs: &Tensor) -> candle_core::Result<(Tensor, Tensor)> {
        let (b, w) = obs.dims2()?;
        let k = (w - LOCAL) / 2;
        let local = obs.narrow(1, 0, LOCAL)?;
        let nb = obs.narrow(1, LOCAL, 2 * k)?.reshape((b, k, 2))?;
        let e = self.layer1.forward(&nb)?.relu()?; // [B, K, 128]
        let mean_e = e.mean(1)?; // [B, 128]
        let key = self.key.forward(&e)?.relu()?; // [B, K, 64]
        let att_in = Tensor::cat(
            &[
                key,
                mean_e.unsqueeze(1)?.broadcast_as((b, k, EMBED))?,
                local.unsqueeze(1)?.broadcast_as((b, k, LOCAL))?,
            ],
            2,
        )?;
        let scores = self.attention.forward(&att_in)?.squeeze(2)?; // [B, K]
        let alpha = candle_nn::ops::softmax(&scores, 1)?;
        let weighted = e.broadcast_mul(&alpha.unsqueeze(2)?)?.sum(1)?; // [B, 128]
        let h = self
            .layer2
            .forward(&Tensor::cat(&[local, weighted], 1)?)?
            .relu()?;
        let adv = self.layer5.forward(&self.layer3.forward(&h)?.relu()?)?;
        let val = self.layer6.forward(&self.layer4.forward(&h)?.relu()?)?;
        let q = adv
            .broadcast_sub(&adv.mean_keepdim(1)?)?
            .broadcast_add(&val)?;
        Ok((q, alpha))
    }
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
}

impl Default for LearnerConfig {
    fn default() -> Self {
        LearnerConfig {
            gamma: 0.99,
            lr: 3e-5,
            kl_weight: 0.05,
        }
    }
}

/// What one learning step measured.
#[derive(Debug, Clone)]
pub struct StepReport {
    pub loss: f32,
    /// |TD error| per transition, for the replay's priorities.
    pub td_abs: Vec<f32>,
}

/// A named parameter: name, shape, row-major data.
pub type Parameter = (String, Vec<usize>, Vec<f32>);

/// The online and target networks and the optimiser.
pub struct Learner {
    pub cfg: LearnerConfig,
    online_vars: VarMap,
    online: QNet,
    target_vars: VarMap,
    target: QNet,
    opt: candle_nn::AdamW,
    device: Device,
}

impl Learner {
    /// Fresh networks (PyTorch's default initialisation, as candle's `linear`); the
    /// target starts as a copy of the online network.
    pub fn new(cfg: LearnerConfig) -> candle_core::Result<Learner> {
        let device = Device::Cpu;
        let online_vars = VarMap::new();
        let online = QNet::new(VarBuilder::from_varmap(&online_vars, DType::F32, &device))?;
        let target_vars = VarMap::new();
        let target = QNet::new(VarBuilder::from_varmap(&target_vars, DType::F32, &device))?;
        let opt = candle_nn::AdamW::new(
            online_vars.all_vars(),
            candle_nn::ParamsAdamW {
                lr: cfg.lr,
                weight_decay: 0.0,
                ..Default::default()
            },
        )?;
        let mut l = Learner {
            cfg,
            online_vars,
            online,
            target_vars,
            target,
            opt,
            device,
        };
        l.sync_target()?;
        Ok(l)
    }

    /// Copies the online parameters into the target network.
    pub fn sync_target(&mut self) -> candle_core::Result<()> {
        let online = self
            .online_vars
            .data()
            .lock()
            .unwrap_or_else(|p| p.into_inner());
        let target = self
            .target_vars
            .data()
            .lock()
            .unwrap_or_else(|p| p.into_inner());
        for (name, var) in online.iter() {
            if let Some(t) = target.get(name) {
                t.set(&var.as_tensor().copy()?)?;
            }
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

        // Double-Q target: the online network picks, the target network values.
        let (q_next_online, _) = self.online.forward(&next)?;
        let best = q_next_online.argmax_keepdim(1)?;
        let (q_next_target, _) = self.target.forward(&next)?;
        let v_next = q_next_target.gather(&best, 1)?.squeeze(1)?;
        let not_done = done.affine(-1.0, 1.0)?;
        let y = (rewards + (v_next * not_done)?.affine(self.cfg.gamma, 0.0)?)?.detach();

        let (q, alpha) = self.online.forward(&obs)?;
        let q_sa = q.gather(&actions, 1)?.squeeze(1)?;
        let td = (q_sa - y)?;
        let mut loss = (td.sqr()? * &weights)?.mean_all()?;
        if self.cfg.kl_weight > 0.0 {
            let (_, alpha_t) = self.target.forward(&obs)?;
            let p = alpha_t.detach();
            let eps = 1e-8;
            let kl = (&p * ((p.affine(1.0, eps)?.log()? - alpha.affine(1.0, eps)?.log()?)?))?
                .sum(1)?
                .mean_all()?;
            loss = (loss + kl.affine(self.cfg.kl_weight, 0.0)?)?;
        }
        self.opt.backward_step(&loss)?;
        Ok(StepReport {
            loss: loss.to_scalar()?,
            td_abs: td.abs()?.to_vec1()?,
        })
    }

    /// The online network's parameters by name: shape and row-major data.
    pub fn parameters(&self) -> candle_core::Result<Vec<Parameter>> {
        let vars = self
            .online_vars
            .data()
            .lock()
            .unwrap_or_else(|p| p.into_inner());
        let mut out = Vec::new();
        for (name, v) in vars.iter() {
            let t = v.as_tensor();
            out.push((
                name.clone(),
                t.dims().to_vec(),
                t.flatten_all()?.to_vec1::<f32>()?,
            ));
        }
        out.sort_by(|a, b| a.0.cmp(&b.0));
        Ok(out)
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
        let l = Learner::new(LearnerConfig::default()).unwrap();
        for k in [1, 2, 5] {
            let b = batch(4, k, 1);
            let (q, a) = l.act(&b.obs, b.width).unwrap();
            assert_eq!(q.len(), 4 * ACTIONS);
            assert_eq!(a.len(), 4 * k);
            for row in a.chunks(k) {
                assert!((row.iter().sum::<f32>() - 1.0).abs() < 1e-5, "{row:?}");
            }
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
        let mut l = Learner::new(LearnerConfig {
            lr: 1e-3,
            ..LearnerConfig::default()
        })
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
    fn syncing_makes_the_target_equal_the_online_network() {
        let mut l = Learner::new(LearnerConfig {
            lr: 1e-2,
            ..LearnerConfig::default()
        })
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
}
