//! X-VLA local training: LeRobot's optimiser groups, the paper's LoRA setup (adapters on every
//! linear layer, soft prompts and action heads trained), seeded reproducibility, and rounds of
//! every federated strategy over X-VLA clients of different embodiments.
#![allow(clippy::unwrap_used)]

use std::collections::BTreeMap;
use std::path::PathBuf;

use covla_fed::{LocalJob, LocalTrainer, StrategyConfig, sim::Federation};
use covla_params::Role;
use covla_policies::lora::{LoraConfig, LoraModel, LoraTargets};
use covla_policies::nn::Device;
use covla_policies::smolvla::Batch;
use covla_policies::train::{InMemoryBatches, TrainSettings, TrainablePolicy, XVlaTrainer};
use covla_policies::xvla::{XVlaPolicy, XVlaTrainMode};
use tch::{Kind, Tensor};

/// libtorch's generator (dropout masks) is one per process: tests that train hold this.
static RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn case() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/xvla/ee6d")
}

fn policy() -> XVlaPolicy {
    XVlaPolicy::load(&case().join("policy"), Device::Cpu).unwrap()
}

/// The golden batch with every sample of embodiment `domain`.
fn batch(domain: i64) -> Batch {
    let inp: BTreeMap<String, Tensor> =
        Tensor::read_safetensors(case().join("inputs.safetensors")).unwrap().into_iter().collect();
    let mut b: Batch = inp
        .into_iter()
        .filter(|(k, _)| {
            !["t_train", "noise_train", "x1_generate", "t_rand_train"].contains(&k.as_str())
        })
        .collect();
    let n = b["action"].size()[0];
    b.insert("domain_id".into(), Tensor::full([n], domain, (Kind::Int64, tch::Device::Cpu)));
    b
}

fn trainer(p: XVlaPolicy, domain: i64, seed: Option<u64>) -> XVlaTrainer<InMemoryBatches> {
    let mut s = TrainSettings::xvla(&p.config, 100);
    s.schedule = None;
    s.noise_seed = seed;
    XVlaTrainer::new(p, InMemoryBatches::new(vec![batch(domain)], 2), s)
}

#[test]
fn optimiser_groups_follow_lerobot() {
    let _g = RNG.lock().unwrap_or_else(|e| e.into_inner());
    let mut p = policy();
    p.config.optimizer_soft_prompt_lr_scale = 0.5;
    assert_eq!(p.optim_group("model.vlm.vision_tower.convs.0.conv.weight"), (0.1, 0.1));
    // The policy's own vlm_proj matches "vlm" too, as in LeRobot.
    assert_eq!(p.optim_group("model.transformer.vlm_proj.weight"), (0.1, 0.1));
    assert_eq!(p.optim_group("model.transformer.aux_visual_proj.weight"), (1.0, 1.0));
    assert_eq!(p.optim_group("model.transformer.soft_prompt_hub.weight"), (0.5, 1.0));
    p.config.optimizer_soft_prompt_warmup_lr_scale = Some(0.01);
    assert_eq!(p.optim_group("model.transformer.soft_prompt_hub.weight"), (0.01, 1.0));

    // AdamW's first step moves each element by lr·g/(|g| + eps) ≈ ±lr: the VLM's by a tenth.
    let p = policy();
    let before = p.store.to_paramset(|_, _| true).unwrap();
    let mut t = trainer(p, 0, Some(1));
    t.train(&LocalJob { steps: 1, loss_scale: 1.0, prox: None }).unwrap();
    let lr = t.settings.adamw.lr;
    let moved = |name: &str| -> f64 {
        let a =
            covla_policies::nn::tensor_from_param(before.get(name).unwrap(), Device::Cpu).unwrap();
        let b = &t.policy.store.get(name).unwrap().tensor;
        (b - a).abs().max().double_value(&[])
    };
    let vlm = moved("model.vlm.language_model.encoder.layers.0.fc1.weight");
    let head = moved("model.transformer.action_encoder.fc.weight");
    assert!((vlm / (0.1 * lr) - 1.0).abs() < 1e-3, "vlm moved {vlm}, lr {lr}");
    assert!((head / lr - 1.0).abs() < 1e-3, "head moved {head}, lr {lr}");
}

#[test]
fn paper_lora_setup_trains_adapters_prompts_and_heads() {
    let _g = RNG.lock().unwrap_or_else(|e| e.into_inner());
    let mut p = policy();
    let full = p.store.trainable().len();
    let adapted = p.add_lora(&LoraConfig::new(8, LoraTargets::AllLinear)).unwrap();
    // Every nn.Linear: DaViT (4 per sub-block, 2 sub-blocks, 2 stages), the projector, BART
    // (6 per layer), the transformer (4 per block, 2 blocks) and vlm_proj / aux_visual_proj.
    assert_eq!(adapted.len(), 16 + 1 + 6 + 8 + 2, "{adapted:?}");
    assert!(adapted.iter().any(|a| a.starts_with("model.vlm.vision_tower.")));
    assert!(adapted.iter().any(|a| a.starts_with("model.vlm.language_model.")));
    let names = p.store.trainable_names();
    assert!(
        names.iter().all(|n| n.contains(".lora_") || covla_policies::xvla::policy::is_head_key(n))
    );
    assert!(names.iter().any(|n| n.contains("soft_prompt_hub")));
    assert!(names.iter().any(|n| n.contains("action_decoder")));
    assert_eq!(names.iter().filter(|n| n.contains(".lora_")).count(), 2 * adapted.len());
    // Heads are exchanged as full tensors beside the factors.
    let t = trainer(p, 1, Some(3));
    let x = t.params().unwrap();
    assert!(x.iter().any(|(_, t)| t.role() == Role::LoraA));
    assert!(x.iter().any(|(_, t)| t.role() == Role::Full));
    let mut p = policy();
    p.set_train_mode(XVlaTrainMode::FullModel);
    assert_eq!(p.store.trainable().len(), full);
}

#[test]
fn seeded_training_is_reproducible_and_dropout_is_active() {
    let _g = RNG.lock().unwrap_or_else(|e| e.into_inner());
    let run = |seed: u64| {
        let mut t = trainer(policy(), 2, Some(seed));
        let r = t.train(&LocalJob { steps: 3, loss_scale: 1.0, prox: None }).unwrap();
        (r.mean_loss, t.params().unwrap())
    };
    let (l1, p1) = run(5);
    let (l2, p2) = run(5);
    assert_eq!(l1, l2);
    assert_eq!(p1.distance(&p2).unwrap(), 0.0);
    let (l3, _) = run(6);
    assert_ne!(l1, l3);
    // Train mode draws dropout masks: the same t and noise give another loss than eval mode.
    let p = policy();
    let b = batch(0);
    let t = Tensor::from_slice(&[0.3f32, 0.8]);
    let noise = Tensor::randn([2, 5, 20], (Kind::Float, tch::Device::Cpu));
    let eval = p.forward(&b, Some(&t), Some(&noise), false).unwrap().loss.double_value(&[]);
    let train = p.forward(&b, Some(&t), Some(&noise), true).unwrap().loss.double_value(&[]);
    assert_ne!(eval, train);
}

fn federate(strategy: &str, lora: Option<bool>) {
    let make = |domain: i64| {
        let mut p = policy();
        if let Some(sora) = lora {
            let mut c = LoraConfig::new(4, LoraTargets::AllLinear);
            c.sora = sora;
            covla_policies::nn::manual_seed(11);
            p.add_lora(&c).unwrap();
            // B starts at zero in PEFT; give it values so the products differ between clients.
            for (n, v) in p.store.iter() {
                if n.contains(".lora_B.") {
                    let _ = tch::no_grad(|| v.tensor.shallow_clone().fill_(0.01));
                }
            }
        }
        Box::new(trainer(p, domain, Some(7 + domain as u64))) as Box<dyn LocalTrainer>
    };
    let cfg: StrategyConfig = serde_json::from_str(strategy).unwrap();
    // FLoRA merges into the dense base, so its server also starts from the adapted layers' base.
    let server_init = {
        let t = make(0);
        let params = t.params().unwrap();
        let bases: std::collections::BTreeSet<String> = match cfg {
            StrategyConfig::Flora(_) => covla_fed::lora::modules(&params)
                .unwrap()
                .iter()
                .map(covla_fed::lora::LoraModule::base)
                .collect(),
            _ => Default::default(),
        };
        drop(t);
        let p = {
            let mut p = policy();
            if let Some(sora) = lora {
                let mut c = LoraConfig::new(4, LoraTargets::AllLinear);
                c.sora = sora;
                p.add_lora(&c).unwrap();
            }
            p
        };
        let mut set = params.clone();
        for (n, v) in p.store.to_paramset(|n, _| bases.contains(n)).unwrap().iter() {
            set.push(n, v.clone()).unwrap();
        }
        set
    };
    let trainers = vec![make(0), make(2)];
    let init = trainers[0].params().unwrap();
    let mut fed = Federation::new(&cfg, &server_init, trainers).unwrap();
    for round in 0..2 {
        let r = fed.full_round(2).unwrap_or_else(|e| panic!("{strategy} round {round}: {e}"));
        println!("{strategy}: round {round}: {r:?}");
    }
    let after = fed.trainers[0].params().unwrap();
    assert!(after.iter().all(|(_, t)| t.to_f64_vec().iter().all(|v| v.is_finite())));
    assert!(after.distance(&init).unwrap() > 0.0, "{strategy}: nothing moved");
}

#[test]
fn every_strategy_federates_xvla_clients_of_two_embodiments() {
    let _g = RNG.lock().unwrap_or_else(|e| e.into_inner());
    federate(r#"{"name": "fedavg"}"#, None);
    federate(r#"{"name": "fedprox", "mu": 0.01}"#, None);
    federate(r#"{"name": "co_vla"}"#, None);
    federate(r#"{"name": "co_vla", "mode": "lora"}"#, Some(false));
    federate(r#"{"name": "co_vla", "mode": "sora"}"#, Some(true));
    federate(r#"{"name": "flora", "lora_alpha": 8.0}"#, Some(false));
    federate(r#"{"name": "flexlora", "lora_alpha": 8.0}"#, Some(false));
}
