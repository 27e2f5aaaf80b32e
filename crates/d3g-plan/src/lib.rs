//! Pick planning on a predicted dependency graph, for robot stacks that need the decision
//! and not the model: which objects can be picked now, and the shortest removal sequence
//! that frees a target.
//!
//! Depends on serde, serde_json, thiserror and pathfinding only (no candle, no other d3g
//! crate), and reads the prediction file any detector can write:
//!
//! ```
//! use d3g_plan::{plan, PlanConfig};
//!
//! // Three objects; object 0 is blocked by object 1 (1 lies on 0), 1 by 2.
//! let scores = [0.9, 0.8, 0.7];
//! let blocked_by = vec![
//!     vec![0.0, 0.9, 0.0],
//!     vec![0.0, 0.0, 0.8],
//!     vec![0.0, 0.0, 0.0],
//! ];
//! let cfg = PlanConfig { score_thresh: 0.5, edge_thresh: 0.5 };
//! let p = plan(&scores, &blocked_by, &cfg, Some(0)).unwrap();
//! assert_eq!(p.free_now, vec![2]);
//! assert_eq!(p.target.unwrap().removals, vec![2, 1]);
//! ```
//!
//! Convention: `blocked_by[i][j]` is the probability that object i is blocked by object j
//! (j lies on i and must be picked first); an object with no kept edge in its row is free.
#![deny(missing_docs)]

pub mod error;
pub mod plan;
pub mod prediction;

pub use error::PlanError;
pub use plan::{
    plan, plan_prediction, render_text, stored_list_disagreements, Plan, PlanConfig, TargetPlan,
};
pub use prediction::{assemble, Edge, PredictedObject, PredictionFile};
