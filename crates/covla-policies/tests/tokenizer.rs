//! Language preprocessing against `transformers` 5.5.4 + LeRobot 0.6.1's rule (newline, then
//! `tokenizer(..., max_length, truncation=True, padding, padding_side="right")`) on a small
//! word-level tokenizer.json written here. Expected ids were produced by
//! `AutoTokenizer.from_pretrained` on the same two files (lerobot venv).
#![allow(clippy::unwrap_used)]

use std::path::PathBuf;

use covla_policies::tokenizer::{LanguageTokenizer, PadTo, with_newline};

/// A WordLevel model (vocab below), Lowercase normaliser, whitespace split keeping `"\n"`,
/// `<s>` prepended by the post-processor; written with the Python `tokenizers` library.
const TOKENIZER_JSON: &str = r#"{"version":"1.0","truncation":null,"padding":null,"added_tokens":[{"id":0,"content":"<pad>","single_word":false,"lstrip":false,"rstrip":false,"normalized":false,"special":true},{"id":1,"content":"<s>","single_word":false,"lstrip":false,"rstrip":false,"normalized":false,"special":true},{"id":2,"content":"<unk>","single_word":false,"lstrip":false,"rstrip":false,"normalized":false,"special":true}],"normalizer":{"type":"Lowercase"},"pre_tokenizer":{"type":"Split","pattern":{"Regex":"\\S+|\\n"},"behavior":"Removed","invert":true},"post_processor":{"type":"TemplateProcessing","single":[{"SpecialToken":{"id":"<s>","type_id":0}},{"Sequence":{"id":"A","type_id":0}}],"pair":[{"SpecialToken":{"id":"<s>","type_id":0}},{"Sequence":{"id":"A","type_id":0}},{"Sequence":{"id":"B","type_id":0}}],"special_tokens":{"<s>":{"id":"<s>","ids":[1],"tokens":["<s>"]}}},"decoder":null,"model":{"type":"WordLevel","vocab":{"<pad>":0,"<s>":1,"<unk>":2,"pick":3,"up":4,"the":5,"red":6,"cube":7,"and":8,"place":9,"it":10,"on":11,"plate":12,"\n":13,"put":14,"in":15,"bowl":16},"unk_token":"<unk>"}}"#;

const TOKENIZER_CONFIG: &str = r#"{"tokenizer_class": "PreTrainedTokenizerFast", "pad_token": "<pad>", "model_max_length": 1000000}"#;

const TASKS: [&str; 3] = [
    "Pick up the red cube and place it on the plate",
    "put the cube in the bowl\n",
    "pick up the GREEN cube",
];

fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("covla-tok-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn write_tokenizer(name: &str, with_config: bool) -> PathBuf {
    let d = temp_dir(name);
    std::fs::write(d.join("tokenizer.json"), TOKENIZER_JSON).unwrap();
    if with_config {
        std::fs::write(d.join("tokenizer_config.json"), TOKENIZER_CONFIG).unwrap();
    }
    d.join("tokenizer.json")
}

fn mask_of(lens: &[usize], width: usize) -> Vec<Vec<bool>> {
    lens.iter().map(|&n| (0..width).map(|i| i < n).collect()).collect()
}

#[test]
fn ids_and_masks_match_transformers() {
    let path = write_tokenizer("match", true);
    let full = [
        vec![1, 3, 4, 5, 6, 7, 8, 9, 10, 11, 5, 12, 13],
        vec![1, 14, 5, 7, 15, 5, 16, 13],
        vec![1, 3, 4, 5, 2, 7, 13],
    ];
    let pad = |row: &Vec<i64>, w: usize| {
        let mut r = row.clone();
        r.resize(w, 0);
        r
    };
    // Truncated to 6 (the special token counts), with either padding rule.
    let trunc6 = vec![vec![1, 3, 4, 5, 6, 7], vec![1, 14, 5, 7, 15, 5], vec![1, 3, 4, 5, 2, 7]];
    for padding in [PadTo::Longest, PadTo::MaxLength] {
        let t = LanguageTokenizer::from_file(&path, 6, padding).unwrap();
        let e = t.encode_tasks(&TASKS).unwrap();
        assert_eq!(e.ids, trunc6);
        assert_eq!(e.mask, mask_of(&[6, 6, 6], 6));
    }
    let t = LanguageTokenizer::from_file(&path, 16, PadTo::Longest).unwrap();
    let e = t.encode_tasks(&TASKS).unwrap();
    assert_eq!(e.ids, full.iter().map(|r| pad(r, 13)).collect::<Vec<_>>());
    assert_eq!(e.mask, mask_of(&[13, 8, 7], 13));
    let t = LanguageTokenizer::from_file(&path, 16, PadTo::MaxLength).unwrap();
    let e = t.encode_tasks(&TASKS).unwrap();
    assert_eq!(e.ids, full.iter().map(|r| pad(r, 16)).collect::<Vec<_>>());
    assert_eq!(e.mask, mask_of(&[13, 8, 7], 16));
    // A single task with "longest" is not padded at all.
    let t = LanguageTokenizer::from_file(&path, 16, PadTo::Longest).unwrap();
    let e = t.encode_tasks(&[TASKS[1]]).unwrap();
    assert_eq!(e.ids, vec![full[1].clone()]);
    let _ = std::fs::remove_dir_all(path.parent().unwrap());
    let (ids, mask) = t.tokenize(&TASKS).unwrap();
    assert_eq!(ids.size(), [3, 13]);
    assert_eq!(ids.kind(), tch::Kind::Int64);
    assert_eq!(mask.kind(), tch::Kind::Bool);
    assert_eq!(mask.sum(tch::Kind::Int64).int64_value(&[]), 28);
}

#[test]
fn newline_rule_appends_once() {
    assert_eq!(with_newline("a b"), "a b\n");
    assert_eq!(with_newline("a b\n"), "a b\n");
    let t = LanguageTokenizer::from_file(&write_tokenizer("nl", true), 16, PadTo::Longest).unwrap();
    // Already ending in "\n": the same ids as without it.
    let a = t.encode_tasks(&["put the cube"]).unwrap();
    let b = t.encode_tasks(&["put the cube\n"]).unwrap();
    assert_eq!(a, b);
    assert_eq!(a.ids[0].last(), Some(&13));
    assert_eq!(t.encode_raw(&["put the cube"]).unwrap().ids, vec![vec![1, 14, 5, 7]]);
}

#[test]
fn pad_token_is_required() {
    let path = write_tokenizer("nopad", false);
    let err = LanguageTokenizer::from_file(&path, 8, PadTo::Longest).unwrap_err();
    assert!(err.to_string().contains("no pad token"), "{err}");
    let err = LanguageTokenizer::from_json(TOKENIZER_JSON, Some("<nope>"), 8, PadTo::Longest, "x")
        .unwrap_err();
    assert!(err.to_string().contains("not in the vocabulary"), "{err}");
    assert!(PadTo::parse(Some("bucket")).is_err());
    assert_eq!(PadTo::parse(None).unwrap(), PadTo::Longest);
}

#[test]
fn tabletop_tokenizer_covers_every_instruction() {
    use covla_policies::tabletop::{
        TABLETOP_TOKENIZER_MAX_LENGTH, tabletop_instructions, tabletop_tokenizer,
    };
    let t = tabletop_tokenizer(TABLETOP_TOKENIZER_MAX_LENGTH).unwrap();
    let inst = tabletop_instructions();
    assert!(inst.len() >= 30, "{} instructions", inst.len());
    let unk = i64::from(t.token_to_id("<unk>").unwrap());
    let bos = i64::from(t.token_to_id("<s>").unwrap());
    let nl = i64::from(t.token_to_id("\n").unwrap());
    let refs: Vec<&str> = inst.iter().map(String::as_str).collect();
    let e = t.encode_tasks(&refs).unwrap();
    for (i, (ids, mask)) in e.ids.iter().zip(&e.mask).enumerate() {
        let n = mask.iter().filter(|m| **m).count();
        // <s>, one id per word, "\n": nothing truncated, nothing unknown.
        assert_eq!(n, inst[i].split_whitespace().count() + 2, "{}", inst[i]);
        assert!(n < TABLETOP_TOKENIZER_MAX_LENGTH);
        assert_eq!(ids[0], bos);
        assert_eq!(ids[n - 1], nl);
        assert!(!ids[..n].contains(&unk), "{}", inst[i]);
        assert!(ids[n..].iter().all(|&p| p == i64::from(t.pad_id())));
    }
    // Distinct instructions give distinct token sequences.
    let mut seqs = e.ids.clone();
    seqs.sort();
    seqs.dedup();
    assert_eq!(seqs.len(), inst.len());
    // Ids `transformers` 5.5.4 gives for the same tokenizer.json (`PreTrainedTokenizerFast`,
    // pad token from its padding section, max_length 24, padding "longest", right side).
    let e = t
        .encode_tasks(&[
            "put the orange disc in the bowl and put the cyan triangle on the plate",
            "pick up the blue triangle and place it in the bowl",
        ])
        .unwrap();
    assert_eq!(
        e.ids,
        vec![
            vec![2, 36, 6, 34, 29, 18, 6, 11, 12, 36, 6, 35, 31, 15, 6, 16, 3],
            vec![2, 4, 5, 6, 28, 31, 12, 13, 14, 18, 6, 11, 3, 0, 0, 0, 0],
        ]
    );
    assert_eq!(e.mask[1].iter().filter(|m| **m).count(), 13);
}
