//! MetaGraspNetV2 / D3GD data (filled by the data work; see docs/dataset.md).
