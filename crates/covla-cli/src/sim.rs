use std::path::PathBuf;

use covla_tabletop::Suite;

/// `covla sim ...`: the built-in tabletop benchmark.
#[derive(clap::Subcommand)]
pub enum Sim {
    /// Record scripted-expert demonstrations as a LeRobot v3.0 dataset.
    Record {
        /// Suite: spatial, object, goal or long.
        #[arg(long, default_value = "spatial")]
        suite: String,
        /// Successful episodes per task (failed expert attempts are discarded).
        #[arg(long, default_value_t = 50)]
        episodes_per_task: usize,
        /// Output dataset folder (must not exist).
        #[arg(long)]
        out: PathBuf,
        /// Store cameras as AV1 video instead of PNG images.
        #[arg(long)]
        video: bool,
        /// Camera resolution (32 to 256).
        #[arg(long, default_value_t = 64)]
        resolution: usize,
        /// Seed of the initial states and the expert's noise.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// A built-in robot (canonical, opposite, wide-fast, side-small) to record: its
        /// cameras, action frame, control rate (the dataset's fps) and image size (replacing
        /// --resolution).
        #[arg(long)]
        robot: Option<String>,
    },
}

pub fn run(s: &Sim) -> anyhow::Result<()> {
    let Sim::Record { suite, episodes_per_task, out, video, resolution, seed, robot } = s;
    let suite: Suite = suite.parse()?;
    let env = match robot {
        Some(name) => covla_tabletop::embodiment::builtin(name)?,
        None => covla_tabletop::EnvConfig { resolution: *resolution, ..Default::default() },
    };
    let r = covla_tabletop::record_with(&covla_tabletop::DemoConfig {
        video: *video,
        ..covla_tabletop::DemoConfig::new(suite, *episodes_per_task, *seed, out, &env)
    })?;
    println!(
        "wrote {} episodes ({} frames, {} discarded expert failures) of the {} suite to {} in {:.1} s",
        r.episodes.len(),
        r.frames,
        r.discarded,
        suite.name(),
        r.out_dir.display(),
        r.seconds
    );
    Ok(())
}
