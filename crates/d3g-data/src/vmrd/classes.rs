//! The 31 VMRD classes, numbered as VMRN numbers them (`datasets/vmrd.py`: `__background__`
//! is 0, so the classes are 1..=31 and a record's labels index a 32-logit classifier).
//!
//! Names are matched as the VMRN loader matches them: the annotation's `name`, stripped
//! and lower-cased.

/// Number of class logits including the background (max index + 1).
pub const NUM_CLASSES: usize = 32;

/// Class names in index order; `NAMES[k - 1]` is class `k`.
pub const NAMES: [&str; 31] = [
    "box",
    "banana",
    "notebook",
    "screwdriver",
    "toothpaste",
    "apple",
    "stapler",
    "mobile phone",
    "bottle",
    "pen",
    "mouse",
    "umbrella",
    "remote controller",
    "cans",
    "tape",
    "knife",
    "wrench",
    "cup",
    "charger",
    "badminton",
    "wallet",
    "wrist developer",
    "glasses",
    "pliers",
    "headset",
    "toothbrush",
    "card",
    "paper",
    "towel",
    "shaver",
    "watch",
];

/// The name of class `index` (1..=31); `None` for 0 (background) and past 31.
pub fn name(index: u32) -> Option<&'static str> {
    (index as usize)
        .checked_sub(1)
        .and_then(|k| NAMES.get(k))
        .copied()
}

/// The class index of an annotation's `name` (stripped, lower-cased, as VMRN reads it).
pub fn index(name: &str) -> Option<u32> {
    let name = name.trim().to_lowercase();
    NAMES.iter().position(|n| *n == name).map(|k| k as u32 + 1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vmrn_order_and_lookup() {
        assert_eq!(name(1), Some("box"));
        assert_eq!(name(8), Some("mobile phone"));
        assert_eq!(name(31), Some("watch"));
        assert_eq!((name(0), name(32)), (None, None));
        assert_eq!(index(" Mobile Phone\n"), Some(8));
        assert_eq!(index("cup"), Some(18));
        assert_eq!(index("mug"), None);
        assert!((1..=31).all(|k| index(name(k).unwrap()) == Some(k)));
        assert_eq!(NAMES.len() + 1, NUM_CLASSES);
    }
}
