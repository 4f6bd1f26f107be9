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
        let text = std::fs::read_to_string(path).map_err(|e| PolicyError::io(path, e))?;
        let cfg_path = path.with_file_name("tokenizer_config.json");
        let pad = if cfg_path.exists() {
            let cfg =
                std::fs::read_to_string(&cfg_path).map_err(|e| PolicyError::io(&cfg_path, e))?;
            let v: serde_json::Value = serde_json::from_str(&cfg).map_err(|e| {
                PolicyError::Json { path: cfg_path.display().to_string(), message: e.to_string() }
            })?;
            config_pad_token(&v)
        } else {
            None
        };
        Self::from_json(&text, pad.as_deref(), max_length, padding, &path.display().to_string())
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
        Ok(Self { inner, origin: origin.into(), pad_id, max_length, padding })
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

    /// LeRobot's language preprocessing of a batch of tasks: newline rule, tokenizer,
    /// truncation and right padding.
    pub fn encode_tasks(&self, tasks: &[&str]) -> Result<Encoded> {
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
