//! Run reports: per-round metrics logs (JSONL, TensorBoard event files), aligned tables, and line
//! plots rendered without system fonts (a DejaVu Sans copy is embedded), so a fresh machine or a
//! headless server draws the same pictures.

pub mod heatmap;
pub mod metrics;
mod plot;
pub mod stats;
pub mod table;
pub mod tensorboard;

pub use metrics::{MetricsError, MetricsLog, Record, read_jsonl};
pub use plot::{LineChart, ReportError, Series, metric_chart, plot_metric};
pub use table::{markdown_table, text_table};
pub use tensorboard::{EventError, EventWriter, ScalarEvent, read_events};
