//! PPO's pieces, as MAPPO uses them (Yu et al., "The Surprising Effectiveness of PPO in
//! Cooperative Multi-Agent Games"): generalised advantage estimation, the clipped
//! surrogate with an entropy bonus (its gradient with respect to the logits), and the
//! value loss. Pure functions over slices; the trainer (`super`) feeds them.

/// One pursuer's trajectory in an episode, in step order.
#[derive(Debug, Clone, Copy)]
pub struct Step {
    pub reward: f32,
    /// V(s_t) by the critic that collected it.
    pub value: f32,
    /// The pursuer's episode ended with this step (nothing to bootstrap from after it).
    pub done: bool,
}

/// Advantages and returns (advantage + value) of a trajectory by GAE(γ, λ), bootstrapping
/// from `last_value` (V of the state after the last step) when the last step is not done
/// (a time limit, not an end).
pub fn gae(steps: &[Step], last_value: f32, gamma: f32, lambda: f32) -> (Vec<f32>, Vec<f32>) {
    let mut adv = vec![0.0; steps.len()];
    let mut next_value = last_value;
    let mut next_adv = 0.0;
    for (t, s) in steps.iter().enumerate().rev() {
        let live = if s.done { 0.0 } else { 1.0 };
        let delta = s.reward + gamma * next_value * live - s.value;
        next_adv = delta + gamma * lambda * live * next_adv;
        adv[t] = next_adv;
        next_value = s.value;
    }
    let ret = adv.iter().zip(steps).map(|(a, s)| a + s.value).collect();
    (adv, ret)
}

/// Advantages scaled to mean 0 and standard deviation 1 over the batch (MAPPO's
/// normalisation).
pub fn normalise(adv: &mut [f32]) {
    let n = adv.len().max(1) as f64;
    let mean = adv.iter().map(|&a| f64::from(a)).sum::<f64>() / n;
    let var = adv
        .iter()
        .map(|&a| (f64::from(a) - mean).powi(2))
        .sum::<f64>()
        / n;
    let sd = var.sqrt() + 1e-8;
    adv.iter_mut()
        .for_each(|a| *a = ((f64::from(*a) - mean) / sd) as f32);
}

/// log π(a) of every action for the `logits` row (log-softmax).
pub fn log_softmax(logits: &[f32], out: &mut [f32]) {
    let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let lse = logits.iter().map(|z| (z - max).exp()).sum::<f32>().ln() + max;
    out.iter_mut().zip(logits).for_each(|(o, z)| *o = z - lse);
}

/// What a minibatch's actor loss measured.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ActorStats {
    pub loss: f32,
    pub entropy: f32,
    /// The share of samples whose ratio was clipped out of the gradient.
    pub clipped: f32,
    /// The mean of log π_old − log π_new: an estimate of KL(π_old ‖ π_new).
    pub approx_kl: f32,
}

/// The PPO actor loss over `n` samples — mean of −min(r·A, clip(r, 1 − ε, 1 + ε)·A) minus
/// `entropy_coef` × the mean entropy, r = π(a)/π_old(a) — and its gradient with respect
/// to the logits (`dlogits`, [n, A], overwritten).
///
/// The min's gradient: inside [1 − ε, 1 + ε] both terms are equal and the clamp passes its
/// gradient, so it is r·A·∂log π(a); outside it, the unclipped term's when that is the
/// smaller (A > 0 below 1 − ε, A < 0 above 1 + ε), else none (PyTorch's rule at the
/// bounds: the clamp passes its gradient there).
pub fn actor_loss(
    logits: &[f32],
    actions: &[u8],
    old_logp: &[f32],
    adv: &[f32],
    clip: f32,
    entropy_coef: f32,
    dlogits: &mut [f32],
) -> ActorStats {
    let n = actions.len();
    let na = logits.len() / n.max(1);
    let mut logp = vec![0.0f32; na];
    let (mut loss, mut ent_sum, mut clipped, mut kl) = (0.0f32, 0.0f32, 0usize, 0.0f32);
    let inv_n = 1.0 / n.max(1) as f32;
    for i in 0..n {
        let z = &logits[i * na..(i + 1) * na];
        log_softmax(z, &mut logp);
        let a = actions[i] as usize;
        let r = (logp[a] - old_logp[i]).exp();
        let adv_i = adv[i];
        let rc = r.clamp(1.0 - clip, 1.0 + clip);
        loss -= (r * adv_i).min(rc * adv_i) * inv_n;
        kl += (old_logp[i] - logp[a]) * inv_n;
        let passes = if adv_i >= 0.0 {
            r <= 1.0 + clip
        } else {
            r >= 1.0 - clip
        };
        clipped += usize::from(!passes);
        let entropy: f32 = -logp.iter().map(|&l| l.exp() * l).sum::<f32>();
        ent_sum += entropy;
        let d = &mut dlogits[i * na..(i + 1) * na];
        // ∂(−r·A)/∂z_c = −r·A·(1[c = a] − p_c); ∂(−c·H)/∂z_c = c·p_c·(log p_c + H).
        let g = if passes { -r * adv_i * inv_n } else { 0.0 };
        for c in 0..na {
            let p = logp[c].exp();
            let own = if c == a { 1.0 } else { 0.0 };
            d[c] = g * (own - p) + entropy_coef * inv_n * p * (logp[c] + entropy);
        }
    }
    let entropy = ent_sum * inv_n;
    ActorStats {
        loss: loss - entropy_coef * entropy,
        entropy,
        clipped: clipped as f32 * inv_n,
        approx_kl: kl,
    }
}

/// ½·mean (V − R)² and its gradient with respect to the values (`dv`, overwritten);
/// samples with `mask` 0 count for nothing (pursuers no longer in the episode).
pub fn value_loss(values: &[f32], returns: &[f32], mask: &[f32], dv: &mut [f32]) -> f32 {
    let n = mask.iter().sum::<f32>().max(1.0);
    let mut loss = 0.0;
    for (((d, &v), &r), &m) in dv.iter_mut().zip(values).zip(returns).zip(mask) {
        let e = (v - r) * m;
        loss += 0.5 * e * e / n;
        *d = e / n;
    }
    loss
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Tensor, Var};

    #[test]
    fn gae_by_hand() {
        // γ = 0.9, λ = 0.5; rewards 1, 0, 2; values 0.5, 1.0, 1.5; bootstrap 2.0.
        let s = |reward, value, done| Step {
            reward,
            value,
            done,
        };
        let steps = [s(1.0, 0.5, false), s(0.0, 1.0, false), s(2.0, 1.5, false)];
        let (adv, ret) = gae(&steps, 2.0, 0.9, 0.5);
        // δ2 = 2 + 0.9·2 − 1.5 = 2.3; δ1 = 0 + 0.9·1.5 − 1 = 0.35; δ0 = 1 + 0.9 − 0.5 = 1.4.
        // A2 = 2.3; A1 = 0.35 + 0.45·2.3 = 1.385; A0 = 1.4 + 0.45·1.385 = 2.02325.
        let want = [2.02325f32, 1.385, 2.3];
        for (a, w) in adv.iter().zip(want) {
            assert!((a - w).abs() < 1e-5, "{adv:?}");
        }
        assert!((ret[0] - 2.52325).abs() < 1e-5 && (ret[2] - 3.8).abs() < 1e-5);
        // Done at the last step: no bootstrap; a done in the middle cuts the chain.
        let (adv, _) = gae(&[s(1.0, 0.5, true), s(2.0, 1.0, true)], 9.0, 0.9, 0.5);
        assert!(
            (adv[0] - 0.5).abs() < 1e-6 && (adv[1] - 1.0).abs() < 1e-6,
            "{adv:?}"
        );
        let mut a = vec![1.0, 2.0, 3.0, 6.0];
        normalise(&mut a);
        assert!(a.iter().sum::<f32>().abs() < 1e-5);
        let var = a.iter().map(|x| x * x).sum::<f32>() / 4.0;
        assert!((var - 1.0).abs() < 1e-4);
    }

    /// The same loss on candle; its gradient with respect to the logits by autodiff.
    fn candle_actor(
        logits: &[f32],
        n: usize,
        actions: &[u8],
        old: &[f32],
        adv: &[f32],
        clip: f32,
        c: f32,
    ) -> (f32, Vec<f32>) {
        let dev = Device::Cpu;
        let na = logits.len() / n;
        let z = Var::from_tensor(&Tensor::from_slice(logits, (n, na), &dev).unwrap()).unwrap();
        let logp = candle_nn::ops::log_softmax(z.as_tensor(), 1).unwrap();
        let idx = Tensor::from_slice(
            &actions.iter().map(|&a| a as u32).collect::<Vec<_>>(),
            (n, 1),
            &dev,
        )
        .unwrap();
        let lp_a = logp.gather(&idx, 1).unwrap().reshape(n).unwrap();
        let old = Tensor::from_slice(old, n, &dev).unwrap();
        let adv = Tensor::from_slice(adv, n, &dev).unwrap();
        let r = (lp_a - old).unwrap().exp().unwrap();
        let s1 = (&r * &adv).unwrap();
        let s2 = (r.clamp(1.0 - clip, 1.0 + clip).unwrap() * &adv).unwrap();
        let surrogate = s1.minimum(&s2).unwrap().mean_all().unwrap();
        let p = logp.exp().unwrap();
        let entropy = (&p * &logp)
            .unwrap()
            .sum(1)
            .unwrap()
            .neg()
            .unwrap()
            .mean_all()
            .unwrap();
        let loss = (surrogate.neg().unwrap() - (entropy * c as f64).unwrap()).unwrap();
        let g = loss.backward().unwrap();
        let d = g
            .get(z.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        (loss.to_scalar().unwrap(), d)
    }

    #[test]
    fn the_actor_loss_and_its_gradient_are_candles_autodiff() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let (n, na) = (64, 24);
        let logits: Vec<f32> = (0..n * na)
            .map(|_| rng.random_range(-2.0f32..2.0))
            .collect();
        let actions: Vec<u8> = (0..n).map(|_| rng.random_range(0..na as u8)).collect();
        let mut lp = vec![0.0; na];
        // Old log-probabilities near the new ones, some far enough to clip, both signs of
        // advantage.
        let old: Vec<f32> = (0..n)
            .map(|i| {
                log_softmax(&logits[i * na..(i + 1) * na], &mut lp);
                lp[actions[i] as usize] + rng.random_range(-0.6f32..0.6)
            })
            .collect();
        let adv: Vec<f32> = (0..n).map(|_| rng.random_range(-2.0f32..2.0)).collect();
        let mut d = vec![0.0; n * na];
        let stats = actor_loss(&logits, &actions, &old, &adv, 0.2, 0.01, &mut d);
        let (want_loss, want_d) = candle_actor(&logits, n, &actions, &old, &adv, 0.2, 0.01);
        assert!(
            (stats.loss - want_loss).abs() < 1e-5,
            "{} vs {want_loss}",
            stats.loss
        );
        assert!(stats.clipped > 0.1 && stats.clipped < 0.9, "{stats:?}");
        for (i, (a, b)) in d.iter().zip(&want_d).enumerate() {
            assert!((a - b).abs() < 1e-6, "logit {i}: {a} vs {b}");
        }
        // At the old policy every ratio is 1: nothing clipped, the KL estimate 0.
        let old0: Vec<f32> = (0..n)
            .map(|i| {
                log_softmax(&logits[i * na..(i + 1) * na], &mut lp);
                lp[actions[i] as usize]
            })
            .collect();
        let s0 = actor_loss(&logits, &actions, &old0, &adv, 0.2, 0.0, &mut d);
        assert_eq!(s0.clipped, 0.0);
        assert!(s0.approx_kl.abs() < 1e-6);
    }

    #[test]
    fn the_value_loss_ignores_masked_samples() {
        let mut dv = vec![0.0; 3];
        let l = value_loss(
            &[1.0, 2.0, 5.0],
            &[0.0, 2.0, 0.0],
            &[1.0, 1.0, 0.0],
            &mut dv,
        );
        assert!((l - 0.25).abs() < 1e-6);
        assert_eq!(dv, vec![0.5, 0.0, 0.0]);
    }
}
