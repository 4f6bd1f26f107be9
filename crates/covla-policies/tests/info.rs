//! Parameter counts against LeRobot 0.6.1 on the tiny fixture. The totals are the README's;
//! the other modes were counted once with LeRobot (`SmolVLAPolicy` built from the fixture
//! config with `train_expert_only` / `freeze_vision_encoder` switched, and PEFT's
//! `PeftModel.from_pretrained(policy, "lora")` with only the `lora_` tensors trainable):
//! full_model 318922, full_model_with_vision 361194, LoRA 4672 of 411114.
#![allow(clippy::unwrap_used)]

mod common;

use common::*;
use covla_policies::info::param_info;
use covla_policies::lora::LoraModel;
use covla_policies::smolvla::TrainMode;

#[test]
fn counts_match_lerobot() {
    let mut p = policy();
    let before = p.store.trainable_names();
    let info = param_info(&mut p);
    assert_eq!(p.store.trainable_names(), before, "trainable flags restored");
    assert_eq!(info.base_total, 406442);
    assert_eq!(info.adapter_total, 0);
    assert_eq!(info.trainable("expert_only"), Some(191562));
    assert_eq!(info.trainable("full_model"), Some(318922));
    assert_eq!(info.trainable("full_model_with_vision"), Some(361194));
    assert_eq!(info.trainable("lora"), None);
    let sum: usize = info.groups.iter().map(|g| g.params).sum();
    assert_eq!(sum, info.base_total);
    assert_eq!(info.group("other"), None, "every variable has a group");
    // expert_only = expert + projections.
    assert_eq!(
        info.group("expert").unwrap() + info.group("projections").unwrap(),
        info.trainable("expert_only").unwrap()
    );
    assert_eq!(info.group("lm_head"), Some(64 * 128));
}

#[test]
fn adapter_counts_match_peft() {
    let mut p = policy();
    p.load_peft_adapter(&fixture().join("lora")).unwrap();
    p.set_train_mode(TrainMode::AdapterOnly);
    let info = param_info(&mut p);
    assert_eq!(info.base_total, 406442);
    assert_eq!(info.adapter_total, 4672);
    let lora = info.modes.iter().find(|m| m.mode == "lora").unwrap();
    assert_eq!((lora.trainable, lora.total), (4672, 411114));
    // SoRA adds one gate of size r = 4 to each of the 13 adapted layers.
    assert_eq!(info.trainable("sora"), Some(4672 + 13 * 4));
    assert_eq!(p.store.trainable().len(), 26, "adapter-only flags restored");
}
