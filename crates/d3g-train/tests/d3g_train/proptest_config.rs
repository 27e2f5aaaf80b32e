//! Property tests of the TOML configuration reader (`TrainConfig::from_toml`): a key that
//! no configuration struct has, put into any table at any depth, is an error naming the
//! file, the key and its table, never a silently ignored setting; a key one edit away from
//! a real one is met with a suggestion of a key that near.

use std::collections::BTreeSet;
use std::path::Path;

use d3g_train::TrainConfig;
use proptest::prelude::*;

/// The tables of a configuration (as `[a.b]` headers; "" is the top level).
const TABLES: &[&str] = &[
    "",
    "model",
    "model.detr",
    "model.detr.backbone",
    "model.detr.denoising",
    "model.graph",
    "loss",
    "loss.matcher",
    "loss.encoder",
    "synth",
];

/// Every key of every table (the preset's serialized fields, plus those left out while
/// `None`).
fn known_keys() -> BTreeSet<String> {
    fn walk(table: &toml::Table, out: &mut BTreeSet<String>) {
        for (k, v) in table {
            out.insert(k.clone());
            if let toml::Value::Table(t) = v {
                walk(t, out);
            }
        }
    }
    let mut out = BTreeSet::new();
    for preset in ["cpu_small", "tiny", "detr_r50"] {
        let cfg = TrainConfig::preset(preset).unwrap();
        walk(&toml::Table::try_from(&cfg).unwrap(), &mut out);
    }
    for k in [
        "data",
        "threads",
        "init_weights",
        "denoising",
        "groups",
        "label_noise",
        "box_noise",
        "query_nms_iou",
        "phase2_backbone_lr_mult",
        "val_limit",
    ] {
        out.insert(k.to_string());
    }
    out
}

/// The keys of `table` in the tiny preset (`denoising`'s from a config that has it).
fn keys_of(table: &str) -> Vec<String> {
    let mut cfg = TrainConfig::preset("tiny").unwrap();
    cfg.model.detr.denoising = Some(d3g_model::config::DenoisingConfig::dn_detr(1));
    let mut t = toml::Table::try_from(&cfg).unwrap();
    for part in table.split('.').filter(|p| !p.is_empty()) {
        t = t[part].as_table().unwrap().clone();
    }
    t.keys().cloned().collect()
}

/// A TOML document setting `key = value` in `table`; the denoising table is given whole,
/// since it has no defaults to merge into.
fn document(table: &str, key: &str, value: &str) -> String {
    let mut text = String::from("preset = \"tiny\"\n");
    match table {
        "" => text.push_str(&format!("{key} = {value}\n")),
        "model.detr.denoising" => text.push_str(&format!(
            "[{table}]\ngroups = 1\nlabel_noise = 0.2\nbox_noise = 0.4\n{key} = {value}\n"
        )),
        _ => text.push_str(&format!("[{table}]\n{key} = {value}\n")),
    }
    text
}

fn message(text: &str) -> Option<String> {
    TrainConfig::from_toml(None, text, Path::new("random.toml"))
        .err()
        .map(|e| e.to_string())
}

fn value() -> impl Strategy<Value = String> {
    prop_oneof![
        any::<i32>().prop_map(|v| v.to_string()),
        any::<bool>().prop_map(|v| v.to_string()),
        "[a-z]{0,6}".prop_map(|v| format!("\"{v}\"")),
        Just("[1, 2]".to_string()),
        Just("{ a = 1 }".to_string()),
    ]
}

fn place(table: &str) -> String {
    match table {
        "" => "at the top level".to_string(),
        t => format!("in table [{t}]"),
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    #[test]
    fn unknown_keys_are_refused_in_every_table(
        table in proptest::sample::select(TABLES),
        key in "[a-z][a-z0-9_]{0,15}",
        value in value(),
    ) {
        prop_assume!(!known_keys().contains(&key));
        let text = document(table, &key, &value);
        let msg = message(&text);
        prop_assert!(msg.is_some(), "accepted:\n{}", text);
        let msg = msg.unwrap();
        prop_assert!(msg.contains("random.toml"), "{}", msg);
        prop_assert!(msg.contains(&format!("unknown key `{key}`")), "{}", msg);
        prop_assert!(msg.contains(&place(table)), "{}", msg);
        prop_assert!(msg.contains("did you mean `"), "{}", msg);
    }

    #[test]
    fn a_key_one_edit_from_a_real_one_gets_a_suggestion_that_near(
        table in proptest::sample::select(TABLES),
        pick in any::<prop::sample::Index>(),
        at in any::<prop::sample::Index>(),
        letter in proptest::char::range('a', 'z'),
        edit in 0..3u8,
    ) {
        let keys = keys_of(table);
        let real = pick.get(&keys).clone();
        let mut chars: Vec<char> = real.chars().collect();
        let i = at.index(chars.len() + 1);
        match edit {
            0 => chars.insert(i, letter),
            1 if i < chars.len() && chars.len() > 1 => {
                chars.remove(i);
            }
            _ if i < chars.len() => chars[i] = letter,
            _ => chars.push(letter),
        }
        let typo: String = chars.into_iter().collect();
        prop_assume!(!known_keys().contains(&typo));
        let msg = message(&document(table, &typo, "1")).expect("a misspelt key is refused");
        prop_assert!(msg.contains(&place(table)), "{}", msg);
        let suggested = msg
            .split("did you mean `")
            .nth(1)
            .and_then(|rest| rest.split('`').next())
            .unwrap_or_default()
            .to_string();
        prop_assert!(keys.contains(&suggested), "{} not a key of [{}]: {}", suggested, table, msg);
        prop_assert!(strsim::levenshtein(&typo, &suggested) <= 1, "{}: {}", typo, msg);
    }
}
