//! LoRA and SoRA adapters on SmolVLA and X-VLA ([`LoraModel`]): targets, PEFT adapter folders in and out, merge/unmerge,
//! SoRA pruning.
//!
//! Inside covla an adapter on the linear layer at path `P` is `P.lora_A.weight` (r, in),
//! `P.lora_B.weight` (out, r) and, for SoRA, `P.lora_gate` (r,). PEFT saves
//! `base_model.model.P.lora_A.weight`; the prefix is mapped here and nowhere else.

use std::collections::BTreeMap;
use std::path::Path;

use covla_params::{DType, Data, ParamSet, Role};
use regex::Regex;
use serde_json::{Value, json};

use crate::nn::{Kind, Linear, paramset_tensor};
use crate::smolvla::policy::{SmolVlaPolicy, TrainMode, read_safetensors};
use crate::{PolicyError, Result};

/// PEFT's key prefix for the wrapped model.
pub const PEFT_PREFIX: &str = "base_model.model.";

/// LeRobot's default SmolVLA targets: the expert's q/v projections and the five projections.
pub const LEROBOT_DEFAULT_TARGETS: &str = r"(model\.vlm_with_expert\.lm_expert\..*\.(q|v)_proj|model\.(state_proj|action_in_proj|action_out_proj|action_time_mlp_in|action_time_mlp_out))";

/// Every linear layer of the expert plus the five projections.
pub const EXPERT_AND_PROJECTIONS: &str = r"(model\.vlm_with_expert\.lm_expert\..*_proj|model\.(state_proj|action_in_proj|action_out_proj|action_time_mlp_in|action_time_mlp_out))";

/// Every linear layer, the VLM's included (vision, connector, text), except the unused lm_head.
pub const ALL_LINEAR: &str = r"(model\.vlm_with_expert\.(vlm\.model\..*|lm_expert\..*)|model\.(state_proj|action_in_proj|action_out_proj|action_time_mlp_in|action_time_mlp_out))";

type Matcher = Box<dyn Fn(&str) -> bool>;

/// Which linear layers get adapters.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LoraTargets {
    /// [`LEROBOT_DEFAULT_TARGETS`] (what `lerobot-train --peft.r=…` uses).
    LeRobotDefault,
    /// [`EXPERT_AND_PROJECTIONS`].
    ExpertAndProjections,
    /// [`ALL_LINEAR`] (the Co-VLA paper's "all linear layers").
    AllLinear,
    /// A PEFT-style regex, matched against the whole module path.
    Regex(String),
    /// PEFT's list form: a module matches if its path equals an entry or ends with `.entry`.
    Names(Vec<String>),
}

impl LoraTargets {
    pub(crate) fn matcher(&self) -> Result<Matcher> {
        let re = |s: &str| -> Result<Matcher> {
            let r = Regex::new(&format!("^(?:{s})$"))
                .map_err(|e| PolicyError::Config(format!("target regex: {e}")))?;
            Ok(Box::new(move |k: &str| r.is_match(k)))
        };
        match self {
            Self::LeRobotDefault => re(LEROBOT_DEFAULT_TARGETS),
            Self::ExpertAndProjections => re(EXPERT_AND_PROJECTIONS),
            Self::AllLinear => re(ALL_LINEAR),
            Self::Regex(s) => re(s),
            Self::Names(v) => {
                let v = v.clone();
                Ok(Box::new(move |k: &str| {
                    v.iter().any(|t| k == t || k.ends_with(&format!(".{t}")))
                }))
            }
        }
    }
}

/// LoRA settings (PEFT's names).
#[derive(Debug, Clone, PartialEq)]
pub struct LoraConfig {
    /// Default rank.
    pub r: i64,
    /// Default alpha (scale = alpha / r).
    pub lora_alpha: f64,
    /// Target layers.
    pub targets: LoraTargets,
    /// Per-module ranks (PEFT `rank_pattern`, keys matched as `(.*\.)?key`).
    pub rank_pattern: BTreeMap<String, i64>,
    /// Per-module alphas (PEFT `alpha_pattern`).
    pub alpha_pattern: BTreeMap<String, f64>,
    /// Add a SoRA gate (f32) between A and B.
    pub sora: bool,
}

impl LoraConfig {
    /// PEFT defaults with rank `r` (alpha 8) on `targets`.
    pub fn new(r: i64, targets: LoraTargets) -> Self {
        Self {
            r,
            lora_alpha: 8.0,
            targets,
            rank_pattern: BTreeMap::new(),
            alpha_pattern: BTreeMap::new(),
            sora: false,
        }
    }

    fn pattern<'a, V>(map: &'a BTreeMap<String, V>, key: &str) -> Option<&'a V> {
        map.iter()
            .find(|(k, _)| {
                key == k.as_str()
                    || Regex::new(&format!(r"^(.*\.)?(?:{k})$")).is_ok_and(|r| r.is_match(key))
            })
            .map(|(_, v)| v)
    }

    /// (rank, scale) for a module path.
    pub fn rank_and_scale(&self, key: &str) -> (i64, f64) {
        let r = *Self::pattern(&self.rank_pattern, key).unwrap_or(&self.r);
        let a = *Self::pattern(&self.alpha_pattern, key).unwrap_or(&self.lora_alpha);
        (r, a / r.max(1) as f64)
    }

    /// Reads PEFT's `adapter_config.json` (LoRA only, no DoRA/rsLoRA).
    pub fn from_adapter_config(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| PolicyError::io(path, e))?;
        let bad = |m: String| PolicyError::Json { path: path.display().to_string(), message: m };
        let v: Value = serde_json::from_str(&text).map_err(|e| bad(e.to_string()))?;
        if v.get("peft_type").and_then(Value::as_str).is_some_and(|t| t != "LORA") {
            return Err(bad("peft_type is not LORA".into()));
        }
        for flag in ["use_dora", "use_rslora"] {
            if v.get(flag).and_then(Value::as_bool) == Some(true) {
                return Err(bad(format!("{flag} is not supported")));
            }
        }
        let r = v.get("r").and_then(Value::as_i64).ok_or_else(|| bad("no `r`".into()))?;
        let lora_alpha = v.get("lora_alpha").and_then(Value::as_f64).unwrap_or(8.0);
        let targets = match v.get("target_modules") {
            Some(Value::String(s)) => LoraTargets::Regex(s.clone()),
            Some(Value::Array(a)) => LoraTargets::Names(
                a.iter().filter_map(|x| x.as_str().map(str::to_string)).collect(),
            ),
            _ => return Err(bad("no `target_modules`".into())),
        };
        let map_i = |k: &str| -> BTreeMap<String, i64> {
            v.get(k)
                .and_then(Value::as_object)
                .map(|m| m.iter().filter_map(|(a, b)| b.as_i64().map(|b| (a.clone(), b))).collect())
                .unwrap_or_default()
        };
        let alpha_pattern = v
            .get("alpha_pattern")
            .and_then(Value::as_object)
            .map(|m| m.iter().filter_map(|(a, b)| b.as_f64().map(|b| (a.clone(), b))).collect())
            .unwrap_or_default();
        Ok(Self {
            r,
            lora_alpha,
            targets,
            rank_pattern: map_i("rank_pattern"),
            alpha_pattern,
            sora: false,
        })
    }
}

/// Attaches fresh adapters to the `linears` that `matches` selects (ranks and scales from
/// `cfg`), registering their variables in `store`; returns the adapted module paths.
pub(crate) fn attach(
    store: &mut crate::nn::ParamStore,
    linears: Vec<&mut Linear>,
    cfg: &LoraConfig,
    matches: impl Fn(&str) -> bool,
) -> Result<Vec<String>> {
    // A is drawn from libtorch's global generator.
    let _g = crate::nn::global_generator_lock();
    let mut done = Vec::new();
    for lin in linears {
        if !matches(lin.path()) {
            continue;
        }
        let (r, s) = cfg.rank_and_scale(lin.path());
        lin.add_lora(store, r, s, cfg.sora)?;
        done.push(lin.path().to_string());
    }
    if done.is_empty() {
        return Err(PolicyError::Config("the LoRA targets match no linear layer".into()));
    }
    Ok(done)
}

/// A model whose linear layers take adapters: SmolVLA and X-VLA. Everything but attaching
/// (which layers, which variables then train) is the same for both, so it lives here once.
pub trait LoraModel {
    /// The variables and every linear layer of the model.
    fn lora_parts(&mut self) -> (&mut crate::nn::ParamStore, Vec<&mut Linear>);

    /// The variables.
    fn lora_store(&self) -> &crate::nn::ParamStore;

    /// Attaches fresh adapters to every target layer and sets what trains with them; returns
    /// the adapted module paths.
    fn add_lora(&mut self, cfg: &LoraConfig) -> Result<Vec<String>>;

    /// Loads a PEFT adapter folder (`adapter_config.json`, `adapter_model.safetensors`):
    /// adapters are attached where the config says and filled; any key the adapters do not
    /// have, or adapter left unfilled, is an error.
    fn load_peft_adapter(&mut self, dir: &Path) -> Result<Vec<String>> {
        let cfg = LoraConfig::from_adapter_config(&dir.join("adapter_config.json"))?;
        let modules = self.add_lora(&cfg)?;
        let path = dir.join("adapter_model.safetensors");
        let mut tensors = Vec::new();
        let mut problems = Vec::new();
        for (k, t) in read_safetensors(&path)? {
            match k.strip_prefix(PEFT_PREFIX) {
                Some(rest) => tensors.push((rest.replace(".default.", "."), t)),
                None => problems.push(format!("key `{k}` lacks the `{PEFT_PREFIX}` prefix")),
            }
        }
        let have: std::collections::BTreeSet<&str> =
            tensors.iter().map(|(k, _)| k.as_str()).collect();
        for m in &modules {
            for leaf in ["lora_A.weight", "lora_B.weight"] {
                let k = format!("{m}.{leaf}");
                if !have.contains(k.as_str()) {
                    problems.push(format!("missing key `{PEFT_PREFIX}{k}`"));
                }
            }
        }
        let src = path.display().to_string();
        if !problems.is_empty() {
            return Err(PolicyError::Checkpoint { source_name: src, problems });
        }
        self.lora_parts().0.load_tensors(&tensors, &src, false)?;
        Ok(modules)
    }

    /// Folds every adapter into its base weight.
    fn merge_lora(&mut self) -> Result<()> {
        adapted(self.lora_parts().1).into_iter().try_for_each(Linear::merge)
    }

    /// Takes every merged adapter back out.
    fn unmerge_lora(&mut self) -> Result<()> {
        adapted(self.lora_parts().1).into_iter().try_for_each(Linear::unmerge)
    }

    /// Writes the adapters as a PEFT folder LeRobot loads. SoRA gates are folded into B and
    /// zero-gate ranks pruned; per-module ranks and alphas go to rank_pattern/alpha_pattern so
    /// that every module keeps its scale s. Base variables that trained beside the adapters
    /// (X-VLA's soft prompts and action heads) are saved as PEFT's `modules_to_save`, so base +
    /// adapter is the trained model.
    fn save_peft_adapter(&mut self, dir: &Path, base_model_name_or_path: &str) -> Result<()> {
        let extra = self
            .lora_store()
            .to_paramset(|n, p| p.trainable && !crate::smolvla::policy::is_adapter_key(n))?;
        save_peft(adapted(self.lora_parts().1), &extra, dir, base_model_name_or_path)
    }

    /// The adapter variables (A, B, gates) as a parameter set, covla names.
    fn adapter_params(&self) -> Result<ParamSet> {
        self.lora_store().to_paramset(|n, _| crate::smolvla::policy::is_adapter_key(n))
    }
}

fn adapted(linears: Vec<&mut Linear>) -> Vec<&mut Linear> {
    linears.into_iter().filter(|l| l.lora.is_some()).collect()
}

impl LoraModel for crate::xvla::XVlaPolicy {
    fn lora_parts(&mut self) -> (&mut crate::nn::ParamStore, Vec<&mut Linear>) {
        self.linears_mut()
    }

    fn lora_store(&self) -> &crate::nn::ParamStore {
        &self.store
    }

    /// `AllLinear`: every nn.Linear of the VLM and the transformer (PEFT's "all-linear"); the
    /// adapters train with the soft prompts and the action encoder and decoder, as the Co-VLA
    /// paper fine-tunes X-VLA.
    fn add_lora(&mut self, cfg: &LoraConfig) -> Result<Vec<String>> {
        let m: Matcher = match cfg.targets {
            LoraTargets::AllLinear => Box::new(|_: &str| true),
            _ => cfg.targets.matcher()?,
        };
        let (store, linears) = self.linears_mut();
        let done = attach(store, linears, cfg, m)?;
        self.set_train_mode(crate::xvla::XVlaTrainMode::AdapterAndHeads);
        Ok(done)
    }
}

impl LoraModel for SmolVlaPolicy {
    fn lora_parts(&mut self) -> (&mut crate::nn::ParamStore, Vec<&mut Linear>) {
        (&mut self.store, self.model.linears_mut())
    }

    fn lora_store(&self) -> &crate::nn::ParamStore {
        &self.store
    }

    /// Only the adapters train.
    fn add_lora(&mut self, cfg: &LoraConfig) -> Result<Vec<String>> {
        let m = cfg.targets.matcher()?;
        let done = attach(&mut self.store, self.model.linears_mut(), cfg, m)?;
        self.set_train_mode(TrainMode::AdapterOnly);
        Ok(done)
    }
}

impl SmolVlaPolicy {
    /// Casts every variable but the SoRA gates to bf16 (or back to f32).
    pub fn cast_weights(&mut self, dtype: DType) -> Result<()> {
        let kind = crate::nn::kind_of_dtype(dtype);
        self.store.cast(kind, |n| n.ends_with(".lora_gate"))
    }

    /// Leaves frozen the adapters whose output only reaches the prefix's final hidden state,
    /// which the flow-matching loss never reads: the VLM's last text layer feeds the action
    /// expert through its keys and values alone, so adapters on its q/o projections and MLP
    /// get no gradient (PyTorch leaves them at their initial value, B = 0; the proximal step of
    /// Co-VLA and FedProx needs a gradient on every trainable tensor). They stay attached, so a
    /// saved adapter has PEFT's "all linear" layout.
    pub fn freeze_prefix_only_adapters(&mut self) {
        const TEXT: &str = "model.vlm_with_expert.vlm.model.text_model.layers.";
        let layer = |n: &str| -> Option<(usize, String)> {
            let rest = n.strip_prefix(TEXT)?;
            let (i, tail) = rest.split_once('.')?;
            Some((i.parse().ok()?, tail.to_owned()))
        };
        let last = self.store.iter().filter_map(|(n, _)| layer(n).map(|(i, _)| i)).max();
        self.store.set_trainable_where(|n, prm| {
            let dead = crate::smolvla::policy::is_adapter_key(n)
                && layer(n).is_some_and(|(i, tail)| {
                    Some(i) == last
                        && !(tail.starts_with("self_attn.k_proj.")
                            || tail.starts_with("self_attn.v_proj."))
                });
            prm.trainable && !dead
        });
    }
}

/// [`LoraModel::save_peft_adapter`] over the adapted layers, with `extra` trained base
/// variables as `modules_to_save`.
fn save_peft(
    layers: Vec<&mut Linear>,
    extra: &ParamSet,
    dir: &Path,
    base_model_name_or_path: &str,
) -> Result<()> {
    let mut set = ParamSet::new();
    let mut rank_pattern = serde_json::Map::new();
    let mut alpha_pattern = serde_json::Map::new();
    let mut targets = Vec::new();
    let mut entries = Vec::new();
    for lin in layers {
        let Some(l) = &lin.lora else { continue };
        let _g = tch::no_grad_guard();
        let (mut a, mut b) = (l.a.shallow_clone(), l.b.shallow_clone());
        if let Some(g) = &l.gate {
            let keep = g.f_ne(0.0)?.f_nonzero()?.f_squeeze_dim(1)?;
            let gk = g.f_index_select(0, &keep)?;
            a = a.f_index_select(0, &keep)?;
            b = b
                .f_to_kind(Kind::Float)?
                .f_index_select(1, &keep)?
                .f_mul(&gk.f_unsqueeze(0)?)?
                .f_to_kind(l.b.kind())?;
        }
        let r = a.size()[0];
        entries.push((lin.path().to_string(), a, b, r, l.scale));
    }
    entries.retain(|e| e.3 > 0);
    let (dr, ds) = match entries.first() {
        Some(e) => (e.3, e.4),
        None => return Err(PolicyError::Config("no adapter to save".into())),
    };
    let default_alpha = ds * dr as f64;
    for (path, a, b, r, s) in entries {
        if r != dr {
            rank_pattern.insert(path.clone(), json!(r));
        }
        let alpha = s * r as f64;
        if (alpha - default_alpha).abs() > 1e-12 * default_alpha.abs().max(1.0) {
            alpha_pattern.insert(path.clone(), json!(alpha));
        }
        set.push(
            format!("{PEFT_PREFIX}{path}.lora_A.weight"),
            paramset_tensor(&path, &a, Role::LoraA)?,
        )?;
        set.push(
            format!("{PEFT_PREFIX}{path}.lora_B.weight"),
            paramset_tensor(&path, &b, Role::LoraB)?,
        )?;
        targets.push(path);
    }
    // PEFT stores a wrapped module's weights under the module's own names (the
    // `modules_to_save.default.` part removed), and matches the listed names by suffix.
    let mut modules_to_save: Vec<String> = Vec::new();
    for (name, t) in extra.iter() {
        set.push(format!("{PEFT_PREFIX}{name}"), t.clone())?;
        let module = name.rsplit_once('.').map_or(name, |(m, _)| m).to_owned();
        if !modules_to_save.contains(&module) {
            modules_to_save.push(module);
        }
    }
    std::fs::create_dir_all(dir).map_err(|e| PolicyError::io(dir, e))?;
    let escaped: Vec<String> = targets.iter().map(|t| regex::escape(t)).collect();
    let cfg = json!({
        "alpha_pattern": alpha_pattern,
        "base_model_name_or_path": base_model_name_or_path,
        "bias": "none",
        "fan_in_fan_out": false,
        "inference_mode": true,
        "init_lora_weights": true,
        "lora_alpha": default_alpha,
        "lora_dropout": 0.0,
        "modules_to_save": modules_to_save,
        "peft_type": "LORA",
        "r": dr,
        "rank_pattern": rank_pattern,
        "target_modules": format!("({})", escaped.join("|")),
        "task_type": null,
        "use_dora": false,
        "use_rslora": false,
    });
    let p = dir.join("adapter_config.json");
    let text =
        serde_json::to_string_pretty(&cfg).map_err(|e| PolicyError::Config(e.to_string()))?;
    std::fs::write(&p, text).map_err(|e| PolicyError::io(&p, e))?;
    let mut meta = std::collections::BTreeMap::new();
    meta.insert("format".into(), "pt".into());
    crate::st_torch::save(&set, &meta, &dir.join("adapter_model.safetensors"))?;
    Ok(())
}

/// Soft-threshold-free pruning helper for tests and servers: the number of nonzero gate
/// entries of each gated module.
pub fn gate_ranks(set: &ParamSet) -> BTreeMap<String, usize> {
    set.iter()
        .filter_map(|(n, t)| {
            let key = n.strip_suffix(".lora_gate")?;
            let nz = match t.data() {
                Data::F32(v) => v.iter().filter(|x| **x != 0.0).count(),
                other => other.to_f64_vec().iter().filter(|x| **x != 0.0).count(),
            };
            Some((key.to_string(), nz))
        })
        .collect()
}
