//! Run reports: line plots rendered without system fonts (a DejaVu Sans copy is embedded), so a
//! fresh machine or a headless server draws the same pictures.

mod plot;

pub use plot::{LineChart, ReportError, Series};
