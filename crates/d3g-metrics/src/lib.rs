//! D3G evaluation metrics (filled by the metrics work; see docs/metrics.md).
