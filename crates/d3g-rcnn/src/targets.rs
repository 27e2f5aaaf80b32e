//! What the R-CNN detector trains on and hands between its stages, per image: the ground
//! truth ([`ImageTargets`], with optional [`InstanceMasks`]) and the RPN's [`Proposals`].

use crate::boxes::Box4;
use crate::error::{RcnnError, Result};

/// The instance masks of one image as a label map: pixel `(y, x)` holds `k + 1` where object
/// `k` is visible and 0 elsewhere (MetaGraspNetV2's `instances_objects`, whose instances do
/// not overlap), row-major `height × width`, in the frame of the model input.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct InstanceMasks {
    /// `(height, width)` of the map.
    pub size: (usize, usize),
    /// The labels, `height · width` of them.
    pub labels: Vec<u16>,
}

impl InstanceMasks {
    /// A label map after checking its length.
    ///
    /// # Errors
    /// [`RcnnError::LengthMismatch`] if `labels` is not `height · width` long.
    pub fn new(size: (usize, usize), labels: Vec<u16>) -> Result<Self> {
        if labels.len() != size.0 * size.1 {
            return Err(RcnnError::LengthMismatch {
                what: "instance mask labels",
                got: labels.len(),
                expected: size.0 * size.1,
            });
        }
        Ok(Self { size, labels })
    }

    /// Object `k`'s mask as 0/1 values (row-major, the map's size).
    pub fn binary(&self, k: usize) -> Vec<f32> {
        let want = k + 1;
        self.labels
            .iter()
            .map(|&l| if usize::from(l) == want { 1.0 } else { 0.0 })
            .collect()
    }
}

/// The ground truth of one image.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageTargets {
    /// Pixel `[x1, y1, x2, y2]` per object, in the model input's frame.
    pub boxes: Vec<Box4>,
    /// 0-based contiguous class per object (the detector's class index; the box head's
    /// background is the class count).
    pub classes: Vec<usize>,
    /// The objects' masks, when the data has them (the mask head trains only on images
    /// that do).
    pub masks: Option<InstanceMasks>,
}

impl ImageTargets {
    /// Checks that there is one class per box, each below `num_classes`, and finite boxes.
    ///
    /// # Errors
    /// [`RcnnError::LengthMismatch`], [`RcnnError::Param`] for a class out of range,
    /// [`RcnnError::NaN`] for a non-finite coordinate.
    pub fn validate(&self, num_classes: usize) -> Result<()> {
        if self.classes.len() != self.boxes.len() {
            return Err(RcnnError::LengthMismatch {
                what: "classes",
                got: self.classes.len(),
                expected: self.boxes.len(),
            });
        }
        if let Some(index) = self
            .boxes
            .iter()
            .position(|b| b.iter().any(|v| !v.is_finite()))
        {
            return Err(RcnnError::NaN {
                what: "ground-truth box",
                index,
            });
        }
        if let Some(&c) = self.classes.iter().find(|&&c| c >= num_classes) {
            return Err(RcnnError::Param(format!(
                "ground-truth class {c} is not below the class count {num_classes}"
            )));
        }
        Ok(())
    }
}

/// The RPN's proposals for one image, by descending objectness.
#[derive(Debug, Clone, PartialEq)]
pub struct Proposals {
    /// Pixel boxes, clipped to the image.
    pub boxes: Vec<Box4>,
    /// Their objectness logits.
    pub objectness: Vec<f32>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn masks_and_targets_are_checked() {
        assert!(InstanceMasks::new((2, 3), vec![0; 5]).is_err());
        let m = InstanceMasks::new((2, 2), vec![0, 1, 2, 1]).unwrap();
        assert_eq!(m.binary(0), vec![0.0, 1.0, 0.0, 1.0]);
        assert_eq!(m.binary(1), vec![0.0, 0.0, 1.0, 0.0]);
        let t = ImageTargets {
            boxes: vec![[0.0, 0.0, 1.0, 1.0]],
            classes: vec![3],
            masks: None,
        };
        assert!(t.validate(4).is_ok());
        assert!(t.validate(3).is_err());
        let bad = ImageTargets {
            boxes: vec![[0.0, f32::NAN, 1.0, 1.0]],
            ..t.clone()
        };
        assert!(bad.validate(4).is_err());
        let ragged = ImageTargets {
            classes: vec![],
            ..t
        };
        assert!(ragged.validate(4).is_err());
    }
}
