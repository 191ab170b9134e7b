//! What a training run does: the algorithm, the budget and the hyper-parameters. The
//! defaults are the paper's setup (REFERENCE.md, "Training"); a TOML file under `[train]`
//! overrides any of them.

use std::path::Path;

use crate::pursuit::CaptureRule;
use serde::{Deserialize, Serialize};

/// The paper's algorithm and its comparisons (§ V).
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    PartialOrd,
    Ord,
    Hash,
    Serialize,
    Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "kebab-case")]
pub enum Algo {
    /// Attention in the network and in the field (APF-A), KL regulariser.
    DacoopA,
    /// Mean embedding, plain APF.
    Dacoop,
    /// DACOOP-A without the KL regulariser.
    NoKl,
    /// Attention in the network only: plain APF, no KL.
    DacoopAtt,
    /// Mean embedding, 24 headings as actions.
    Me,
    /// Attention, 24 headings as actions.
    D3qnAtt,
    /// MAPPO with an attention critic (Iqbal & Sha's MAAC on the PPO backbone): a
    /// decentralised actor on each pursuer's own observation (ME's network and its 24
    /// headings) and a centralised critic attending over every pursuer's observation.
    Maac,
}

/// How a pursuer's action moves it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ActionSpace {
    /// The 24 (λ, η) pairs with attention-weighted inter-robot forces.
    ApfA,
    /// The 24 (λ, η) pairs with DACOOP's plain APF.
    PlainApf,
    /// 24 expected headings 15° apart, relative to the pursuer's own heading (as its
    /// observation is).
    Headings,
}

impl Algo {
    pub fn name(self) -> &'static str {
        match self {
            Algo::DacoopA => "dacoop-a",
            Algo::Dacoop => "dacoop",
            Algo::NoKl => "no-kl",
            Algo::DacoopAtt => "dacoop-att",
            Algo::Me => "me",
            Algo::D3qnAtt => "d3qn-att",
            Algo::Maac => "maac",
        }
    }

    pub fn mean_embedding(self) -> bool {
        matches!(self, Algo::Dacoop | Algo::Me | Algo::Maac)
    }

    /// Whether the loss has the KL term (DACOOP-A only).
    pub fn kl(self) -> bool {
        self == Algo::DacoopA
    }

    pub fn actions(self) -> ActionSpace {
        match self {
            Algo::DacoopA | Algo::NoKl => ActionSpace::ApfA,
            Algo::Dacoop | Algo::DacoopAtt => ActionSpace::PlainApf,
            Algo::Me | Algo::D3qnAtt | Algo::Maac => ActionSpace::Headings,
        }
    }
}

/// A training run's settings. Field names are the TOML keys.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    pub algo: Algo,
    pub seed: u64,
    /// A built-in arena name or an arena file.
    pub arena: String,
    pub pursuers: usize,
    pub episodes: usize,
    /// Episodes collected in parallel with the same network, before their learning steps.
    pub parallel_episodes: usize,
    /// Replay capacity (transitions).
    pub memory: usize,
    /// Learning starts once the memory holds this many transitions (default: full).
    pub learning_starts: Option<usize>,
    pub learn_steps_per_episode: usize,
    pub batch: usize,
    pub gamma: f64,
    pub lr: f64,
    /// Learning-rate steps: `[[episode, lr], …]`, each rate from that episode on.
    pub lr_after: Vec<(usize, f64)>,
    /// β reaches 1 at this episode (default: `episodes`).
    pub beta_episodes: Option<usize>,
    pub target_sync: u64,
    pub priority_alpha: f64,
    pub priority_beta_start: f64,
    pub priority_eps: f64,
    pub epsilon_start: f64,
    pub epsilon_min: f64,
    /// Subtracted from ε after every episode.
    pub epsilon_decay: f64,
    pub reward_clip: f64,
    pub kl_weight: f64,
    /// Validation checkpoint every this many episodes.
    pub validate_every: usize,
    pub validation_episodes: usize,
    /// Seed of the checkpoint validations (apart from `dacoop validate`'s default, 0).
    pub validation_seed: u64,
    /// The episode rule training and its validations are judged by (default: the
    /// reference's; see `dacoop validate --capture-rule`).
    pub capture_rule: CaptureRule,
    /// MAAC's own hyper-parameters (`[train.maac]`); its PPO update takes the
    /// `parallel_episodes` episodes of each round. The D3QN keys (memory, batch, lr,
    /// ε, β, priorities, target sync, KL) do not apply to it.
    pub maac: MaacConfig,
}

/// MAAC's hyper-parameters ("tuned independently", § V-A; docs/training.md says how).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MaacConfig {
    /// Adam's learning rate of the actor.
    pub lr: f64,
    /// Adam's learning rate of the critic.
    pub critic_lr: f64,
    /// Passes over each round's samples.
    pub epochs: usize,
    /// Minibatches a pass (the round's steps shuffled and split).
    pub minibatches: usize,
    /// PPO's ratio clip ε.
    pub clip: f64,
    /// GAE's λ.
    pub gae_lambda: f64,
    /// Weight of the policy's entropy in the actor's loss.
    pub entropy: f64,
    /// Gradients are scaled down to this L2 norm, actor and critic each.
    pub max_grad_norm: f64,
}

impl Default for MaacConfig {
    fn default() -> Self {
        MaacConfig {
            lr: 5e-4,
            critic_lr: 5e-4,
            epochs: 5,
            minibatches: 4,
            clip: 0.2,
            gae_lambda: 0.95,
            entropy: 0.01,
            max_grad_norm: 10.0,
        }
    }
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            algo: Algo::DacoopA,
            seed: 1,
            arena: "training".into(),
            pursuers: 3,
            episodes: 4000,
            parallel_episodes: 4,
            memory: 1_000_000,
            learning_starts: None,
            learn_steps_per_episode: 1000,
            batch: 128,
            gamma: 0.99,
            lr: 3e-5,
            lr_after: Vec::new(),
            beta_episodes: None,
            target_sync: 1000,
            priority_alpha: 0.6,
            priority_beta_start: 0.4,
            priority_eps: 0.01,
            epsilon_start: 1.0,
            epsilon_min: 0.01,
            epsilon_decay: 1.0 / 2000.0,
            reward_clip: 10.0,
            kl_weight: 0.05,
            validate_every: 100,
            validation_episodes: 100,
            validation_seed: 1_000_003,
            capture_rule: CaptureRule::REFERENCE,
            maac: MaacConfig::default(),
        }
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct File {
    train: TrainConfig,
}

impl TrainConfig {
    /// Reads `[train]` from a TOML file; errors name the file and the key.
    pub fn load(path: &Path) -> Result<TrainConfig, String> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| format!("cannot read {}: {e}", path.display()))?;
        let f: File =
            toml::from_str(&text).map_err(|e| format!("{}: {}", path.display(), e.message()))?;
        f.train
            .check()
            .map_err(|e| format!("{}: {e}", path.display()))?;
        Ok(f.train)
    }

    /// ε for episode `i` (0-based).
    pub fn epsilon(&self, i: usize) -> f64 {
        (self.epsilon_start - self.epsilon_decay * i as f64).max(self.epsilon_min)
    }

    /// β once `done` of the episodes are over: linear from the start value to 1.
    pub fn beta(&self, done: usize) -> f64 {
        let horizon = self.beta_episodes.unwrap_or(self.episodes).max(1);
        let f = (done as f64 / horizon as f64).min(1.0);
        self.priority_beta_start + (1.0 - self.priority_beta_start) * f
    }

    /// Adam's learning rate for the learning steps after episode `i` (0-based).
    pub fn lr_at(&self, i: usize) -> f64 {
        self.lr_after
            .iter()
            .filter(|(e, _)| *e <= i)
            .max_by_key(|(e, _)| *e)
            .map_or(self.lr, |(_, lr)| *lr)
    }

    /// Whether a run of `self` that has done `done` episodes is also, exactly, the first
    /// `done` episodes of a run of `new`: every key the same except the schedules' later
    /// parts and `episodes`. The error names the first key that disagrees.
    pub fn same_history(&self, new: &TrainConfig, done: usize) -> Result<(), String> {
        let mut a = self.clone();
        let mut b = new.clone();
        for c in [&mut a, &mut b] {
            c.episodes = 0;
            c.lr_after.clear();
            c.beta_episodes = None;
        }
        if let Some(d) = first_difference(&a, &b) {
            return Err(d);
        }
        for i in 0..=done {
            if self.lr_at(i) != new.lr_at(i) && i < done {
                return Err(format!(
                    "lr_after (episode {i}: the run learned at {}, now {})",
                    self.lr_at(i),
                    new.lr_at(i)
                ));
            }
            if i > 0 && self.beta(i) != new.beta(i) {
                return Err(format!(
                    "beta_episodes or episodes (β at episode {i}: the run had {}, now {})",
                    self.beta(i),
                    new.beta(i)
                ));
            }
        }
        Ok(())
    }

    pub fn learning_starts(&self) -> usize {
        self.learning_starts.unwrap_or(self.memory).min(self.memory)
    }

    /// Checks ranges; the error names the key.
    pub fn check(&self) -> Result<(), String> {
        let positive = [
            ("episodes", self.episodes),
            ("parallel_episodes", self.parallel_episodes),
            ("memory", self.memory),
            ("batch", self.batch),
            ("validate_every", self.validate_every),
            ("validation_episodes", self.validation_episodes),
        ];
        for (k, v) in positive {
            if v == 0 {
                return Err(format!("train.{k} must be at least 1"));
            }
        }
        if self.pursuers < 2 {
            return Err(format!(
                "train.pursuers = {}: DACOOP-A needs at least 2 pursuers",
                self.pursuers
            ));
        }
        if self.target_sync == 0 {
            return Err("train.target_sync must be at least 1".into());
        }
        self.capture_rule
            .check(self.pursuers)
            .map_err(|e| format!("train.capture_rule: {e}"))?;
        let unit = [
            ("gamma", self.gamma),
            ("priority_alpha", self.priority_alpha),
            ("priority_beta_start", self.priority_beta_start),
            ("epsilon_start", self.epsilon_start),
            ("epsilon_min", self.epsilon_min),
            ("epsilon_decay", self.epsilon_decay),
        ];
        for (k, v) in unit {
            if !(0.0..=1.0).contains(&v) {
                return Err(format!("train.{k} = {v}: must be within 0 and 1"));
            }
        }
        let pos = [
            ("lr", self.lr),
            ("priority_eps", self.priority_eps),
            ("reward_clip", self.reward_clip),
        ];
        for (k, v) in pos {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("train.{k} = {v}: must be positive"));
            }
        }
        for &(e, lr) in &self.lr_after {
            if !(lr.is_finite() && lr > 0.0) {
                return Err(format!(
                    "train.lr_after: episode {e}: lr {lr} must be positive"
                ));
            }
        }
        if self.beta_episodes == Some(0) {
            return Err("train.beta_episodes must be at least 1".into());
        }
        let m = &self.maac;
        for (k, v) in [("epochs", m.epochs), ("minibatches", m.minibatches)] {
            if v == 0 {
                return Err(format!("train.maac.{k} must be at least 1"));
            }
        }
        for (k, v) in [
            ("lr", m.lr),
            ("critic_lr", m.critic_lr),
            ("clip", m.clip),
            ("max_grad_norm", m.max_grad_norm),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("train.maac.{k} = {v}: must be positive"));
            }
        }
        for (k, v) in [("gae_lambda", m.gae_lambda), ("entropy", m.entropy)] {
            if !(v.is_finite() && (0.0..=1.0).contains(&v)) {
                return Err(format!("train.maac.{k} = {v}: must be within 0 and 1"));
            }
        }
        if !(self.kl_weight.is_finite() && self.kl_weight >= 0.0) {
            return Err(format!(
                "train.kl_weight = {}: must be 0 or more",
                self.kl_weight
            ));
        }
        Ok(())
    }
}

/// The first top-level key where two configs differ.
pub fn first_difference(a: &TrainConfig, b: &TrainConfig) -> Option<String> {
    let (a, b) = (serde_json::to_value(a).ok()?, serde_json::to_value(b).ok()?);
    let (a, b) = (a.as_object()?, b.as_object()?);
    a.iter()
        .find(|(k, v)| b.get(*k) != Some(v))
        .map(|(k, v)| format!("{k} (the run has {v}, now {})", b[k]))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedules_follow_the_reference() {
        let c = TrainConfig::default();
        assert_eq!(c.epsilon(0), 1.0);
        assert!((c.epsilon(1000) - 0.5).abs() < 1e-12);
        assert_eq!(c.epsilon(1990), 0.01f64.max(1.0 - 1990.0 / 2000.0));
        assert_eq!(c.epsilon(3000), 0.01);
        assert!((c.beta(0) - 0.4).abs() < 1e-12);
        assert!((c.beta(2000) - 0.7).abs() < 1e-12);
        assert_eq!(c.beta(9999), 1.0);
        assert_eq!(c.learning_starts(), 1_000_000);
    }

    #[test]
    fn a_run_extends_into_a_config_that_agrees_on_its_past() {
        let old = TrainConfig {
            episodes: 1400,
            lr: 2e-4,
            ..TrainConfig::default()
        };
        let new = TrainConfig {
            episodes: 1700,
            beta_episodes: Some(1400),
            lr_after: vec![(1400, 5e-5)],
            ..old.clone()
        };
        assert_eq!(new.lr_at(1399), 2e-4);
        assert_eq!(new.lr_at(1400), 5e-5);
        assert_eq!(new.beta(1400), 1.0);
        assert_eq!(new.beta(1600), 1.0);
        old.same_history(&new, 1400).unwrap();
        // Without the β horizon, β would have been lower during the run.
        let e = old
            .same_history(
                &TrainConfig {
                    beta_episodes: None,
                    ..new.clone()
                },
                1400,
            )
            .unwrap_err();
        assert!(e.contains("beta"), "{e}");
        // A rate change inside the run's past is another history.
        let e = old
            .same_history(
                &TrainConfig {
                    lr_after: vec![(1000, 5e-5)],
                    ..new.clone()
                },
                1400,
            )
            .unwrap_err();
        assert!(e.contains("lr_after"), "{e}");
        let e = old
            .same_history(&TrainConfig { seed: 9, ..new }, 1400)
            .unwrap_err();
        assert!(e.contains("seed"), "{e}");
    }

    #[test]
    fn files_override_and_bad_keys_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.toml");
        std::fs::write(&p, "[train]\nalgo = \"no-kl\"\nepisodes = 10\n").unwrap();
        let c = TrainConfig::load(&p).unwrap();
        assert_eq!((c.algo, c.episodes, c.batch), (Algo::NoKl, 10, 128));
        std::fs::write(&p, "[train]\nepisods = 10\n").unwrap();
        let e = TrainConfig::load(&p).unwrap_err();
        assert!(e.contains("episods") && e.contains("t.toml"), "{e}");
        std::fs::write(&p, "[train]\ngamma = 1.5\n").unwrap();
        let e = TrainConfig::load(&p).unwrap_err();
        assert!(e.contains("train.gamma"), "{e}");
        std::fs::write(&p, "[train]\nalgo = \"dqn\"\n").unwrap();
        let e = TrainConfig::load(&p).unwrap_err();
        assert!(e.contains("dqn"), "{e}");
    }
}
