use std::path::PathBuf;

use anyhow::Context;
use covla_data::LeRobotDataset;
use covla_data::commands::{frames, info, parse_indices};

use crate::util::write_atomic;

/// `covla dataset ...`.
#[derive(clap::Subcommand)]
pub enum Dataset {
    /// Version, fps, features, episodes, frames and tasks of a LeRobot dataset.
    Info {
        /// Dataset folder, or a repo id resolved in LeRobot's cache (`HF_LEROBOT_HOME`).
        dataset: String,
        /// Print JSON instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Every tensor LeRobot's `dataset[i]` returns for the given indices, as safetensors.
    Frames {
        /// Dataset folder or repo id.
        dataset: String,
        /// Global frame indices: `0,5,9` or ranges `3..7`.
        #[arg(long)]
        index: String,
        /// Output `.safetensors` file (tensors `"{i}.{feature}"`, metadata `"{i}.task"`).
        #[arg(long)]
        out: PathBuf,
    },
}

fn open(spec: &str) -> anyhow::Result<LeRobotDataset> {
    let root = covla_data::hub::resolve_dataset(spec)?;
    Ok(LeRobotDataset::open(&root)?)
}

pub fn run(d: &Dataset) -> anyhow::Result<()> {
    match d {
        Dataset::Info { dataset, json } => {
            let summary = info(&open(dataset)?);
            if *json {
                println!("{}", summary.to_json());
            } else {
                print!("{}", summary.to_text());
            }
        }
        Dataset::Frames { dataset, index, out } => {
            let ds = open(dataset)?;
            let export = frames(&ds, &parse_indices(index)?)?;
            let data: Vec<(String, covla_data::tensor::Tensor)> =
                export.tensors.into_iter().map(|t| (t.name, t.tensor)).collect();
            let bytes: Vec<Vec<u8>> = data.iter().map(|(_, t)| t.to_le_bytes()).collect();
            let views = data
                .iter()
                .zip(&bytes)
                .map(|((name, t), b)| {
                    let dtype = match t.dtype().safetensors_name() {
                        "F32" => safetensors::Dtype::F32,
                        "F64" => safetensors::Dtype::F64,
                        "I64" => safetensors::Dtype::I64,
                        _ => safetensors::Dtype::BOOL,
                    };
                    let view = safetensors::tensor::TensorView::new(dtype, t.shape.clone(), b)
                        .with_context(|| format!("tensor `{name}`"))?;
                    Ok((name.clone(), view))
                })
                .collect::<anyhow::Result<Vec<_>>>()?;
            let bytes = safetensors::serialize(views, Some(export.metadata.into_iter().collect()))
                .context("serialising frames")?;
            write_atomic(out, &bytes)?;
            println!("wrote {} tensors to {}", data.len(), out.display());
        }
    }
    Ok(())
}
