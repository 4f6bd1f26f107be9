//! Parameter counts of a SmolVLA policy: per module group and trainable per training mode,
//! counted the way LeRobot's `lerobot-train` logs `num_total_params` / `num_learnable_params`.

use serde::Serialize;

use crate::smolvla::policy::{SmolVlaPolicy, TrainMode, is_adapter_key};

/// Module groups, in report order, with the name prefixes that select them.
const GROUPS: &[(&str, &[&str])] = &[
    ("vision_tower", &["model.vlm_with_expert.vlm.model.vision_model."]),
    ("connector", &["model.vlm_with_expert.vlm.model.connector."]),
    ("text_model", &["model.vlm_with_expert.vlm.model.text_model."]),
    ("lm_head", &["model.vlm_with_expert.vlm.lm_head."]),
    ("expert", &["model.vlm_with_expert.lm_expert."]),
    (
        "projections",
        &[
            "model.state_proj.",
            "model.action_in_proj.",
            "model.action_out_proj.",
            "model.action_time_mlp_in.",
            "model.action_time_mlp_out.",
        ],
    ),
];

/// The group a variable belongs to (`adapters` for LoRA/SoRA tensors, `other` if none fits).
pub fn param_group(name: &str) -> &'static str {
    if is_adapter_key(name) {
        return "adapters";
    }
    GROUPS
        .iter()
        .find(|(_, prefixes)| prefixes.iter().any(|p| name.starts_with(p)))
        .map_or("other", |(g, _)| g)
}

/// Counts per group in `table`'s order, then `adapters` and `other`; empty groups left out.
fn count_groups(
    store: &crate::nn::ParamStore,
    table: &[(&str, &[&str])],
    group_of: impl Fn(&str) -> &'static str,
) -> Vec<GroupCount> {
    let order: Vec<&str> = table.iter().map(|(g, _)| *g).chain(["adapters", "other"]).collect();
    let mut groups = Vec::new();
    for g in order {
        let (mut params, mut tensors) = (0, 0);
        for (n, p) in store.iter() {
            if group_of(n) == g {
                params += p.tensor.numel();
                tensors += 1;
            }
        }
        if tensors > 0 {
            groups.push(GroupCount { group: g.to_string(), params, tensors });
        }
    }
    groups
}

/// Element counts of one group.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct GroupCount {
    /// Group name (`vision_tower`, `connector`, `text_model`, `lm_head`, `expert`,
    /// `projections`, `adapters`, `other`).
    pub group: String,
    /// Parameters in the group.
    pub params: usize,
    /// Variables (tensors) in the group.
    pub tensors: usize,
}

/// Trainable parameters in one training mode.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct ModeCount {
    /// Mode name.
    pub mode: String,
    /// What the mode trains.
    pub description: String,
    /// Trainable parameters.
    pub trainable: usize,
    /// All parameters of the model as LeRobot counts it in that mode (the base model, plus the
    /// adapters in the adapter modes).
    pub total: usize,
}

/// Parameter counts of a policy.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct ParamInfo {
    /// Parameters of the base model (adapters excluded).
    pub base_total: usize,
    /// Parameters of the adapters (0 without).
    pub adapter_total: usize,
    /// Per group; groups with no variable are left out (e.g. `lm_head` when tied).
    pub groups: Vec<GroupCount>,
    /// Per training mode; the adapter modes only when the policy has adapters.
    pub modes: Vec<ModeCount>,
}

/// Counts the parameters of `policy` per group and its trainable parameters in each mode:
/// `expert_only` (LeRobot's default), `full_model` (`train_expert_only=False`, the vision
/// encoder as the config says), `full_model_with_vision` (`train_expert_only=False`,
/// `freeze_vision_encoder=False`), and with adapters `lora` (the LoRA factors only) and `sora`
/// (the factors plus one gate of size r per adapted layer, whether or not the policy has gates
/// yet). The policy's trainable flags and config are restored before returning.
pub fn param_info(policy: &mut SmolVlaPolicy) -> ParamInfo {
    let groups = count_groups(&policy.store, GROUPS, param_group);
    let adapter_total: usize =
        groups.iter().filter(|g| g.group == "adapters").map(|g| g.params).sum();
    let base_total = policy.store.numel() - adapter_total;

    let saved: Vec<String> = policy.store.trainable_names();
    let saved_freeze = policy.config.freeze_vision_encoder;
    let trainable = |p: &SmolVlaPolicy| p.store.trainable_numel();
    let mut modes = Vec::new();
    let mut push = |mode: &str, description: &str, trainable: usize, total: usize| {
        modes.push(ModeCount {
            mode: mode.to_string(),
            description: description.to_string(),
            trainable,
            total,
        });
    };
    policy.set_train_mode(TrainMode::ExpertOnly);
    push(
        "expert_only",
        "LeRobot's default: the action expert and the five projections",
        trainable(policy),
        base_total,
    );
    policy.set_train_mode(TrainMode::FullModel);
    push(
        "full_model",
        "train_expert_only=False: the VLM too, except what LeRobot freezes (lm_head, the text \
         model's final norm and unused last layers; the vision tower if freeze_vision_encoder)",
        trainable(policy),
        base_total,
    );
    policy.config.freeze_vision_encoder = false;
    policy.set_train_mode(TrainMode::FullModel);
    push(
        "full_model_with_vision",
        "train_expert_only=False and freeze_vision_encoder=False",
        trainable(policy),
        base_total,
    );
    policy.config.freeze_vision_encoder = saved_freeze;
    if adapter_total > 0 {
        let mut lora = 0;
        let mut gates = 0;
        for (n, p) in policy.store.iter() {
            if n.ends_with(".lora_gate") {
                gates += p.tensor.numel();
            } else if n.contains(".lora_A.") {
                lora += p.tensor.numel();
                // One gate entry per rank of each adapted layer.
                if !policy.store.iter().any(|(m, _)| {
                    m.ends_with(".lora_gate") && n.starts_with(m.trim_end_matches("lora_gate"))
                }) {
                    gates += p.tensor.size().first().copied().unwrap_or(0).max(0) as usize;
                }
            } else if is_adapter_key(n) {
                lora += p.tensor.numel();
            }
        }
        push("lora", "the LoRA factors only (PEFT, base model frozen)", lora, base_total + lora);
        push(
            "sora",
            "the LoRA factors and the SoRA gates (r per adapted layer)",
            lora + gates,
            base_total + lora + gates,
        );
    }
    policy.store.set_trainable_where(|n, _| saved.iter().any(|s| s == n));
    ParamInfo { base_total, adapter_total, groups, modes }
}

impl ParamInfo {
    /// The trainable count of `mode`, if reported.
    pub fn trainable(&self, mode: &str) -> Option<usize> {
        self.modes.iter().find(|m| m.mode == mode).map(|m| m.trainable)
    }

    /// The parameter count of `group`, if present.
    pub fn group(&self, group: &str) -> Option<usize> {
        self.groups.iter().find(|g| g.group == group).map(|g| g.params)
    }

    /// A human-readable table.
    pub fn to_text(&self) -> String {
        let mut s = format!("parameters: {} (base model)", self.base_total);
        if self.adapter_total > 0 {
            s.push_str(&format!(" + {} (adapters)", self.adapter_total));
        }
        s.push_str("\n\ngroup                    params  tensors\n");
        for g in &self.groups {
            s.push_str(&format!("{:<20} {:>10} {:>8}\n", g.group, g.params, g.tensors));
        }
        s.push_str("\nmode                     trainable       total  share\n");
        for m in &self.modes {
            let share = 100.0 * m.trainable as f64 / m.total.max(1) as f64;
            s.push_str(&format!(
                "{:<22} {:>11} {:>11} {:>5.1}%\n",
                m.mode, m.trainable, m.total, share
            ));
        }
        s
    }
}

/// X-VLA's module groups, in report order.
const XVLA_GROUPS: &[(&str, &[&str])] = &[
    ("vision_tower", &["model.vlm.vision_tower."]),
    ("projector", &["model.vlm.multi_modal_projector."]),
    ("language_encoder", &["model.vlm.language_model."]),
    ("transformer_blocks", &["model.transformer.blocks."]),
    ("vlm_projections", &["model.transformer.vlm_proj.", "model.transformer.aux_visual_proj."]),
    ("soft_prompts", &["model.transformer.soft_prompt_hub."]),
    ("action_heads", &["model.transformer.action_encoder.", "model.transformer.action_decoder."]),
    ("positions_and_norm", &["model.transformer.pos_emb", "model.transformer.norm."]),
];

/// The X-VLA group of a variable (`adapters` for LoRA/SoRA tensors, `other` if none fits).
pub fn xvla_param_group(name: &str) -> &'static str {
    if is_adapter_key(name) {
        return "adapters";
    }
    XVLA_GROUPS
        .iter()
        .find(|(_, prefixes)| prefixes.iter().any(|p| name.starts_with(p)))
        .map_or("other", |(g, _)| g)
}

/// Counts an X-VLA policy's parameters as LeRobot does (the temporal cosine table is a buffer,
/// the tied token table counts once) per group, and its trainable parameters per mode:
/// `config` (the config's freeze switches; LeRobot trains everything by default),
/// `frozen_vlm` (`freeze_vision_encoder` and `freeze_language_encoder`), and with adapters
/// `lora` (factors only), `lora_heads` (the Co-VLA paper's setup: factors, soft prompts,
/// action encoder and decoder) and `sora_heads` (the same plus one gate of size r per layer).
/// Trainable flags and config are restored before returning.
pub fn xvla_param_info(policy: &mut crate::xvla::XVlaPolicy) -> ParamInfo {
    use crate::xvla::XVlaTrainMode;
    use crate::xvla::florence::TEMPORAL_TABLE;
    // The cosine table is a buffer, not a parameter.
    let groups = count_groups(&policy.store, XVLA_GROUPS, |n| {
        if n == TEMPORAL_TABLE { "buffer" } else { xvla_param_group(n) }
    });
    let adapter_total: usize =
        groups.iter().filter(|g| g.group == "adapters").map(|g| g.params).sum();
    let base_total = policy.num_parameters() - adapter_total;
    let saved = policy.store.trainable_names();
    let saved_config = policy.config.clone();
    let trainable = |p: &crate::xvla::XVlaPolicy| p.store.trainable_numel();
    let mut modes = Vec::new();
    let mut push = |mode: &str, description: &str, trainable: usize, total: usize| {
        modes.push(ModeCount {
            mode: mode.to_string(),
            description: description.to_string(),
            trainable,
            total,
        });
    };
    policy.set_train_mode(XVlaTrainMode::Config);
    push(
        "config",
        "the config's freeze switches (LeRobot's default trains everything)",
        trainable(policy),
        base_total,
    );
    policy.config.freeze_vision_encoder = true;
    policy.config.freeze_language_encoder = true;
    policy.set_train_mode(XVlaTrainMode::Config);
    push(
        "frozen_vlm",
        "freeze_vision_encoder and freeze_language_encoder",
        trainable(policy),
        base_total,
    );
    policy.config = saved_config;
    if adapter_total > 0 {
        policy.set_train_mode(XVlaTrainMode::AdapterOnly);
        let lora = trainable(policy);
        policy.set_train_mode(XVlaTrainMode::AdapterAndHeads);
        let heads = trainable(policy);
        let gates: usize = policy
            .store
            .iter()
            .filter(|(n, _)| n.contains(".lora_A."))
            .map(|(_, p)| p.tensor.size().first().copied().unwrap_or(0).max(0) as usize)
            .sum();
        let existing_gates: usize = policy
            .store
            .iter()
            .filter(|(n, _)| n.ends_with(".lora_gate"))
            .map(|(_, p)| p.tensor.numel())
            .sum();
        let extra = gates - existing_gates.min(gates);
        push("lora", "the LoRA factors only", lora, base_total + adapter_total);
        push(
            "lora_heads",
            "the Co-VLA paper's X-VLA setup: LoRA factors, soft prompts, action encoder and decoder",
            heads,
            base_total + adapter_total,
        );
        push(
            "sora_heads",
            "lora_heads plus the SoRA gates (r per adapted layer)",
            heads + extra,
            base_total + adapter_total + extra,
        );
    }
    policy.store.set_trainable_where(|n, _| saved.iter().any(|s| s == n));
    ParamInfo { base_total, adapter_total, groups, modes }
}
