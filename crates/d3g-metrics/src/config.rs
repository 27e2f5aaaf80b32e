//! What to compute and how: the protocol (`d3g` reference or `clean`) and its settings.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::error::MetricsError;

/// Which definition of the metrics to apply (see docs/metrics.md for every difference).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Protocol {
    /// The released D3G evaluation (paolotron/D3G 3e1e3d4), quirks Q1–Q9 and the VMRN
    /// metrics of spec §4 included, with its crashing bugs fixed as their evident intent.
    #[default]
    D3g,
    /// The same metrics with the reference defects fixed: standard IoU, no triplet
    /// duplication or truncation, score-ordered matching, the more probable direction of a
    /// pair predicted both ways, recall divided by npos, decimal COCO thresholds.
    Clean,
}

impl Protocol {
    /// The name used on the command line and in reports.
    pub fn as_str(self) -> &'static str {
        match self {
            Protocol::D3g => "d3g",
            Protocol::Clean => "clean",
        }
    }
}

impl fmt::Display for Protocol {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for Protocol {
    type Err = MetricsError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "d3g" => Ok(Protocol::D3g),
            "clean" => Ok(Protocol::Clean),
            other => Err(MetricsError::UnknownProtocol {
                given: other.to_string(),
            }),
        }
    }
}

/// Settings of one evaluation. Build with [`EvalConfig::new`], then change fields.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalConfig {
    /// Which definition of the metrics to apply.
    pub protocol: Protocol,
    /// OR/OP/IA keep predictions with score **>** this (reference `GRAPH_THRESH`: 0.5). The
    /// class confusion ([`crate::confusion`]) uses the same predictions.
    pub score_thresh: f64,
    /// Replace every label by 0 before scoring (the paper's real test set).
    pub classless: bool,
    /// A predicted edge exists when its probability is **>** this (0.5 in both protocols).
    pub edge_thresh: f64,
    /// AP_rel per-image cut. `d3g`: number of ranked *entries* (each triplet is entered
    /// twice, so 100 entries hold 50 triplets), default `Some(100)`. `clean`: number of
    /// triplets, default `None` (no cut).
    pub rel_top_k: Option<usize>,
    /// R@K: `d3g` counts the first K entries of the duplicated list (≈ K/2 relations);
    /// `clean` the first K triplets. Default 50.
    pub recall_k: usize,
    /// `clean` only: rank relation triplets by s_i·s_j·p_ij instead of s_i·s_j.
    pub rank_by_edge_prob: bool,
    /// Keep the AP_rel precision–recall points in the report (one per ranked candidate).
    pub keep_pr_curve: bool,
}

impl EvalConfig {
    /// The defaults of `protocol`: score threshold 0.5, edges at p > 0.5, label-aware,
    /// AP_rel top-100 entries (`d3g`) or no cut (`clean`), R@50, ranking by s_i·s_j.
    pub fn new(protocol: Protocol) -> Self {
        Self {
            protocol,
            score_thresh: 0.5,
            classless: false,
            edge_thresh: 0.5,
            rel_top_k: match protocol {
                Protocol::D3g => Some(100),
                Protocol::Clean => None,
            },
            recall_k: 50,
            rank_by_edge_prob: false,
            keep_pr_curve: true,
        }
    }

    /// Checks the settings: thresholds finite in [0, 1), a non-zero cut, and
    /// `rank_by_edge_prob` only with the `clean` protocol.
    pub fn validate(&self) -> Result<(), MetricsError> {
        for (field, v) in [
            ("score_thresh", self.score_thresh),
            ("edge_thresh", self.edge_thresh),
        ] {
            if !(0.0..1.0).contains(&v) {
                return Err(MetricsError::Config {
                    field,
                    problem: format!("{v} is outside [0, 1)"),
                });
            }
        }
        if self.rel_top_k == Some(0) {
            return Err(MetricsError::Config {
                field: "rel_top_k",
                problem: "must be at least 1 (use None for no cut)".into(),
            });
        }
        if self.recall_k == 0 {
            return Err(MetricsError::Config {
                field: "recall_k",
                problem: "must be at least 1".into(),
            });
        }
        if self.rank_by_edge_prob && self.protocol == Protocol::D3g {
            return Err(MetricsError::Config {
                field: "rank_by_edge_prob",
                problem: "the d3g protocol ranks by s_i·s_j only; use the clean protocol".into(),
            });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn protocol_names_round_trip() {
        for p in [Protocol::D3g, Protocol::Clean] {
            assert_eq!(p.as_str().parse::<Protocol>().unwrap(), p);
        }
        assert_eq!(Protocol::default(), Protocol::D3g);
        let err = "D3G".parse::<Protocol>().unwrap_err().to_string();
        assert!(err.contains("\"D3G\""), "{err}");
    }

    #[test]
    fn validate_rejects_bad_settings() {
        let mut c = EvalConfig::new(Protocol::D3g);
        c.validate().unwrap();
        c.score_thresh = f64::NAN;
        assert!(c
            .validate()
            .unwrap_err()
            .to_string()
            .contains("score_thresh"));
        let mut c = EvalConfig::new(Protocol::D3g);
        c.rank_by_edge_prob = true;
        assert!(c
            .validate()
            .unwrap_err()
            .to_string()
            .contains("rank_by_edge_prob"));
        c.protocol = Protocol::Clean;
        c.validate().unwrap();
        c.rel_top_k = Some(0);
        assert!(c.validate().unwrap_err().to_string().contains("rel_top_k"));
    }
}
