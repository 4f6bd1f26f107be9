//! Writes covla-made checkpoints for LeRobot to load (see `scripts/goldens/regenerate.py
//! check-checkpoint`).
//!
//! Loads the tiny SmolVLA fixture (`tests/data/smolvla_tiny/policy`) and its LoRA adapter
//! (`tests/data/smolvla_tiny/lora`) with covla, then saves them with covla's own writers:
//!
//! * `OUT/policy/`: `SmolVlaPolicy::save` (`config.json` + `model.safetensors`);
//! * `OUT/lora/`: `SmolVlaPolicy::save_peft_adapter` (`adapter_config.json` +
//!   `adapter_model.safetensors`), with `base_model_name_or_path` = `policy`.
//!
//! ```text
//! cargo run -p covla-policies --example export_checkpoint -- OUT [FIXTURE_DIR]
//! ```

use std::path::PathBuf;
use std::process::ExitCode;

use covla_policies::lora::LoraModel;
use covla_policies::nn::Device;
use covla_policies::smolvla::{SmolVlaPolicy, VlmConfig};

fn run() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let out = PathBuf::from(args.next().ok_or("usage: export_checkpoint OUT [FIXTURE_DIR]")?);
    let fixture = args.next().map_or_else(
        || PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/smolvla_tiny"),
        PathBuf::from,
    );
    let vlm = || VlmConfig::from_file(&fixture.join("vlm_config.json"));

    let base = SmolVlaPolicy::load(&fixture.join("policy"), vlm()?, Device::Cpu)?;
    let policy_dir = out.join("policy");
    base.save(&policy_dir)?;
    println!("wrote {}", policy_dir.display());

    let mut adapted = SmolVlaPolicy::load(&fixture.join("policy"), vlm()?, Device::Cpu)?;
    let modules = adapted.load_peft_adapter(&fixture.join("lora"))?;
    let lora_dir = out.join("lora");
    adapted.save_peft_adapter(&lora_dir, "policy")?;
    println!("wrote {} ({} adapted modules)", lora_dir.display(), modules.len());
    Ok(())
}

// A command-line tool reports its failure on stderr.
#[allow(clippy::print_stderr)]
fn main() -> ExitCode {
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("export_checkpoint: {e}");
            ExitCode::FAILURE
        }
    }
}
