//! Episode rules: when captures end an episode and which pursuers count in the
//! teammate-collision test. The default is the reference's rule, exactly as REFERENCE.md
//! states it; the variants exist for team sizes the reference was never run at
//! (docs/experiments.md, "Generalisation").
//!
//! Under the reference rule an episode succeeds only when every pursuer has captured, and
//! a pursuer that has captured (it stands still beside the frozen evader) still counts in
//! every other pursuer's teammate test: with five or more pursuers, closing in on the
//! evader means closing in on those already standing there, and most episodes end in a
//! collision with a captured pursuer.

use std::fmt;
use std::str::FromStr;

/// How an episode's captures and teammate collisions are judged.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct CaptureRule {
    /// Captured pursuers leave the teammate-collision test: they hold position and are a
    /// collision to nobody (they stay virtual obstacles in everyone's potential field and
    /// observation, as in the reference).
    pub exempt_captured: bool,
    /// The episode succeeds once this many pursuers have captured (before the last step);
    /// `None` is the reference's "every pursuer".
    pub quorum: Option<usize>,
}

impl CaptureRule {
    /// The reference's rule.
    pub const REFERENCE: CaptureRule = CaptureRule {
        exempt_captured: false,
        quorum: None,
    };

    /// Whether this is the reference's rule.
    pub fn is_reference(&self) -> bool {
        *self == CaptureRule::REFERENCE
    }

    /// Checks the rule against a team of `n` pursuers.
    pub fn check(&self, n: usize) -> Result<(), String> {
        match self.quorum {
            Some(k) if k > n => Err(format!(
                "capture rule {self}: a quorum of {k} can never be reached by {n} pursuers"
            )),
            _ => Ok(()),
        }
    }

    /// How many captures end an episode of `n` pursuers as a success.
    pub fn needed(&self, n: usize) -> usize {
        self.quorum.unwrap_or(n).min(n)
    }
}

impl fmt::Display for CaptureRule {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match (self.exempt_captured, self.quorum) {
            (false, None) => f.write_str("reference"),
            (true, None) => f.write_str("exempt-captured"),
            (false, Some(k)) => write!(f, "quorum-{k}"),
            (true, Some(k)) => write!(f, "exempt-captured+quorum-{k}"),
        }
    }
}

impl FromStr for CaptureRule {
    type Err = String;

    /// `reference`, `exempt-captured`, `quorum-K`, or both variants joined by `+`.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let bad = |why: &str| {
            format!(
                "capture rule '{s}': {why} (expected reference, exempt-captured, quorum-K, \
                 or exempt-captured+quorum-K)"
            )
        };
        if s == "reference" {
            return Ok(CaptureRule::REFERENCE);
        }
        let mut rule = CaptureRule::REFERENCE;
        for part in s.split('+') {
            if part == "exempt-captured" && !rule.exempt_captured {
                rule.exempt_captured = true;
            } else if let Some(k) = part.strip_prefix("quorum-") {
                if rule.quorum.is_some() {
                    return Err(bad("quorum given twice"));
                }
                let k: usize = k
                    .parse()
                    .map_err(|_| bad(&format!("'{k}' is not a pursuer count")))?;
                if k == 0 {
                    return Err(bad("a quorum is at least 1 pursuer"));
                }
                rule.quorum = Some(k);
            } else {
                return Err(bad(&format!("unknown part '{part}'")));
            }
        }
        Ok(rule)
    }
}

impl serde::Serialize for CaptureRule {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> serde::Deserialize<'de> for CaptureRule {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_bad_names_say_what_is_wrong() {
        for name in [
            "reference",
            "exempt-captured",
            "quorum-2",
            "exempt-captured+quorum-7",
        ] {
            let rule: CaptureRule = name.parse().unwrap();
            assert_eq!(rule.to_string(), name);
        }
        assert_eq!(
            "quorum-3+exempt-captured".parse::<CaptureRule>().unwrap(),
            CaptureRule {
                exempt_captured: true,
                quorum: Some(3)
            }
        );
        for (bad, why) in [
            ("quorum-0", "at least 1"),
            ("quorum-x", "'x' is not"),
            ("quorum-2+quorum-3", "twice"),
            ("exempt", "unknown part 'exempt'"),
            ("", "unknown part ''"),
        ] {
            let e = bad.parse::<CaptureRule>().unwrap_err();
            assert!(e.contains(why) && e.contains("expected reference"), "{e}");
        }
        assert!(CaptureRule::default().is_reference());
        let q4: CaptureRule = "quorum-4".parse().unwrap();
        assert!(q4.check(3).unwrap_err().contains("never be reached by 3"));
        assert_eq!((q4.needed(5), q4.needed(4)), (4, 4));
        assert_eq!(CaptureRule::REFERENCE.needed(6), 6);
    }
}
