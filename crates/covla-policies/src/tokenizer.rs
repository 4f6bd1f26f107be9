//! SmolVLA's language preprocessing as LeRobot 0.6.1's processor pipeline does it: append `"\n"`
//! to each task (`NewLineTaskProcessorStep`), then the VLM tokenizer with truncation to
//! `tokenizer_max_length` and right padding, either to the longest task of the batch or to the
//! maximum length (`TokenizerProcessorStep` with `pad_language_to`).
//!
//! The tokenizer is a Hugging Face `tokenizer.json` run by the `tokenizers` crate, the same
//! library behind `transformers`' fast tokenizers, so ids agree by construction once the
//! truncation and padding settings are those `transformers` passes to it.

use std::borrow::Cow;
use std::path::Path;

use tokenizers::{
    PaddingDirection, PaddingParams, PaddingStrategy, Tokenizer, TruncationDirection,
    TruncationParams, TruncationStrategy,
};

use crate::nn::{Kind, Tensor};
use crate::smolvla::SmolVlaConfig;
use crate::{PolicyError, Result};

/// How a batch of token sequences is padded (LeRobot's `pad_language_to`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PadTo {
    /// To the longest sequence of the batch (`"longest"`, SmolVLA's default).
    Longest,
    /// Always to the maximum length (`"max_length"`).
    MaxLength,
}

impl PadTo {
    /// Parses LeRobot's `pad_language_to` (`None` means `"longest"`, the config default).
    pub fn parse(s: Option<&str>) -> Result<Self> {
        match s {
            None | Some("longest") => Ok(Self::Longest),
            Some("max_length") => Ok(Self::MaxLength),
            Some(o) => Err(PolicyError::Config(format!("pad_language_to `{o}`"))),
        }
    }

    /// LeRobot's spelling (`longest`, `max_length`).
    pub fn name(self) -> &'static str {
        match self {
            Self::Longest => "longest",
            Self::MaxLength => "max_length",
        }
    }
}

/// Token ids and attention mask of a batch, as plain vectors (every row has the same length).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Encoded {
    /// Token ids, one row per task.
    pub ids: Vec<Vec<i64>>,
    /// True for real tokens, false for padding.
    pub mask: Vec<Vec<bool>>,
}

impl Encoded {
    /// `(tokens (B, T) int64, attention_mask (B, T) bool)` on the CPU.
    pub fn tensors(&self) -> Result<(Tensor, Tensor)> {
        let b = self.ids.len() as i64;
        let t = self.ids.first().map_or(0, Vec::len) as i64;
        let ids: Vec<i64> = self.ids.concat();
        let mask: Vec<bool> = self.mask.concat();
        Ok((
            Tensor::f_from_slice(&ids)?.f_reshape([b, t])?,
            Tensor::f_from_slice(&mask)?.f_reshape([b, t])?.f_to_kind(Kind::Bool)?,
        ))
    }
}

/// `NewLineTaskProcessorStep`: the task with a trailing `"\n"` unless it already ends in one.
pub fn with_newline(task: &str) -> Cow<'_, str> {
    if task.ends_with('\n') { Cow::Borrowed(task) } else { Cow::Owned(format!("{task}\n")) }
}

/// A `tokenizer.json` with SmolVLA's truncation and padding settings.
#[derive(Clone)]
pub struct LanguageTokenizer {
    inner: Tokenizer,
    origin: String,
    pad_id: u32,
    max_length: usize,
    padding: PadTo,
    /// SmolVLA's `NewLineTaskProcessorStep` runs before the tokenizer; X-VLA has none.
    newline: bool,
}

impl std::fmt::Debug for LanguageTokenizer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LanguageTokenizer")
            .field("origin", &self.origin)
            .field("vocab", &self.vocab_size())
            .field("pad_id", &self.pad_id)
            .field("max_length", &self.max_length)
            .field("padding", &self.padding)
            .finish()
    }
}

/// `pad_token` of a `tokenizer_config.json` (a string or an AddedToken object).
fn config_pad_token(v: &serde_json::Value) -> Option<String> {
    match v.get("pad_token")? {
        serde_json::Value::String(s) => Some(s.clone()),
        o => o.get("content").and_then(|c| c.as_str()).map(str::to_owned),
    }
}

impl LanguageTokenizer {
    /// Loads `tokenizer.json`. The pad token is found as `transformers` finds it: `pad_token`
    /// of a `tokenizer_config.json` beside the file, else the padding section of the
    /// tokenizer.json itself; a tokenizer without one cannot pad and is an error.
    pub fn from_file(path: &Path, max_length: usize, padding: PadTo) -> Result<Self> {
        TokenizerFiles::read(path)?.tokenizer(max_length, padding, &path.display().to_string())
    }

    /// Loads a tokenizer for a policy config (its `tokenizer_max_length` and `pad_language_to`).
    pub fn for_config(path: &Path, config: &SmolVlaConfig) -> Result<Self> {
        let padding = PadTo::parse(config.pad_language_to.as_deref())?;
        Self::from_file(path, config.tokenizer_max_length, padding)
    }

    /// Parses tokenizer.json text; `pad_token` overrides the file's padding section.
    pub fn from_json(
        json: &str,
        pad_token: Option<&str>,
        max_length: usize,
        padding: PadTo,
        origin: &str,
    ) -> Result<Self> {
        let err = |message: String| PolicyError::Tokenizer { origin: origin.into(), message };
        let mut inner: Tokenizer = json.parse().map_err(|e| err(format!("{e}")))?;
        if max_length == 0 {
            return Err(err("max_length is 0".into()));
        }
        let pad_token = match pad_token {
            Some(p) => p.to_owned(),
            None => inner.get_padding().map(|p| p.pad_token.clone()).ok_or_else(|| {
                err("no pad token (neither tokenizer_config.json nor the padding section names one)"
                    .into())
            })?,
        };
        let pad_id = inner
            .token_to_id(&pad_token)
            .ok_or_else(|| err(format!("pad token `{pad_token}` is not in the vocabulary")))?;
        // What `transformers` sets on the backend for `truncation=True, padding=...,
        // padding_side="right"`; `tokenizer.json`'s own settings are overridden the same way.
        inner
            .with_truncation(Some(TruncationParams {
                direction: TruncationDirection::Right,
                max_length,
                strategy: TruncationStrategy::LongestFirst,
                stride: 0,
            }))
            .map_err(|e| err(format!("{e}")))?;
        inner.with_padding(Some(PaddingParams {
            strategy: match padding {
                PadTo::Longest => PaddingStrategy::BatchLongest,
                PadTo::MaxLength => PaddingStrategy::Fixed(max_length),
            },
            direction: PaddingDirection::Right,
            pad_to_multiple_of: None,
            pad_id,
            pad_type_id: 0,
            pad_token,
        }));
        Ok(Self { inner, origin: origin.into(), pad_id, max_length, padding, newline: true })
    }

    /// The tokenizer with SmolVLA's newline rule on (the default) or off (X-VLA's pipeline
    /// tokenises the task as it is).
    pub fn with_newline_rule(mut self, on: bool) -> Self {
        self.newline = on;
        self
    }

    /// Vocabulary size including added tokens (the embedding table needs at least this many rows).
    pub fn vocab_size(&self) -> usize {
        self.inner.get_vocab_size(true)
    }

    /// The id padding positions get.
    pub fn pad_id(&self) -> u32 {
        self.pad_id
    }

    /// The truncation length.
    pub fn max_length(&self) -> usize {
        self.max_length
    }

    /// The padding rule.
    pub fn padding(&self) -> PadTo {
        self.padding
    }

    /// The id of a token, if it is in the vocabulary.
    pub fn token_to_id(&self, token: &str) -> Option<u32> {
        self.inner.token_to_id(token)
    }

    /// Tokenises a batch of tasks exactly as given (no newline rule), with special tokens.
    pub fn encode_raw(&self, texts: &[&str]) -> Result<Encoded> {
        if texts.is_empty() {
            return Ok(Encoded { ids: Vec::new(), mask: Vec::new() });
        }
        let err = |e: tokenizers::Error| PolicyError::Tokenizer {
            origin: self.origin.clone(),
            message: e.to_string(),
        };
        // `encode_batch` without its rayon pool: per-text encoding then batch padding is the
        // same computation, and pool threads would compete with libtorch's on small batches.
        let mut encs = texts
            .iter()
            .map(|t| self.inner.encode(*t, true))
            .collect::<std::result::Result<Vec<_>, _>>()
            .map_err(err)?;
        if let Some(params) = self.inner.get_padding() {
            tokenizers::pad_encodings(&mut encs, params).map_err(err)?;
        }
        Ok(Encoded {
            ids: encs.iter().map(|e| e.get_ids().iter().map(|&i| i64::from(i)).collect()).collect(),
            mask: encs
                .iter()
                .map(|e| e.get_attention_mask().iter().map(|&m| m != 0).collect())
                .collect(),
        })
    }

    /// LeRobot's language preprocessing of a batch of tasks: newline rule (when on), tokenizer,
    /// truncation and right padding.
    pub fn encode_tasks(&self, tasks: &[&str]) -> Result<Encoded> {
        if !self.newline {
            return self.encode_raw(tasks);
        }
        let with_nl: Vec<Cow<'_, str>> = tasks.iter().map(|t| with_newline(t)).collect();
        let refs: Vec<&str> = with_nl.iter().map(|c| c.as_ref()).collect();
        self.encode_raw(&refs)
    }

    /// [`Self::encode_tasks`] as `(tokens (B, T) int64, attention_mask (B, T) bool)` tensors.
    pub fn tokenize(&self, tasks: &[&str]) -> Result<(Tensor, Tensor)> {
        self.encode_tasks(tasks)?.tensors()
    }
}

/// Special tokens of [`word_level_json`]: padding, unknown word, start of text.
pub const WORD_LEVEL_SPECIALS: [&str; 3] = ["<pad>", "<unk>", "<s>"];

/// A word-level `tokenizer.json` over the words of `texts`: lower-cased, split on spaces with
/// `"\n"` kept as a token (LeRobot's newline rule then ends every task with it), `<s>` prepended,
/// `<pad>` as pad token (also named in the padding section, so the file alone suffices).
/// Words are numbered in first-seen order after the three special tokens.
pub fn word_level_json<'a>(texts: impl IntoIterator<Item = &'a str>) -> Result<String> {
    let mut vocab: Vec<String> = WORD_LEVEL_SPECIALS.iter().map(|s| s.to_string()).collect();
    vocab.push("\n".into());
    for t in texts {
        for w in t.to_lowercase().split_whitespace() {
            if !vocab.iter().any(|v| v == w) {
                vocab.push(w.to_owned());
            }
        }
    }
    let vocab_map: serde_json::Map<String, serde_json::Value> =
        vocab.iter().enumerate().map(|(i, w)| (w.clone(), serde_json::json!(i))).collect();
    let added: Vec<serde_json::Value> = WORD_LEVEL_SPECIALS
        .iter()
        .enumerate()
        .map(|(i, s)| {
            serde_json::json!({"id": i, "content": s, "single_word": false, "lstrip": false,
                "rstrip": false, "normalized": false, "special": true})
        })
        .collect();
    let bos = WORD_LEVEL_SPECIALS[2];
    let j = serde_json::json!({
        "version": "1.0",
        "truncation": null,
        "padding": {"strategy": "BatchLongest", "direction": "Right", "pad_to_multiple_of": null,
            "pad_id": 0, "pad_type_id": 0, "pad_token": WORD_LEVEL_SPECIALS[0]},
        "added_tokens": added,
        "normalizer": {"type": "Lowercase"},
        "pre_tokenizer": {"type": "Split", "pattern": {"Regex": "\\S+|\\n"}, "behavior": "Removed",
            "invert": true},
        "post_processor": {"type": "TemplateProcessing",
            "single": [{"SpecialToken": {"id": bos, "type_id": 0}}, {"Sequence": {"id": "A", "type_id": 0}}],
            "pair": [{"SpecialToken": {"id": bos, "type_id": 0}}, {"Sequence": {"id": "A", "type_id": 0}},
                {"Sequence": {"id": "B", "type_id": 0}}],
            "special_tokens": {bos: {"id": bos, "ids": [2], "tokens": [bos]}}},
        "decoder": null,
        "model": {"type": "WordLevel", "vocab": vocab_map, "unk_token": WORD_LEVEL_SPECIALS[1]},
    });
    serde_json::to_string_pretty(&j).map_err(|e| PolicyError::Config(e.to_string()))
}

/// A tokenizer's files as text: `tokenizer.json` and, when it has one, the
/// `tokenizer_config.json` that names its pad token (as SmolVLM2's does).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TokenizerFiles {
    /// `tokenizer.json`.
    pub json: String,
    /// `tokenizer_config.json`.
    pub config: Option<String>,
}

impl TokenizerFiles {
    /// A `tokenizer.json` whose padding section names the pad token.
    pub fn from_json(json: String) -> Self {
        Self { json, config: None }
    }

    /// Reads `tokenizer.json` and the `tokenizer_config.json` beside it, if any.
    pub fn read(tokenizer_json: &Path) -> Result<Self> {
        let json = std::fs::read_to_string(tokenizer_json)
            .map_err(|e| PolicyError::io(tokenizer_json, e))?;
        let cfg_path = tokenizer_json.with_file_name("tokenizer_config.json");
        let config = if cfg_path.is_file() {
            Some(std::fs::read_to_string(&cfg_path).map_err(|e| PolicyError::io(&cfg_path, e))?)
        } else {
            None
        };
        Ok(Self { json, config })
    }

    /// The tokenizer with `max_length` and `padding`.
    pub fn tokenizer(
        &self,
        max_length: usize,
        padding: PadTo,
        origin: &str,
    ) -> Result<LanguageTokenizer> {
        let pad = match &self.config {
            Some(c) => {
                let v: serde_json::Value =
                    serde_json::from_str(c).map_err(|e| PolicyError::Json {
                        path: format!("{origin} tokenizer_config.json"),
                        message: e.to_string(),
                    })?;
                config_pad_token(&v)
            }
            None => None,
        };
        LanguageTokenizer::from_json(&self.json, pad.as_deref(), max_length, padding, origin)
    }

    /// Writes `tokenizer.json` and `tokenizer_config.json` into `dir` (a config is written
    /// even when none was read, so `transformers`' `AutoTokenizer` opens the folder).
    pub fn write(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| PolicyError::io(dir, e))?;
        let tj = dir.join("tokenizer.json");
        std::fs::write(&tj, &self.json).map_err(|e| PolicyError::io(&tj, e))?;
        let config = match &self.config {
            Some(c) => c.clone(),
            None => {
                let v: serde_json::Value = serde_json::from_str(&self.json).map_err(|e| {
                    PolicyError::Json { path: tj.display().to_string(), message: e.to_string() }
                })?;
                let pad = v.pointer("/padding/pad_token").cloned().unwrap_or_default();
                // SmolVLM's processor and LeRobot read the image tokens' ids from these.
                let doc = serde_json::json!({
                    "tokenizer_class": "PreTrainedTokenizerFast",
                    "pad_token": pad,
                    "padding_side": "right",
                    "model_max_length": 8192,
                    "extra_special_tokens": {
                        "fake_image_token": "<fake_token_around_image>",
                        "image_token": "<image>",
                        "global_image_token": "<global-img>",
                        "end_of_utterance_token": "<end_of_utterance>",
                    },
                });
                serde_json::to_string_pretty(&doc)
                    .map_err(|e| PolicyError::Config(e.to_string()))?
            }
        };
        let cp = dir.join("tokenizer_config.json");
        std::fs::write(&cp, config).map_err(|e| PolicyError::io(&cp, e))
    }
}

/// Special tokens of [`byte_level_json`] after the 256 byte tokens: padding, start and end of
/// text, and SmolVLM's image tokens (so a processor built on it finds them).
pub const BYTE_LEVEL_SPECIALS: [&str; 6] = [
    "<|pad|>",
    "<|im_start|>",
    "<end_of_utterance>",
    "<fake_token_around_image>",
    "<image>",
    "<global-img>",
];

/// A byte-level BPE `tokenizer.json` without merges (every UTF-8 byte is one token, GPT-2's
/// byte alphabet) and [`BYTE_LEVEL_SPECIALS`]: any text tokenises, with no vocabulary to
/// ship. It stands in for SmolVLM2's tokenizer in random-weight policies (`covla policy init`),
/// whose token ids mean nothing yet; `<|im_start|>` is prepended as SmolVLM2's tokenizer does.
pub fn byte_level_json() -> Result<String> {
    // GPT-2's byte-to-unicode table: printable bytes map to themselves, the rest to 256 + n.
    let mut printable: Vec<u32> = (33..=126).chain(161..=172).chain(174..=255).collect();
    let mut chars = printable.clone();
    let mut n = 0;
    for b in 0..=255u32 {
        if !printable.contains(&b) {
            printable.push(b);
            chars.push(256 + n);
            n += 1;
        }
    }
    let mut pairs: Vec<(u32, u32)> = printable.into_iter().zip(chars).collect();
    pairs.sort_unstable();
    let mut vocab = serde_json::Map::new();
    for (b, c) in &pairs {
        let ch = char::from_u32(*c)
            .ok_or_else(|| PolicyError::Config(format!("byte {b} has no character")))?;
        vocab.insert(ch.to_string(), serde_json::json!(b));
    }
    let base = vocab.len();
    let added: Vec<serde_json::Value> = BYTE_LEVEL_SPECIALS
        .iter()
        .enumerate()
        .map(|(i, s)| {
            vocab.insert((*s).to_owned(), serde_json::json!(base + i));
            serde_json::json!({"id": base + i, "content": s, "single_word": false,
                "lstrip": false, "rstrip": false, "normalized": false, "special": true})
        })
        .collect();
    let (pad, bos) = (BYTE_LEVEL_SPECIALS[0], BYTE_LEVEL_SPECIALS[1]);
    let j = serde_json::json!({
        "version": "1.0",
        "truncation": null,
        "padding": {"strategy": "BatchLongest", "direction": "Right", "pad_to_multiple_of": null,
            "pad_id": base, "pad_type_id": 0, "pad_token": pad},
        "added_tokens": added,
        "normalizer": null,
        "pre_tokenizer": {"type": "ByteLevel", "add_prefix_space": false, "trim_offsets": true,
            "use_regex": true},
        "post_processor": {"type": "TemplateProcessing",
            "single": [{"SpecialToken": {"id": bos, "type_id": 0}}, {"Sequence": {"id": "A", "type_id": 0}}],
            "pair": [{"SpecialToken": {"id": bos, "type_id": 0}}, {"Sequence": {"id": "A", "type_id": 0}},
                {"Sequence": {"id": "B", "type_id": 0}}],
            "special_tokens": {bos: {"id": bos, "ids": [base + 1], "tokens": [bos]}}},
        "decoder": {"type": "ByteLevel", "add_prefix_space": true, "trim_offsets": true,
            "use_regex": true},
        "model": {"type": "BPE", "dropout": null, "unk_token": null,
            "continuing_subword_prefix": null, "end_of_word_suffix": null, "fuse_unk": false,
            "byte_fallback": false, "ignore_merges": false, "vocab": vocab, "merges": []},
    });
    serde_json::to_string_pretty(&j).map_err(|e| PolicyError::Config(e.to_string()))
}

#[cfg(test)]
mod byte_level_tests {
    use super::*;

    #[test]
    fn every_text_tokenises_to_its_bytes() {
        let files = TokenizerFiles::from_json(byte_level_json().unwrap());
        let t = files.tokenizer(64, PadTo::Longest, "test").unwrap();
        assert_eq!(t.vocab_size(), 256 + BYTE_LEVEL_SPECIALS.len());
        let e = t.encode_raw(&["pick é\n", "a"]).unwrap();
        // <|im_start|>, then one token per UTF-8 byte ("é" is two), padded with <|pad|>.
        let bytes: Vec<i64> = "pick é\n".bytes().map(i64::from).collect();
        assert_eq!(e.ids[0][0], 257);
        assert_eq!(&e.ids[0][1..], bytes.as_slice());
        assert_eq!(e.ids[1][..2], [257, i64::from(b'a')]);
        assert!(e.ids[1][2..].iter().all(|&i| i == 256));
        assert_eq!(e.mask[1].iter().filter(|m| **m).count(), 2);
    }

    #[test]
    fn written_files_read_back_with_their_pad_token() {
        let dir = std::env::temp_dir().join(format!("covla-tokfiles-{}", std::process::id()));
        let files = TokenizerFiles::from_json(byte_level_json().unwrap());
        files.write(&dir).unwrap();
        let back = TokenizerFiles::read(&dir.join("tokenizer.json")).unwrap();
        assert_eq!(back.json, files.json);
        let t = back.tokenizer(8, PadTo::MaxLength, "test").unwrap();
        assert_eq!(t.pad_id(), 256);
        assert_eq!(t.encode_tasks(&["x"]).unwrap().ids[0].len(), 8);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
