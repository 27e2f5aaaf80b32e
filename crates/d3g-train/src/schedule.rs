//! Learning-rate schedule: linear warmup, then cosine decay to a floor.
//!
//! Each training phase (detector alone, then graph head + fine-tuning) runs its own
//! [`WarmupCosine`] over its own step range, as the paper trains the two phases separately.

use serde::{Deserialize, Serialize};

/// Linear warmup from 0 to 1 over `warmup_steps`, then cosine decay from 1 to
/// `final_ratio` at `total_steps`. The schedule gives a multiplier of the base LR.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct WarmupCosine {
    /// Steps of linear warmup (0 for none).
    pub warmup_steps: u64,
    /// Length of the whole schedule, warmup included.
    pub total_steps: u64,
    /// Multiplier reached at the end of the cosine (e.g. 0.01).
    pub final_ratio: f64,
}

impl WarmupCosine {
    /// Multiplier of the base learning rate at `step` (0-based, within this schedule).
    /// Steps past `total_steps` stay at `final_ratio`.
    pub fn factor(&self, step: u64) -> f64 {
        if self.total_steps == 0 {
            return 1.0;
        }
        let warmup = self.warmup_steps.min(self.total_steps);
        if step < warmup {
            return (step + 1) as f64 / warmup as f64;
        }
        let decay_len = self.total_steps - warmup;
        if decay_len == 0 {
            return 1.0;
        }
        let progress = ((step - warmup) as f64 / decay_len as f64).min(1.0);
        let cosine = 0.5 * (1.0 + (std::f64::consts::PI * progress).cos());
        self.final_ratio + (1.0 - self.final_ratio) * cosine
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn schedule() -> WarmupCosine {
        WarmupCosine {
            warmup_steps: 4,
            total_steps: 14,
            final_ratio: 0.1,
        }
    }

    #[test]
    fn warmup_is_linear_up_to_one() {
        let s = schedule();
        assert_eq!(s.factor(0), 0.25);
        assert_eq!(s.factor(1), 0.5);
        assert_eq!(s.factor(3), 1.0);
    }

    #[test]
    fn cosine_hits_half_way_and_floor() {
        let s = schedule();
        // Decay spans steps 4..14 (10 steps); step 9 is half way: 0.1 + 0.9 * 0.5.
        assert!((s.factor(4) - 1.0).abs() < 1e-12);
        assert!((s.factor(9) - 0.55).abs() < 1e-12);
        assert!((s.factor(14) - 0.1).abs() < 1e-12);
        assert!((s.factor(100) - 0.1).abs() < 1e-12);
    }

    #[test]
    fn decay_is_monotone_after_warmup() {
        let s = schedule();
        for step in 4..14 {
            assert!(s.factor(step + 1) <= s.factor(step));
        }
    }

    #[test]
    fn degenerate_schedules_do_not_divide_by_zero() {
        let none = WarmupCosine {
            warmup_steps: 0,
            total_steps: 0,
            final_ratio: 0.0,
        };
        assert_eq!(none.factor(5), 1.0);
        let all_warmup = WarmupCosine {
            warmup_steps: 10,
            total_steps: 3,
            final_ratio: 0.0,
        };
        assert!((all_warmup.factor(2) - 1.0).abs() < 1e-12);
        assert!(all_warmup.factor(0) > 0.0);
    }
}
