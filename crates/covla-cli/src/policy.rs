use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::Context;
use covla_policies::lora::{LoraConfig, LoraModel, LoraTargets};
use covla_policies::nn::Device;
use covla_policies::smolvla::{SmolVlaConfig, SmolVlaPolicy, VlmConfig};
use covla_policies::vla::policy_type;

/// `covla policy ...`.
#[derive(clap::Subcommand)]
pub enum Policy {
    /// Parameter counts per module group and trainable counts per training mode (as LeRobot
    /// counts them).
    Info {
        /// Policy folder (`config.json`, `model.safetensors`).
        dir: PathBuf,
        /// A PEFT adapter folder; without one, the LoRA/SoRA counts are for LeRobot's default
        /// targets at `--lora-rank`.
        #[arg(long)]
        adapter: Option<PathBuf>,
        /// Rank of the default adapter counted when no `--adapter` is given (LeRobot's
        /// `--peft.r` default).
        #[arg(long, default_value_t = 16)]
        lora_rank: i64,
        /// The VLM's `config.json` (default: `DIR/vlm_config.json`, else `DIR/../vlm_config.json`).
        #[arg(long)]
        vlm_config: Option<PathBuf>,
        /// Print JSON instead of text.
        #[arg(long)]
        json: bool,
    },
    /// One batch through the policy with explicit noise and time: loss, velocity and sampled
    /// actions, as safetensors. SmolVLA or X-VLA, by the folder's `config.json` `type` (X-VLA:
    /// inputs `t_train`, `noise_train`, `x1_generate`; outputs `loss`, `loss_<term>`,
    /// `pred_action`, `generated_actions`, `vlm_features`, `aux_visual_inputs`,
    /// `image_features`).
    Forward {
        /// Policy folder.
        #[arg(long)]
        policy: PathBuf,
        /// A PEFT adapter folder to apply.
        #[arg(long)]
        adapter: Option<PathBuf>,
        /// The VLM's `config.json` (default as for `info`).
        #[arg(long)]
        vlm_config: Option<PathBuf>,
        /// Input batch: LeRobot's keys plus `noise_train`, `time_train`, `noise_sample`.
        #[arg(long)]
        inputs: PathBuf,
        /// Output `.safetensors` (`loss`, `loss_per_sample`, `losses_elementwise`, `v_t_train`,
        /// `sampled_actions_padded`, `predict_action_chunk`).
        #[arg(long)]
        out: PathBuf,
        /// Device: `cpu`, `cuda` or `cuda:N` (outputs are written from the CPU either way).
        #[arg(long, default_value = "cpu")]
        device: String,
    },
    /// Writes a random-weight policy folder of a published architecture, openable offline by
    /// covla and LeRobot: config.json, model.safetensors, processors without stats, and the
    /// VLM's config with a byte-level stand-in tokenizer under `vlm/`.
    Init {
        /// The architecture: `smolvla_base` (SmolVLM2-500M cut to 16 layers plus the action
        /// expert, 450,046,176 parameters), `xvla_tiny` (the X-VLA golden fixture's widths) or
        /// `xvla_default` (LeRobot's XVLAConfig() on transformers' default Florence-2 and BART
        /// configs). X-VLA folders hold config.json and model.safetensors (X-VLA's tokenizer
        /// is facebook/bart-large, read from the Hugging Face cache).
        #[arg(long, default_value = "smolvla_base")]
        like: String,
        /// Output folder (replaced atomically when it exists and `--force` is given).
        #[arg(long)]
        out: PathBuf,
        /// Cut the VLM text model, the expert and the vision tower to N layers each, every
        /// width kept (small full-width models for tests).
        #[arg(long)]
        layers: Option<i64>,
        /// Features: `smolvla_base` (three 256x256 cameras observation.images.camera{1,2,3},
        /// state 6, action 6) or `libero` (observation.images.image and .image2 at 256x256,
        /// state 8, action 7); `--camera`, `--state-dim` and `--action-dim` override them.
        #[arg(long, default_value = "smolvla_base")]
        features: String,
        /// Camera `KEY[:HxW]` (repeat for several; default size 256x256).
        #[arg(long = "camera")]
        cameras: Vec<String>,
        /// `observation.state` width.
        #[arg(long)]
        state_dim: Option<usize>,
        /// `action` width.
        #[arg(long)]
        action_dim: Option<usize>,
        /// Seed of the random weights.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Replace an existing folder.
        #[arg(long)]
        force: bool,
    },
    /// Training-step time (forward + backward + clipping + AdamW, LeRobot's default
    /// expert-only mode) and peak RSS on the CPU, against LeRobot on the same weights and
    /// batch when a Python with lerobot 0.6.1 is given.
    Bench {
        /// Configs: `tiny` (the test fixture's), `mid` (VLM hidden 256, 4 layers, expert
        /// 192, two 128x128 cameras, chunk 50), `base` (smolvla_base, LIBERO-shaped: two
        /// 256x256 cameras, state 8, action 7) and `base-lN` (the same cut to N layers);
        /// X-VLA: `xvla-tiny` (the golden fixture's widths, two 32x32 views, ee6d, chunk 10)
        /// and `xvla-mid` (two 128x128 views, DaViT 32/64/128, BART 128x2, transformer
        /// 256x4, chunk 30), trained as LeRobot does by default (everything, dropout on).
        #[arg(long, value_delimiter = ',', default_values_t = vec!["tiny".to_string(), "mid".to_string()])]
        config: Vec<String>,
        /// Batch size.
        #[arg(long, default_value_t = 8)]
        batch: i64,
        /// Timed steps (the median is reported).
        #[arg(long, default_value_t = 20)]
        steps: usize,
        /// Untimed warm-up steps.
        #[arg(long, default_value_t = 3)]
        warmup: usize,
        /// Intra-op threads on both sides (`torch.set_num_threads`).
        #[arg(long, default_value_t = 2)]
        threads: i32,
        /// A Python interpreter with lerobot 0.6.1 (runs scripts/bench/lerobot_train_step.py).
        #[arg(long)]
        lerobot_python: Option<PathBuf>,
        /// Where the configs and batches are written and kept (default: a temporary folder,
        /// removed at the end).
        #[arg(long)]
        work_dir: Option<PathBuf>,
        /// The device of both sides (`cpu`, `cuda`, `cuda:N`).
        #[arg(long, default_value = "cpu")]
        device: String,
    },
    /// Co-VLA's round overhead over FedAvg on the same model and batch: one client's rounds
    /// (load x_i, K local steps, the strategy's passes, read x_i back, the server's
    /// aggregation) for each strategy in turn, interleaved, with local training timed apart.
    BenchRounds {
        /// A `policy bench` config (`tiny`, `mid`, ...).
        #[arg(long, default_value = "tiny")]
        config: String,
        /// Batch size.
        #[arg(long, default_value_t = 8)]
        batch: i64,
        /// Local steps per round (the paper's K).
        #[arg(long, default_value_t = 10)]
        steps: usize,
        /// Timed rounds per strategy (after one untimed round each).
        #[arg(long, default_value_t = 10)]
        pairs: usize,
        /// Intra-op threads.
        #[arg(long, default_value_t = 1)]
        threads: i32,
        /// Compare Co-VLA in SoRA mode against LoRA mode (rank-8 adapters on every linear
        /// layer the loss reaches, the gates soft-thresholded on the server) instead of Co-VLA
        /// against FedAvg.
        #[arg(long)]
        sora: bool,
        /// Where the config is written and kept (default: a temporary folder, removed at the
        /// end).
        #[arg(long)]
        work_dir: Option<PathBuf>,
    },
}

/// The VLM config: `--vlm-config`, else a `vlm_config.json` beside the folder (the golden
/// fixtures' layout), else what [`covla_policies::pretrained::resolve_policy`] finds (the
/// folder's own `vlm/`, or `vlm_model_name` in the hub cache).
fn vlm_config_of(dir: &Path, given: Option<&PathBuf>) -> anyhow::Result<VlmConfig> {
    if let Some(p) = given {
        return Ok(VlmConfig::from_file(p)?);
    }
    let beside = [dir.join("vlm_config.json"), dir.join("../vlm_config.json")];
    if let Some(p) = beside.iter().find(|p| p.is_file()) {
        return Ok(VlmConfig::from_file(p)?);
    }
    let files = covla_policies::pretrained::resolve_policy(&dir.display().to_string(), None)
        .with_context(|| {
            format!("finding the VLM config of {} (or pass --vlm-config)", dir.display())
        })?;
    Ok(files.vlm_config)
}

fn parse_device(d: &str) -> anyhow::Result<Device> {
    Device::parse(d).with_context(|| format!("--device `{d}` is not cpu, cuda or cuda:N"))
}

fn load(
    dir: &Path,
    adapter: Option<&PathBuf>,
    vlm: Option<&PathBuf>,
    device: Device,
) -> anyhow::Result<SmolVlaPolicy> {
    let vlm_config = vlm_config_of(dir, vlm)?;
    let mut p = SmolVlaPolicy::load(dir, vlm_config, device)
        .with_context(|| format!("loading the policy in {}", dir.display()))?;
    if let Some(a) = adapter {
        p.load_peft_adapter(a).with_context(|| format!("loading the adapter {}", a.display()))?;
    }
    Ok(p)
}

fn load_xvla(
    dir: &Path,
    adapter: Option<&PathBuf>,
    device: Device,
) -> anyhow::Result<covla_policies::xvla::XVlaPolicy> {
    if adapter.is_some() {
        anyhow::bail!("PEFT adapter folders are read for SmolVLA only; X-VLA adapters are not yet");
    }
    covla_policies::xvla::XVlaPolicy::load(dir, device)
        .with_context(|| format!("loading the X-VLA policy in {}", dir.display()))
}

fn read_inputs(path: &Path, device: Device) -> anyhow::Result<BTreeMap<String, tch::Tensor>> {
    tch::Tensor::read_safetensors(path)
        .with_context(|| format!("reading {}", path.display()))?
        .into_iter()
        .map(|(k, t)| Ok((k, t.f_to_device(device.tch())?)))
        .collect()
}

fn write_outputs(outs: Vec<(String, tch::Tensor)>, out: &Path) -> anyhow::Result<()> {
    let outs: Vec<(String, tch::Tensor)> = outs
        .into_iter()
        .map(|(k, t)| Ok((k, t.f_to_device(tch::Device::Cpu)?)))
        .collect::<anyhow::Result<_>>()?;
    covla_fs::write_via(out, |tmp| {
        tch::Tensor::write_safetensors(&outs, tmp).map_err(std::io::Error::other)
    })
    .with_context(|| format!("writing {}", out.display()))?;
    println!("wrote {} tensors to {}", outs.len(), out.display());
    Ok(())
}

fn print_init(out: &Path, (params, trainable): (usize, usize), t0: std::time::Instant) {
    println!(
        "wrote {} ({params} parameters, {trainable} trainable by default, {:.1} s)",
        out.display(),
        t0.elapsed().as_secs_f64()
    );
}

fn print_info(info: &covla_policies::info::ParamInfo, json: bool) -> anyhow::Result<()> {
    if json {
        println!("{}", serde_json::to_string_pretty(info)?);
    } else {
        print!("{}", info.to_text());
    }
    Ok(())
}

pub fn run(p: &Policy) -> anyhow::Result<()> {
    match p {
        Policy::Info { dir, adapter, lora_rank, json, .. } if policy_type(dir)? == "xvla" => {
            let mut policy = load_xvla(dir, adapter.as_ref(), Device::Cpu)?;
            policy.add_lora(&LoraConfig::new(*lora_rank, LoraTargets::AllLinear))?;
            let info = covla_policies::info::xvla_param_info(&mut policy);
            print_info(&info, *json)?;
        }
        Policy::Forward { policy, adapter, inputs, out, device, .. }
            if policy_type(policy)? == "xvla" =>
        {
            let device = parse_device(device)?;
            let p = load_xvla(policy, adapter.as_ref(), device)?;
            let inp = read_inputs(inputs, device)?;
            write_outputs(covla_policies::forward::xvla_forward_outputs(&p, &inp)?, out)?;
        }
        Policy::Info { dir, adapter, lora_rank, vlm_config, json } => {
            let mut policy = load(dir, adapter.as_ref(), vlm_config.as_ref(), Device::Cpu)?;
            if adapter.is_none() {
                policy.add_lora(&LoraConfig::new(*lora_rank, LoraTargets::LeRobotDefault))?;
            }
            let info = covla_policies::info::param_info(&mut policy);
            print_info(&info, *json)?;
        }
        Policy::Forward { policy, adapter, vlm_config, inputs, out, device } => {
            let device = parse_device(device)?;
            let p = load(policy, adapter.as_ref(), vlm_config.as_ref(), device)?;
            let inp = read_inputs(inputs, device)?;
            write_outputs(covla_policies::forward::forward_outputs(&p, &inp)?, out)?;
        }
        Policy::Init {
            like,
            out,
            layers,
            features,
            cameras,
            state_dim,
            action_dim,
            seed,
            force,
        } => {
            use covla_policies::smolvla::presets::{PresetFeatures, parse_cameras, smolvla_base};
            if out.exists() && !force {
                anyhow::bail!("{} exists; pass --force to replace it", out.display());
            }
            if like == "xvla_tiny" || like == "xvla_default" {
                use covla_policies::xvla::presets::{XVlaFeatures, init_random_folder};
                if layers.is_some() {
                    anyhow::bail!("--layers applies to smolvla_base only");
                }
                let side = if like == "xvla_tiny" { 32 } else { 224 };
                let mut f = match features.as_str() {
                    "libero" | "smolvla_base" => XVlaFeatures::libero(side),
                    o => anyhow::bail!("--features `{o}`: known: libero"),
                };
                if !cameras.is_empty() {
                    f.cameras = parse_cameras(cameras)?;
                }
                f.state_dim = state_dim.unwrap_or(f.state_dim);
                f.action_dim = action_dim.map(Some).unwrap_or(f.action_dim);
                let config = if like == "xvla_tiny" {
                    covla_policies::xvla::presets::xvla_tiny(&f)?
                } else {
                    covla_policies::xvla::presets::xvla_default(&f)?
                };
                let t0 = std::time::Instant::now();
                let info = init_random_folder(out, config, *seed)?;
                print_init(out, info, t0);
                return Ok(());
            }
            if like != "smolvla_base" {
                anyhow::bail!(
                    "--like `{like}`: known architectures: smolvla_base, xvla_tiny, xvla_default"
                );
            }
            let mut f = match features.as_str() {
                "smolvla_base" => PresetFeatures::smolvla_base(),
                "libero" => PresetFeatures::libero(),
                o => anyhow::bail!("--features `{o}`: known: smolvla_base, libero"),
            };
            if !cameras.is_empty() {
                f.cameras = parse_cameras(cameras)?;
            }
            f.state_dim = state_dim.unwrap_or(f.state_dim);
            f.action_dim = action_dim.unwrap_or(f.action_dim);
            let (config, vlm) = smolvla_base(&f, *layers)?;
            let t0 = std::time::Instant::now();
            let info = covla_policies::pretrained::init_random_folder(out, config, vlm, *seed)?;
            print_init(out, info, t0);
        }
        Policy::BenchRounds { config, batch, steps, pairs, threads, sora, work_dir } => {
            let work = crate::bench::WorkDir::new(work_dir.as_deref(), "covla-bench-rounds");
            tch::set_num_threads(*threads);
            bench_rounds(config, &work.path().join(config), *batch, *steps, *pairs, *sora)?;
        }
        Policy::Bench {
            config,
            batch,
            steps,
            warmup,
            threads,
            lerobot_python,
            work_dir,
            device,
        } => {
            let device = parse_device(device)?;
            let work = crate::bench::WorkDir::new(work_dir.as_deref(), "covla-policy-bench");
            tch::set_num_threads(*threads);
            let mut rows = Vec::new();
            for name in config {
                let dir = work.path().join(name);
                write_bench_config(name, &dir)?;
                let lerobot = lerobot_python.as_deref().map(|py| (py, *threads));
                let load_before = crate::bench::load_average();
                let r = bench_covla(&dir, *batch, *steps, *warmup, device, lerobot)?;
                let load_after = crate::bench::load_average();
                rows.push(bench_row(name, *batch, &r, &load_before, &load_after)?);
            }
            println!(
                "config  batch  params  trainable  covla step (ms)  LeRobot step (ms)  \
                 speedup LeRobot/covla  covla RSS (MiB)  LeRobot RSS (MiB)  load 1-min"
            );
            for row in rows {
                println!("{row}");
            }
            println!(
                "(steps interleaved covla, LeRobot, covla, ...; step times: median [min, max]; \
                 speedup: median [min, max] of LeRobot/covla over the pairs, above 1 is better \
                 for covla)"
            );
        }
    }
    Ok(())
}

// Embedded at build time, so an installed binary needs no source tree: the tiny golden
// fixture's configs (the bench configs start from them) and LeRobot's side of the benchmark.
const FIXTURE_CONFIG: &str =
    include_str!("../../covla-policies/tests/data/smolvla_tiny/policy/config.json");
const FIXTURE_VLM_CONFIG: &str =
    include_str!("../../covla-policies/tests/data/smolvla_tiny/vlm_config.json");
const LEROBOT_TRAIN_STEP_PY: &str = include_str!("../../../scripts/bench/lerobot_train_step.py");
const LEROBOT_COMMON_PY: &str = include_str!("../../../scripts/bench/lerobot_common.py");
const LEROBOT_XVLA_TRAIN_STEP_PY: &str =
    include_str!("../../../scripts/bench/lerobot_xvla_train_step.py");

fn parse_json(text: &str, what: &str) -> anyhow::Result<serde_json::Value> {
    serde_json::from_str(text).with_context(|| format!("parsing {what}"))
}

/// Writes `dir/config.json` and `dir/vlm_config.json` of a named bench config, starting from
/// the tiny fixture's.
fn write_bench_config(name: &str, dir: &Path) -> anyhow::Result<()> {
    use serde_json::json;
    if let Some(size) = name.strip_prefix("xvla-") {
        use covla_policies::xvla::presets::{XVlaFeatures, xvla_tiny};
        let mut f = XVlaFeatures::libero(32);
        f.action_dim = None;
        let mut c = serde_json::to_value(xvla_tiny(&f)?)?;
        match size {
            "tiny" => {}
            "mid" => {
                // Two 128x128 views, DaViT 32/64/128, a 2-layer 128-wide BART, a 4-block
                // 256-wide transformer, chunk 30.
                for cam in ["observation.images.image", "observation.images.image2"] {
                    c["input_features"][cam]["shape"] = json!([3, 128, 128]);
                }
                let v = &mut c["florence_config"]["vision_config"];
                *v = json!({
                    "depths": [1, 1, 1], "patch_size": [7, 3, 3], "patch_stride": [4, 2, 2],
                    "patch_padding": [3, 1, 1], "patch_prenorm": [false, true, true],
                    "embed_dim": [32, 64, 128], "num_heads": [1, 2, 4], "num_groups": [1, 2, 4],
                    "window_size": 4, "projection_dim": 128
                });
                let t = &mut c["florence_config"]["text_config"];
                t["d_model"] = json!(128);
                t["encoder_layers"] = json!(2);
                t["encoder_attention_heads"] = json!(4);
                t["encoder_ffn_dim"] = json!(512);
                t["max_position_embeddings"] = json!(256);
                c["hidden_size"] = json!(256);
                c["depth"] = json!(4);
                c["num_heads"] = json!(4);
                c["len_soft_prompts"] = json!(8);
                c["dim_time"] = json!(32);
                c["chunk_size"] = json!(30);
                c["n_action_steps"] = json!(30);
            }
            other => anyhow::bail!("unknown bench config `xvla-{other}` (xvla-tiny, xvla-mid)"),
        }
        c["type"] = json!("xvla");
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        std::fs::write(dir.join("config.json"), serde_json::to_string_pretty(&c)?)?;
        return Ok(());
    }
    if let Some(rest) = name.strip_prefix("base") {
        use covla_policies::smolvla::presets::{PresetFeatures, smolvla_base};
        let layers = match rest.strip_prefix("-l") {
            Some(n) => Some(n.parse::<i64>().with_context(|| format!("bench config `{name}`"))?),
            None if rest.is_empty() => None,
            None => anyhow::bail!("unknown bench config `{name}` (base, base-lN)"),
        };
        let (c, v) = smolvla_base(&PresetFeatures::libero(), layers)?;
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        std::fs::write(dir.join("config.json"), c.to_json()?)?;
        std::fs::write(dir.join("vlm_config.json"), v.to_hf_json()?)?;
        return Ok(());
    }
    let mut cfg = parse_json(FIXTURE_CONFIG, "the embedded fixture config")?;
    let mut vlm = parse_json(FIXTURE_VLM_CONFIG, "the embedded fixture VLM config")?;
    match name {
        "tiny" => {}
        "mid" => {
            let img = json!({"type": "VISUAL", "shape": [3, 128, 128]});
            cfg["input_features"]["observation.images.top"] = img.clone();
            cfg["input_features"]["observation.images.wrist"] = img;
            cfg["resize_imgs_with_padding"] = json!([128, 128]);
            cfg["chunk_size"] = json!(50);
            cfg["n_action_steps"] = json!(50);
            cfg["tokenizer_max_length"] = json!(16);
            cfg["num_vlm_layers"] = json!(4);
            let t = &mut vlm["text_config"];
            t["hidden_size"] = json!(256);
            t["intermediate_size"] = json!(1024);
            t["num_attention_heads"] = json!(4);
            t["num_key_value_heads"] = json!(2);
            t["head_dim"] = json!(64);
            t["num_hidden_layers"] = json!(4);
            let v = &mut vlm["vision_config"];
            v["hidden_size"] = json!(128);
            v["intermediate_size"] = json!(512);
            v["num_attention_heads"] = json!(2);
            v["num_hidden_layers"] = json!(2);
            v["image_size"] = json!(128);
        }
        other => anyhow::bail!(
            "unknown bench config `{other}` (tiny, mid, base, base-lN, xvla-tiny, xvla-mid)"
        ),
    }
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    std::fs::write(dir.join("config.json"), serde_json::to_string_pretty(&cfg)?)?;
    std::fs::write(dir.join("vlm_config.json"), serde_json::to_string_pretty(&vlm)?)?;
    Ok(())
}

/// Starts [`peak_rss_mib`]'s count afresh (writing 5 to `clear_refs` resets `VmHWM`).
fn reset_peak_rss() {
    let _ = std::fs::write("/proc/self/clear_refs", "5");
}

/// VmHWM of this process in MiB.
fn peak_rss_mib() -> f64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    s.lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    if v.is_empty() { f64::NAN } else { v[v.len() / 2] }
}

/// A random batch of `b` samples for the config in `dir`, written to `dir/batch.safetensors`
/// (masks as uint8, tokens as int64) so that LeRobot trains on the same one.
fn bench_batch(
    p: &SmolVlaPolicy,
    b: i64,
    dir: &Path,
) -> anyhow::Result<Vec<(String, tch::Tensor)>> {
    use tch::{Kind, Tensor};
    tch::manual_seed(0);
    let c = &p.config;
    let mut out = Vec::new();
    for (k, f) in c.input_features.0.iter() {
        let mut shape = vec![b];
        shape.extend(f.shape.iter().map(|&d| d as i64));
        let t = if k.starts_with("observation.images.") {
            Tensor::f_rand(shape.as_slice(), (Kind::Float, tch::Device::Cpu))?
        } else {
            Tensor::f_randn(shape.as_slice(), (Kind::Float, tch::Device::Cpu))?
        };
        out.push((k.clone(), t));
    }
    let len = c.tokenizer_max_length as i64;
    let vocab = p.vlm_config.text_config.vocab_size;
    out.push((
        "observation.language.tokens".into(),
        Tensor::f_randint_low(3, vocab.min(100), [b, len], (Kind::Int64, tch::Device::Cpu))?,
    ));
    let mask = Tensor::f_ones([b, len], (Kind::Uint8, tch::Device::Cpu))?;
    let _ = mask.f_narrow(1, len - 2, 2)?.f_narrow(0, 0, 1)?.f_fill_(0)?;
    out.push(("observation.language.attention_mask".into(), mask));
    let ad = c.action_dim()? as i64;
    out.push((
        "action".into(),
        Tensor::f_randn([b, c.chunk_size, ad], (Kind::Float, tch::Device::Cpu))?,
    ));
    out.push((
        "action_is_pad".into(),
        Tensor::f_zeros([b, c.chunk_size], (Kind::Uint8, tch::Device::Cpu))?,
    ));
    Tensor::write_safetensors(&out, dir.join("batch.safetensors"))?;
    Ok(out)
}

fn bench_covla(
    dir: &Path,
    b: i64,
    steps: usize,
    warmup: usize,
    device: Device,
    lerobot: Option<(&Path, i32)>,
) -> anyhow::Result<BenchResult> {
    use covla_policies::smolvla::TrainMode;
    use covla_policies::train::AdamWConfig;
    reset_peak_rss();
    if policy_type(dir)? == "xvla" {
        return bench_covla_xvla(dir, b, steps, warmup, device, lerobot);
    }
    let vlm = VlmConfig::from_file(&dir.join("vlm_config.json"))?;
    let cfg = SmolVlaConfig::from_file(&dir.join("config.json"))?;
    let mut p = SmolVlaPolicy::new(cfg, vlm, device)?;
    p.set_train_mode(TrainMode::ExpertOnly);
    if lerobot.is_some() {
        // LeRobot's side loads these: both sides compute on the same values, so that no
        // difference between two random inits (activation scales, denormals) is timed.
        p.save_weights(dir)?;
        // Writing them held a copy of every weight; that peak is not the step's.
        reset_peak_rss();
    }
    let batch: covla_policies::smolvla::Batch = bench_batch(&p, b, dir)?
        .into_iter()
        .map(|(k, t)| Ok((k, t.f_to_device(device.tch())?)))
        .collect::<anyhow::Result<_>>()?;
    let adamw = AdamWConfig::from_smolvla(&p.config);
    let params = p.store.numel();
    let side = lerobot
        .map(|(py, threads)| LeRobotSide::start(py, dir, threads, &device_arg(device)))
        .transpose()?;
    timed_steps(&mut p, &batch, adamw, steps, warmup, device, params, side)
}

/// Times of one step: total, forward, backward, clip + AdamW (seconds).
type StepTimes = [f64; 4];

/// What one config's benchmark measured, covla's side and (interleaved) LeRobot's.
struct BenchResult {
    params: usize,
    trainable: usize,
    covla: Vec<StepTimes>,
    covla_rss_mib: f64,
    lerobot: Option<(Vec<StepTimes>, f64)>,
}

/// `warmup + steps` training steps of `p` on `batch` as `lerobot-train`'s `update_policy` runs
/// them (forward in train mode, backward, clipping, AdamW with the policy's groups), each
/// followed by one LeRobot step when a LeRobot side runs, so that load changes on the machine
/// hit both sides alike.
#[allow(clippy::too_many_arguments)]
fn timed_steps<P: covla_policies::train::TrainablePolicy>(
    p: &mut P,
    batch: &covla_policies::smolvla::Batch,
    adamw: covla_policies::train::AdamWConfig,
    steps: usize,
    warmup: usize,
    device: Device,
    params: usize,
    mut lerobot: Option<LeRobotSide>,
) -> anyhow::Result<BenchResult> {
    use covla_policies::train::{AdamW, clip_grad_norm};
    let mut opt = AdamW::new(adamw);
    let (mut covla, mut theirs) = (Vec::new(), Vec::new());
    // CUDA runs asynchronously: a phase ends when the device has finished it.
    let now = || {
        if let Device::Cuda(i) = device {
            tch::Cuda::synchronize(i as i64);
        }
        std::time::Instant::now()
    };
    for i in 0..warmup + steps {
        let t0 = now();
        p.store_mut().zero_grad();
        let loss = p.training_loss(batch, None)?;
        let t1 = now();
        loss.f_backward()?;
        let t2 = now();
        let vars = p.store().trainable();
        clip_grad_norm(&vars, adamw.grad_clip_norm)?;
        opt.step_grouped(&vars, adamw.lr, |n| p.optim_group(n))?;
        let t3 = now();
        let l = lerobot.as_mut().map(LeRobotSide::step).transpose()?;
        if i >= warmup {
            let s = |a: std::time::Instant, b: std::time::Instant| (b - a).as_secs_f64();
            covla.push([s(t0, t3), s(t0, t1), s(t1, t2), s(t2, t3)]);
            theirs.extend(l);
        }
    }
    let trainable = p.store().trainable_numel();
    let covla_rss_mib = peak_rss_mib();
    let lerobot = match lerobot {
        Some(side) => {
            if side.params != params || side.trainable != trainable {
                anyhow::bail!(
                    "LeRobot built another model: {} params, {} trainable (covla: {params}, \
                     {trainable})",
                    side.params,
                    side.trainable
                );
            }
            Some((theirs, side.finish()?))
        }
        None => None,
    };
    Ok(BenchResult { params, trainable, covla, covla_rss_mib, lerobot })
}

/// Median, min and max of one column of rows of times.
fn spread<const N: usize>(v: &[[f64; N]], col: usize) -> (f64, f64, f64) {
    let xs: Vec<f64> = v.iter().map(|t| t[col]).collect();
    let min = xs.iter().copied().fold(f64::INFINITY, f64::min);
    let max = xs.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    (median(xs), min, max)
}

/// Prints one config's phases and returns its table row.
fn bench_row(
    name: &str,
    batch: i64,
    r: &BenchResult,
    load_before: &str,
    load_after: &str,
) -> anyhow::Result<String> {
    let ms =
        |(m, lo, hi): (f64, f64, f64)| format!("{:.2} [{:.2}, {:.2}]", m * 1e3, lo * 1e3, hi * 1e3);
    let phases = |who: &str, v: &[StepTimes]| {
        println!(
            "  {name} {who} median phases: forward {:.2} ms, backward {:.2} ms, clip + AdamW \
             {:.2} ms",
            spread(v, 1).0 * 1e3,
            spread(v, 2).0 * 1e3,
            spread(v, 3).0 * 1e3
        )
    };
    phases("covla", &r.covla);
    let mut row = format!(
        "{name:<6} {batch:>6} {:>9} {:>10} {:>26}",
        r.params,
        r.trainable,
        ms(spread(&r.covla, 0))
    );
    match &r.lerobot {
        Some((theirs, rss)) => {
            phases("LeRobot", theirs);
            let ratios: Vec<StepTimes> =
                r.covla.iter().zip(theirs).map(|(c, l)| [l[0] / c[0], 0.0, 0.0, 0.0]).collect();
            let (m, lo, hi) = spread(&ratios, 0);
            row.push_str(&format!(
                " {:>26} {:>22} {:>16.1} {:>18.1}",
                ms(spread(theirs, 0)),
                format!("{m:.2} [{lo:.2}, {hi:.2}]"),
                r.covla_rss_mib,
                rss
            ));
        }
        None => {
            row.push_str(&format!(" {:>26} {:>22} {:>16.1} {:>18}", "-", "-", r.covla_rss_mib, "-"))
        }
    }
    row.push_str(&format!("  {load_before} -> {load_after}"));
    Ok(row)
}

/// A random X-VLA batch of `b` samples (views in [0, 1], grippers in {0, 1}, tokens at the
/// config's length), written to `dir/batch.safetensors` for LeRobot's side.
fn xvla_bench_batch(
    p: &covla_policies::xvla::XVlaPolicy,
    b: i64,
    dir: &Path,
) -> anyhow::Result<Vec<(String, tch::Tensor)>> {
    use tch::{Kind, Tensor};
    tch::manual_seed(0);
    let c = &p.config;
    let cpu = tch::Device::Cpu;
    let mut out = Vec::new();
    for (k, f) in c.input_features.0.iter() {
        let mut shape = vec![b];
        shape.extend(f.shape.iter().map(|&d| d as i64));
        let t = if k.starts_with("observation.images.") {
            Tensor::f_rand(shape.as_slice(), (Kind::Float, cpu))?
        } else {
            Tensor::f_randn(shape.as_slice(), (Kind::Float, cpu))?
        };
        out.push((k.clone(), t));
    }
    let vocab = p.florence_config.text.vocab_size;
    let len = c.tokenizer_max_length as i64;
    out.push((
        "observation.language.tokens".into(),
        Tensor::f_randint_low(3, vocab, [b, len], (Kind::Int64, cpu))?,
    ));
    let dim = p.action_space.real_dim();
    let a = Tensor::f_randn([b, c.chunk_size, dim], (Kind::Float, cpu))?.f_mul_scalar(0.1)?;
    let mut a = a;
    for &g in p.action_space.bce_grippers() {
        let bit = a.f_select(-1, g)?.f_gt(0.0)?.f_to_kind(Kind::Float)?;
        a.f_select(-1, g)?.f_copy_(&bit)?;
    }
    let _ = &mut a;
    out.push(("action".into(), a));
    tch::Tensor::write_safetensors(&out, dir.join("batch.safetensors"))?;
    Ok(out)
}

/// One X-VLA training step as LeRobot's `update_policy` runs it: train mode (dropout on),
/// every parameter trainable, clipping, AdamW with `XVLAAdamWConfig`'s groups.
fn bench_covla_xvla(
    dir: &Path,
    b: i64,
    steps: usize,
    warmup: usize,
    device: Device,
    lerobot: Option<(&Path, i32)>,
) -> anyhow::Result<BenchResult> {
    use covla_policies::train::TrainSettings;
    use covla_policies::xvla::XVlaPolicy;
    let cfg = covla_policies::xvla::XVlaConfig::from_file(&dir.join("config.json"))?;
    let mut p = XVlaPolicy::new(cfg, device)?;
    if lerobot.is_some() {
        // As for SmolVLA: LeRobot's side loads these, so both time the same values.
        p.save_weights(dir)?;
        reset_peak_rss();
    }
    let batch: covla_policies::smolvla::Batch = xvla_bench_batch(&p, b, dir)?
        .into_iter()
        .map(|(k, t)| Ok((k, t.f_to_device(device.tch())?)))
        .collect::<anyhow::Result<_>>()?;
    let adamw = TrainSettings::xvla(&p.config, 1).adamw;
    let params = p.num_parameters();
    let side = lerobot
        .map(|(py, threads)| LeRobotSide::start(py, dir, threads, &device_arg(device)))
        .transpose()?;
    timed_steps(&mut p, &batch, adamw, steps, warmup, device, params, side)
}

/// LeRobot's side of the interleaved benchmark: its script in `--serve` mode, one training
/// step per request on stdin, times answered as JSON lines on stdout.
struct LeRobotSide {
    child: std::process::Child,
    stdin: std::process::ChildStdin,
    stdout: std::io::BufReader<std::process::ChildStdout>,
    log: PathBuf,
    params: usize,
    trainable: usize,
}

impl LeRobotSide {
    /// Writes the scripts beside the config in `dir`, starts them, waits for the model.
    fn start(python: &Path, dir: &Path, threads: i32, device: &str) -> anyhow::Result<Self> {
        use std::process::{Command, Stdio};
        // The script imports lerobot_common from its own folder: both go beside the configs.
        let scripts = dir.join("lerobot-bench");
        std::fs::create_dir_all(&scripts)
            .with_context(|| format!("creating {}", scripts.display()))?;
        let (name, text) = if policy_type(dir)? == "xvla" {
            ("lerobot_xvla_train_step.py", LEROBOT_XVLA_TRAIN_STEP_PY)
        } else {
            ("lerobot_train_step.py", LEROBOT_TRAIN_STEP_PY)
        };
        let script = scripts.join(name);
        std::fs::write(&script, text)?;
        std::fs::write(scripts.join("lerobot_common.py"), LEROBOT_COMMON_PY)?;
        let log = scripts.join("stderr.log");
        let mut child = Command::new(python)
            .arg(&script)
            .arg("--config-dir")
            .arg(dir)
            .args(["--threads", &threads.to_string(), "--serve", "--device", device])
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(std::fs::File::create(&log)?)
            .spawn()
            .with_context(|| format!("running {}", python.display()))?;
        let stdin = child.stdin.take().context("no stdin")?;
        let stdout = std::io::BufReader::new(child.stdout.take().context("no stdout")?);
        let mut side = Self { child, stdin, stdout, log, params: 0, trainable: 0 };
        let ready = side.reply()?;
        let count = |k: &str| {
            ready[k].as_u64().map(|n| n as usize).with_context(|| format!("no `{k}` in {ready}"))
        };
        side.params = count("params")?;
        side.trainable = count("trainable")?;
        Ok(side)
    }

    /// The next JSON line the script prints (LeRobot prints other lines too).
    fn reply(&mut self) -> anyhow::Result<serde_json::Value> {
        use std::io::BufRead;
        let mut line = String::new();
        loop {
            line.clear();
            if self.stdout.read_line(&mut line)? == 0 {
                let log = std::fs::read_to_string(&self.log).unwrap_or_default();
                let tail: String = log
                    .lines()
                    .rev()
                    .take(20)
                    .collect::<Vec<_>>()
                    .into_iter()
                    .rev()
                    .collect::<Vec<_>>()
                    .join("\n");
                anyhow::bail!("LeRobot's benchmark script exited early:\n{tail}");
            }
            if line.starts_with('{') {
                return parse_json(line.trim(), "LeRobot's benchmark script");
            }
        }
    }

    fn request(&mut self, cmd: &str) -> anyhow::Result<serde_json::Value> {
        use std::io::Write;
        writeln!(self.stdin, "{cmd}")?;
        self.stdin.flush()?;
        self.reply()
    }

    /// One LeRobot training step.
    fn step(&mut self) -> anyhow::Result<StepTimes> {
        let v = self.request("step")?;
        let num = |k: &str| v[k].as_f64().with_context(|| format!("no `{k}` in {v}"));
        Ok([num("step_s")?, num("forward_s")?, num("backward_s")?, num("clip_adamw_s")?])
    }

    /// Ends the script; its peak RSS in MiB.
    fn finish(mut self) -> anyhow::Result<f64> {
        let v = self.request("done")?;
        let _ = self.child.wait();
        v["peak_rss_mib"].as_f64().with_context(|| format!("no peak RSS in {v}"))
    }
}

/// A [`covla_fed::LocalTrainer`] that adds the time spent in `train` to a counter.
struct TimedTrainer<'a, T: covla_fed::LocalTrainer> {
    inner: &'a mut T,
    train_s: f64,
}

impl<T: covla_fed::LocalTrainer> covla_fed::LocalTrainer for TimedTrainer<'_, T> {
    fn load(&mut self, params: &covla_fed::ParamSet) -> Result<(), covla_fed::TrainError> {
        self.inner.load(params)
    }
    fn params(&self) -> Result<covla_fed::ParamSet, covla_fed::TrainError> {
        self.inner.params()
    }
    fn train(
        &mut self,
        job: &covla_fed::LocalJob<'_>,
    ) -> Result<covla_fed::LocalReport, covla_fed::TrainError> {
        let t0 = std::time::Instant::now();
        let r = self.inner.train(job);
        self.train_s += t0.elapsed().as_secs_f64();
        r
    }
    fn reset_optimizer(&mut self) {
        self.inner.reset_optimizer();
    }
    fn num_samples(&self) -> u64 {
        self.inner.num_samples()
    }
}

/// One strategy's side of [`bench_rounds`]: its two halves and what the client keeps.
struct RoundSide {
    name: &'static str,
    server: Box<dyn covla_fed::ServerStrategy>,
    client: Box<dyn covla_fed::ClientStrategy>,
    params: covla_fed::ParamSet,
    trainer_state: covla_fed::StrategyState,
    /// Per timed round: total, local training, everything else, the prox term inside local
    /// training.
    times: Vec<[f64; 4]>,
}

fn bench_rounds(
    name: &str,
    dir: &Path,
    b: i64,
    steps: usize,
    pairs: usize,
    sora: bool,
) -> anyhow::Result<()> {
    use covla_fed::admm::{AdmmMode, CoVlaConfig};
    use covla_fed::{ClientInfo, LocalTrainer, StrategyConfig};
    use covla_policies::lora::{LoraConfig, LoraModel, LoraTargets};
    use covla_policies::smolvla::TrainMode;
    use covla_policies::train::{AdamWConfig, InMemoryBatches, TrainSettings, Trainer};
    write_bench_config(name, dir)?;
    anyhow::ensure!(policy_type(dir)? != "xvla", "bench-rounds runs SmolVLA configs");
    let vlm = VlmConfig::from_file(&dir.join("vlm_config.json"))?;
    let cfg = SmolVlaConfig::from_file(&dir.join("config.json"))?;
    // Each side has its own model: FedAvg and Co-VLA share one (the same trainable set),
    // LoRA and SoRA each attach their own adapters (SoRA's with gates).
    let build = |adapter: Option<bool>| -> anyhow::Result<SmolVlaPolicy> {
        let mut p = SmolVlaPolicy::new(cfg.clone(), vlm.clone(), Device::Cpu)?;
        p.set_train_mode(TrainMode::ExpertOnly);
        if let Some(gates) = adapter {
            tch::manual_seed(0);
            p.add_lora(&LoraConfig { sora: gates, ..LoraConfig::new(8, LoraTargets::AllLinear) })?;
            p.freeze_prefix_only_adapters();
        }
        Ok(p)
    };
    let co_vla = |mode: AdmmMode| {
        StrategyConfig::CoVla(CoVlaConfig { mode, gate_lambda: 1e-3, ..Default::default() })
    };
    let plans: Vec<(&'static str, Option<bool>, StrategyConfig)> = if sora {
        vec![
            ("lora", Some(false), co_vla(AdmmMode::Lora)),
            ("sora", Some(true), co_vla(AdmmMode::Sora)),
        ]
    } else {
        vec![
            ("fedavg", None, StrategyConfig::FedAvg { persist_optimizer: true }),
            ("co_vla", None, co_vla(AdmmMode::Full)),
        ]
    };
    let mut trainers = Vec::new();
    let mut sides = Vec::new();
    for (label, adapter, strategy) in plans {
        let p = build(adapter)?;
        let batch: covla_policies::smolvla::Batch = bench_batch(&p, b, dir)?.into_iter().collect();
        let settings = TrainSettings {
            adamw: AdamWConfig::from_smolvla(&p.config),
            schedule: None,
            grad_accumulation: 1,
            noise_seed: Some(0),
        };
        let trainer = Trainer::new(p, InMemoryBatches::new(vec![batch], b as u64), settings);
        let init = trainer.params().map_err(|e| anyhow::anyhow!("{e}"))?;
        let clients = [ClientInfo { num_samples: b as u64 }];
        sides.push(RoundSide {
            name: label,
            server: strategy.server(&init, &clients)?,
            client: strategy.client(0)?,
            params: init,
            trainer_state: Default::default(),
            times: Vec::new(),
        });
        trainers.push(trainer);
    }
    for round in 0..=pairs {
        for (side, trainer) in sides.iter_mut().zip(&mut trainers) {
            let t0 = std::time::Instant::now();
            trainer.load(&side.params).map_err(|e| anyhow::anyhow!("{e}"))?;
            trainer.load_trainer_state(&side.trainer_state)?;
            let bc = side.server.broadcast(0)?;
            let prox0 = trainer.prox_seconds();
            let mut timed = TimedTrainer { inner: trainer, train_s: 0.0 };
            let up = side.client.run_round(&bc, &mut timed, steps)?;
            let train_s = timed.train_s;
            let prox_s = trainer.prox_seconds() - prox0;
            side.params = trainer.params().map_err(|e| anyhow::anyhow!("{e}"))?;
            side.trainer_state = trainer.trainer_state()?;
            side.server.aggregate(vec![(0, up)])?;
            let total = t0.elapsed().as_secs_f64();
            if round > 0 {
                side.times.push([total, train_s, total - train_s, prox_s]);
            }
        }
    }
    let n: Vec<String> = sides.iter().map(|s| format!("{} {}", s.params.numel(), s.name)).collect();
    println!(
        "{name}: trainable parameters {}, batch {b}, {steps} local steps per round, {pairs} \
         rounds per strategy interleaved (medians [min, max])",
        n.join(", ")
    );
    println!(
        "{:<8} {:>26} {:>26} {:>26}",
        "strategy", "round (ms)", "local steps (ms)", "rest (ms)"
    );
    for side in &sides {
        let cell = |c: usize| {
            let (m, lo, hi) = spread(&side.times, c);
            format!("{:.2} [{:.2}, {:.2}]", m * 1e3, lo * 1e3, hi * 1e3)
        };
        println!("{:<8} {:>26} {:>26} {:>26}", side.name, cell(0), cell(1), cell(2));
    }
    let (base, other) = (&sides[0].times, &sides[1].times);
    let pct = |c: usize, of: usize| -> Vec<[f64; 4]> {
        other
            .iter()
            .zip(base)
            .map(|(o, f)| [100.0 * (o[c] - f[c]) / f[of], 0.0, 0.0, 0.0])
            .collect()
    };
    let (a, b_) = (sides[1].name, sides[0].name);
    // Local steps vary by tens of percent from round to round on a shared machine, so the
    // prox term is timed where it runs and the passes as everything outside local training.
    let rows: Vec<(&str, usize)> = if sora {
        vec![
            ("round (noisy: local steps vary)", 0),
            ("local steps (the gates in the step)", 1),
            ("rest (load, passes, thresholding, copies)", 2),
        ]
    } else {
        vec![
            ("round (noisy: local steps vary)", 0),
            ("the prox term, timed in the step", 3),
            ("rest (load, passes, copies, aggregation)", 2),
        ]
    };
    for (what, c) in rows {
        let (m, lo, hi) = spread(&pct(c, 0), 0);
        println!("{a} over {b_}, {what}: {m:+.2}% [{lo:+.2}, {hi:+.2}] of {b_}'s round");
    }
    Ok(())
}

/// A device as PyTorch names it.
fn device_arg(d: Device) -> String {
    match d {
        Device::Cuda(i) => format!("cuda:{i}"),
        _ => "cpu".to_owned(),
    }
}
