//! Prioritised experience replay on a sum tree (REFERENCE.md, "Training"): priority
//! (|TD| + ε)^α, sampling proportional to priority in `batch` equal segments of the total,
//! importance-sampling weights (N·P(i))^−β normalised by the batch's largest, and new
//! transitions stored at the largest priority seen so far.
//!
//! Owns: transition storage and priorities. Must not touch: the network (the learner
//! hands back |TD| per sampled transition).

use rand::Rng;

use super::net::Batch;

/// One pursuer's transition, as collected.
#[derive(Debug, Clone, PartialEq)]
pub struct Transition {
    pub obs: Vec<f32>,
    pub action: u8,
    /// Already normalised and clipped.
    pub reward: f32,
    pub next_obs: Vec<f32>,
    pub done: bool,
}

/// Replay memory with proportional prioritisation.
#[derive(Debug, Clone)]
pub struct Replay {
    width: usize,
    capacity: usize,
    /// Leaves start at `leaves`; node i has children 2i and 2i + 1; node 1 is the total.
    leaves: usize,
    tree: Vec<f64>,
    pub(crate) obs: Vec<f32>,
    pub(crate) next_obs: Vec<f32>,
    pub(crate) actions: Vec<u8>,
    pub(crate) rewards: Vec<f32>,
    pub(crate) done: Vec<u8>,
    /// Next slot written (oldest once full).
    pub(crate) next: usize,
    pub(crate) len: usize,
    /// Largest priority seen, (|TD| + ε)^α.
    pub(crate) max_priority: f64,
    pub alpha: f64,
    pub eps: f64,
}

/// A sampled batch and where it came from.
pub struct Sample {
    pub batch: Batch,
    pub slots: Vec<usize>,
}

impl Replay {
    /// An empty memory for `capacity` transitions of observations `width` wide.
    pub fn new(capacity: usize, width: usize, alpha: f64, eps: f64) -> Replay {
        let capacity = capacity.max(1);
        let leaves = capacity.next_power_of_two();
        Replay {
            width,
            capacity,
            leaves,
            tree: vec![0.0; 2 * leaves],
            obs: Vec::with_capacity(capacity * width),
            next_obs: Vec::with_capacity(capacity * width),
            actions: Vec::with_capacity(capacity),
            rewards: Vec::with_capacity(capacity),
            done: Vec::with_capacity(capacity),
            next: 0,
            len: 0,
            max_priority: 1.0,
            alpha,
            eps,
        }
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn is_full(&self) -> bool {
        self.len == self.capacity
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }

    pub fn width(&self) -> usize {
        self.width
    }

    /// Sum of all priorities.
    pub fn total(&self) -> f64 {
        self.tree[1]
    }

    /// The priority stored for `slot`.
    pub fn priority(&self, slot: usize) -> f64 {
        self.tree[self.leaves + slot]
    }

    /// Stores a transition at the largest priority seen, replacing the oldest when full.
    pub fn push(&mut self, t: &Transition) {
        debug_assert_eq!(t.obs.len(), self.width);
        let slot = self.next;
        if self.len < self.capacity {
            self.obs.extend_from_slice(&t.obs);
            self.next_obs.extend_from_slice(&t.next_obs);
            self.actions.push(t.action);
            self.rewards.push(t.reward);
            self.done.push(t.done as u8);
            self.len += 1;
        } else {
            let w = self.width;
            self.obs[slot * w..(slot + 1) * w].copy_from_slice(&t.obs);
            self.next_obs[slot * w..(slot + 1) * w].copy_from_slice(&t.next_obs);
            self.actions[slot] = t.action;
            self.rewards[slot] = t.reward;
            self.done[slot] = t.done as u8;
        }
        self.set(slot, self.max_priority);
        self.next = (slot + 1) % self.capacity;
    }

    fn set(&mut self, slot: usize, p: f64) {
        let mut i = self.leaves + slot;
        self.tree[i] = p;
        while i > 1 {
            i /= 2;
            self.tree[i] = self.tree[2 * i] + self.tree[2 * i + 1];
        }
    }

    /// The slot whose cumulative priority range holds `u` (0 ≤ u < total).
    fn find(&self, mut u: f64) -> usize {
        let mut i = 1;
        while i < self.leaves {
            let left = self.tree[2 * i];
            if u < left {
                i *= 2;
            } else {
                u -= left;
                i = 2 * i + 1;
            }
        }
        // Rounding can land past the last filled slot; its priority is then zero.
        (i - self.leaves).min(self.len - 1)
    }

    /// Draws `n` transitions, one uniformly within each of `n` equal segments of the total
    /// priority, with importance-sampling weights for `beta`. None when empty.
    pub fn sample<R: Rng + ?Sized>(&self, n: usize, beta: f64, rng: &mut R) -> Option<Sample> {
        if self.len == 0 || n == 0 {
            return None;
        }
        let total = self.total();
        let seg = total / n as f64;
        let w = self.width;
        let mut slots = Vec::with_capacity(n);
        let mut weights = Vec::with_capacity(n);
        for j in 0..n {
            let u = (j as f64 + rng.random::<f64>()) * seg;
            let mut slot = self.find(u.min(total * (1.0 - 1e-12)));
            if self.priority(slot) <= 0.0 {
                // Only possible through rounding: fall back to the most recent transition.
                slot = (self.next + self.capacity - 1) % self.capacity;
            }
            let p = self.priority(slot) / total;
            weights.push((self.len as f64 * p).powf(-beta));
            slots.push(slot);
        }
        let max_w = weights.iter().cloned().fold(f64::MIN_POSITIVE, f64::max);
        let mut b = Batch {
            obs: Vec::with_capacity(n * w),
            actions: Vec::with_capacity(n),
            rewards: Vec::with_capacity(n),
            next_obs: Vec::with_capacity(n * w),
            done: Vec::with_capacity(n),
            weights: weights.iter().map(|x| (x / max_w) as f32).collect(),
            width: w,
        };
        for &s in &slots {
            b.obs.extend_from_slice(&self.obs[s * w..(s + 1) * w]);
            b.next_obs
                .extend_from_slice(&self.next_obs[s * w..(s + 1) * w]);
            b.actions.push(self.actions[s] as u32);
            b.rewards.push(self.rewards[s]);
            b.done.push(self.done[s] as f32);
        }
        Some(Sample { batch: b, slots })
    }

    /// New priorities (|TD| + ε)^α for the sampled slots.
    pub fn update(&mut self, slots: &[usize], td_abs: &[f32]) {
        for (&s, &td) in slots.iter().zip(td_abs) {
            let td = if td.is_finite() { td as f64 } else { 0.0 };
            let p = (td + self.eps).powf(self.alpha);
            self.max_priority = self.max_priority.max(p);
            self.set(s, p);
        }
    }

    /// The stored priorities of the filled slots, for checkpoints.
    pub fn priorities(&self) -> Vec<f64> {
        self.tree[self.leaves..self.leaves + self.len].to_vec()
    }

    /// Rebuilds the memory from a checkpoint's arrays. Errors say which array is wrong.
    #[allow(clippy::too_many_arguments)]
    pub fn restore(
        &mut self,
        obs: Vec<f32>,
        next_obs: Vec<f32>,
        actions: Vec<u8>,
        rewards: Vec<f32>,
        done: Vec<u8>,
        priorities: Vec<f64>,
        next: usize,
        max_priority: f64,
    ) -> Result<(), String> {
        let len = actions.len();
        let w = self.width;
        if len > self.capacity {
            return Err(format!(
                "{len} transitions do not fit a memory of {}",
                self.capacity
            ));
        }
        for (name, got, want) in [
            ("obs", obs.len(), len * w),
            ("next_obs", next_obs.len(), len * w),
            ("rewards", rewards.len(), len),
            ("done", done.len(), len),
            ("priorities", priorities.len(), len),
        ] {
            if got != want {
                return Err(format!("replay.{name} holds {got} values, expected {want}"));
            }
        }
        if next >= self.capacity || (len < self.capacity && next != len) {
            return Err(format!("replay write position {next} does not fit {len}"));
        }
        if priorities.iter().any(|p| !(p.is_finite() && *p >= 0.0)) {
            return Err("replay.priorities holds a negative or non-finite value".into());
        }
        self.obs = obs;
        self.next_obs = next_obs;
        self.actions = actions;
        self.rewards = rewards;
        self.done = done;
        self.len = len;
        self.next = next;
        self.max_priority = max_priority;
        self.tree.iter_mut().for_each(|x| *x = 0.0);
        for (s, p) in priorities.into_iter().enumerate() {
            self.tree[self.leaves + s] = p;
        }
        for i in (1..self.leaves).rev() {
            self.tree[i] = self.tree[2 * i] + self.tree[2 * i + 1];
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn t(v: f32) -> Transition {
        Transition {
            obs: vec![v; 3],
            action: (v as u8) % 24,
            reward: v,
            next_obs: vec![v + 0.5; 3],
            done: false,
        }
    }

    #[test]
    fn sampling_follows_the_priorities() {
        let mut r = Replay::new(4, 3, 1.0, 0.0);
        for i in 0..4 {
            r.push(&t(i as f32));
        }
        // Priorities 1, 2, 3, 4 (α = 1, ε = 0) → probabilities 0.1 … 0.4.
        r.update(&[0, 1, 2, 3], &[1.0, 2.0, 3.0, 4.0]);
        assert!((r.total() - 10.0).abs() < 1e-12);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let mut counts = [0usize; 4];
        for _ in 0..5000 {
            let s = r.sample(4, 1.0, &mut rng).unwrap();
            for &slot in &s.slots {
                counts[slot] += 1;
            }
        }
        let n: usize = counts.iter().sum();
        for (i, c) in counts.iter().enumerate() {
            let p = *c as f64 / n as f64;
            let want = (i + 1) as f64 / 10.0;
            assert!((p - want).abs() < 0.02, "slot {i}: {p} vs {want}");
        }
    }

    #[test]
    fn weights_correct_for_the_sampling_bias() {
        let mut r = Replay::new(2, 3, 1.0, 0.0);
        r.push(&t(0.0));
        r.push(&t(1.0));
        r.update(&[0, 1], &[1.0, 3.0]);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let s = r.sample(2, 1.0, &mut rng).unwrap();
        // Segment 0 of [0, 4) covers slot 0 (p 0.25), segment 1 slot 1 (p 0.75):
        // (N·P)^−1 = 2 and 2/3, normalised by the largest.
        assert_eq!(s.slots, vec![0, 1]);
        assert!((s.batch.weights[0] - 1.0).abs() < 1e-6);
        assert!((s.batch.weights[1] - 1.0 / 3.0).abs() < 1e-6);
        assert_eq!(s.batch.obs, vec![0.0, 0.0, 0.0, 1.0, 1.0, 1.0]);
        assert_eq!(s.batch.next_obs[3], 1.5);
        // β = 0 means no correction.
        let s = r.sample(2, 0.0, &mut rng).unwrap();
        assert!(s.batch.weights.iter().all(|&w| (w - 1.0).abs() < 1e-6));
    }

    #[test]
    fn new_transitions_enter_at_the_largest_priority_and_replace_the_oldest() {
        let mut r = Replay::new(3, 3, 0.6, 0.01);
        for i in 0..3 {
            r.push(&t(i as f32));
        }
        assert!(r.is_full());
        r.update(&[0, 1, 2], &[0.0, 5.0, 1.0]);
        let top = (5.0f64 + 0.01).powf(0.6);
        assert!((r.priority(1) - top).abs() < 1e-12);
        assert!((r.priority(0) - 0.01f64.powf(0.6)).abs() < 1e-12);
        r.push(&t(9.0));
        // Slot 0 was the oldest.
        assert_eq!(r.len(), 3);
        assert_eq!(r.rewards[0], 9.0);
        assert!((r.priority(0) - top).abs() < 1e-12);
        assert!((r.total() - (2.0 * top + 1.01f64.powf(0.6))).abs() < 1e-9);
    }

    #[test]
    fn restore_rebuilds_the_same_memory_and_rejects_wrong_arrays() {
        let mut a = Replay::new(5, 3, 0.6, 0.01);
        for i in 0..7 {
            a.push(&t(i as f32));
        }
        a.update(&[1, 3], &[2.0, 0.5]);
        let mut b = Replay::new(5, 3, 0.6, 0.01);
        b.restore(
            a.obs.clone(),
            a.next_obs.clone(),
            a.actions.clone(),
            a.rewards.clone(),
            a.done.clone(),
            a.priorities(),
            a.next,
            a.max_priority,
        )
        .unwrap();
        let mut r1 = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut r2 = r1.clone();
        let (s1, s2) = (
            a.sample(4, 0.5, &mut r1).unwrap(),
            b.sample(4, 0.5, &mut r2).unwrap(),
        );
        assert_eq!(s1.slots, s2.slots);
        assert_eq!(s1.batch.weights, s2.batch.weights);
        let err = b
            .restore(
                vec![0.0; 2],
                vec![],
                vec![1],
                vec![0.0],
                vec![0],
                vec![1.0],
                1,
                1.0,
            )
            .unwrap_err();
        assert!(err.contains("replay.obs"), "{err}");
    }
}
