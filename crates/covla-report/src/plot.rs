use std::path::{Path, PathBuf};
use std::sync::Once;

use plotters::prelude::*;

use crate::metrics::Record;

/// DejaVu Sans (Bitstream Vera licence, see assets/DejaVuSans-LICENSE.txt).
pub(crate) static FONT: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");
pub(crate) const FAMILY: &str = "covla-sans";
pub(crate) static REGISTER: Once = Once::new();

/// Errors while drawing or writing a chart.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    /// The chart has nothing drawable.
    #[error("chart `{0}` has no finite points to draw")]
    Empty(String),
    /// Drawing failed.
    #[error("drawing {path}: {message}")]
    Draw {
        /// Output file.
        path: String,
        /// What the backend said.
        message: String,
    },
    /// Writing failed.
    #[error("writing {path}: {source}")]
    Io {
        /// Output file.
        path: String,
        /// Underlying error.
        #[source]
        source: std::io::Error,
    },
}

/// One named curve.
#[derive(Debug, Clone)]
pub struct Series {
    /// Legend label.
    pub label: String,
    /// (x, y) points; non-finite points (and non-positive ones on a log axis) are skipped.
    pub points: Vec<(f64, f64)>,
    /// The x of one point to mark with a dot (a run's plateau round).
    pub marker: Option<f64>,
}

/// A line chart of several series.
#[derive(Debug, Clone)]
pub struct LineChart {
    /// Title above the plot.
    pub title: String,
    /// X axis label.
    pub x_label: String,
    /// Y axis label.
    pub y_label: String,
    /// Logarithmic y axis.
    pub log_y: bool,
    /// Curves.
    pub series: Vec<Series>,
}

/// A series' label, drawable points, and its marked point if that point is drawable.
type CleanSeries = (String, Vec<(f64, f64)>, Option<(f64, f64)>);

const COLORS: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
];

impl LineChart {
    fn clean(&self) -> Vec<CleanSeries> {
        self.series
            .iter()
            .map(|s| {
                let pts = s
                    .points
                    .iter()
                    .copied()
                    .filter(|(x, y)| x.is_finite() && y.is_finite() && (!self.log_y || *y > 0.0))
                    .collect::<Vec<_>>();
                let mark = s.marker.and_then(|m| pts.iter().copied().find(|(x, _)| *x == m));
                (s.label.clone(), pts, mark)
            })
            .collect()
    }

    fn draw<DB: DrawingBackend>(
        &self,
        root: &DrawingArea<DB, plotters::coord::Shift>,
    ) -> Result<(), String>
    where
        DB::ErrorType: 'static,
    {
        let series = self.clean();
        let all: Vec<(f64, f64)> = series.iter().flat_map(|(_, p, _)| p.iter().copied()).collect();
        let (x0, x1) = bounds(all.iter().map(|p| p.0));
        let (y0, y1) = bounds(all.iter().map(|p| p.1));
        root.fill(&WHITE).map_err(|e| e.to_string())?;
        let font = |size: u32| (FAMILY, size).into_font();
        let mut builder = ChartBuilder::on(root);
        builder
            .caption(&self.title, font(22))
            .margin(14)
            .x_label_area_size(42)
            .y_label_area_size(70);
        macro_rules! body {
            ($chart:expr) => {{
                let mut chart = $chart;
                chart
                    .configure_mesh()
                    .x_desc(&self.x_label)
                    .y_desc(&self.y_label)
                    .label_style(font(14))
                    .x_label_formatter(&|x| tick(*x))
                    .y_label_formatter(&|y| tick(*y))
                    .axis_desc_style(font(16))
                    .draw()
                    .map_err(|e| e.to_string())?;
                for (i, (label, pts, mark)) in series.iter().enumerate() {
                    let color = COLORS[i % COLORS.len()];
                    if let Some(p) = mark {
                        chart
                            .draw_series(std::iter::once(Circle::new(*p, 6, color.filled())))
                            .map_err(|e| e.to_string())?;
                    }
                    chart
                        .draw_series(LineSeries::new(pts.iter().copied(), color.stroke_width(2)))
                        .map_err(|e| e.to_string())?
                        .label(label.as_str())
                        .legend(move |(x, y)| {
                            PathElement::new(vec![(x, y), (x + 18, y)], color.stroke_width(3))
                        });
                }
                chart
                    .configure_series_labels()
                    .label_font(font(14))
                    .background_style(WHITE.mix(0.85))
                    .border_style(BLACK)
                    .position(SeriesLabelPosition::MiddleRight)
                    .draw()
                    .map_err(|e| e.to_string())?;
            }};
        }
        if self.log_y {
            let (lo, hi) = (y0.max(f64::MIN_POSITIVE), y1.max(y0 * 10.0));
            body!(
                builder
                    .build_cartesian_2d(x0..x1, (lo..hi).log_scale())
                    .map_err(|e| e.to_string())?
            );
        } else {
            body!(builder.build_cartesian_2d(x0..x1, y0..y1).map_err(|e| e.to_string())?);
        }
        root.present().map_err(|e| e.to_string())
    }

    fn check(&self) -> Result<(), ReportError> {
        REGISTER.call_once(|| {
            // The bundled font is valid; a failure would only mean text falls back to nothing.
            let _ = plotters::style::register_font(FAMILY, FontStyle::Normal, FONT);
        });
        if self.clean().iter().all(|(_, p, _)| p.is_empty()) {
            return Err(ReportError::Empty(self.title.clone()));
        }
        Ok(())
    }

    /// Renders a PNG of `width` x `height` pixels to `path` (atomically).
    pub fn save_png(&self, path: &Path, width: u32, height: u32) -> Result<(), ReportError> {
        self.check()?;
        let tmp = temp_path(path, "png");
        let result = {
            let root = BitMapBackend::new(&tmp, (width, height)).into_drawing_area();
            self.draw(&root)
        };
        finish(result, &tmp, path)
    }

    /// Renders an SVG to `path` (atomically).
    pub fn save_svg(&self, path: &Path, width: u32, height: u32) -> Result<(), ReportError> {
        self.check()?;
        let tmp = temp_path(path, "svg");
        let result = {
            let root = SVGBackend::new(&tmp, (width, height)).into_drawing_area();
            self.draw(&root)
        };
        finish(result, &tmp, path)
    }
}

/// A chart of `metric` against round, one series per run (in order of first appearance).
///
/// Records lacking the metric are skipped; a round logged twice in one run keeps its last value.
/// `metric` may also be `step` or `wall_s`.
pub fn metric_chart(records: &[Record], metric: &str, title: &str, y_log: bool) -> LineChart {
    let mut runs: Vec<(String, Vec<(u64, f64)>)> = Vec::new();
    for r in records {
        let Some(v) = r.get(metric) else { continue };
        let i = match runs.iter().position(|(name, _)| *name == r.run) {
            Some(i) => i,
            None => {
                runs.push((r.run.clone(), Vec::new()));
                runs.len() - 1
            }
        };
        runs[i].1.push((r.round, v));
    }
    let series = runs
        .into_iter()
        .map(|(label, mut pts)| {
            // A stable sort keeps logging order within a round, so dedup keeps the last entry.
            pts.sort_by_key(|p| p.0);
            pts.reverse();
            pts.dedup_by_key(|p| p.0);
            pts.reverse();
            let points = pts.into_iter().map(|(x, y)| (x as f64, y)).collect();
            Series { label, points, marker: None }
        })
        .collect();
    LineChart {
        title: title.to_string(),
        x_label: "round".into(),
        y_label: metric.to_string(),
        log_y: y_log,
        series,
    }
}

/// Plots `metric` against round, one line per run, to a 900x560 PNG and SVG (atomically).
pub fn plot_metric(
    records: &[Record],
    metric: &str,
    title: &str,
    y_log: bool,
    out_png: &Path,
    out_svg: &Path,
) -> Result<(), ReportError> {
    let chart = metric_chart(records, metric, title, y_log);
    chart.save_png(out_png, 900, 560)?;
    chart.save_svg(out_svg, 900, 560)
}

/// Short tick labels: integers as integers, tiny or huge values in scientific notation.
fn tick(v: f64) -> String {
    if v == 0.0 {
        "0".into()
    } else if v.abs() >= 1e5 || v.abs() < 1e-2 {
        format!("{v:.0e}")
    } else if v.fract() == 0.0 {
        format!("{v:.0}")
    } else {
        format!("{v:.2}")
    }
}

fn bounds(it: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) = it.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(v), b.max(v)));
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    if hi > lo { (lo, hi) } else { (lo - 0.5, hi + 0.5) }
}

pub(crate) fn temp_path(path: &Path, ext: &str) -> PathBuf {
    let name = path.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_default();
    path.with_file_name(format!(".{name}.tmp-{}.{ext}", std::process::id()))
}

pub(crate) fn finish(
    result: Result<(), String>,
    tmp: &Path,
    path: &Path,
) -> Result<(), ReportError> {
    let shown = path.display().to_string();
    if let Err(message) = result {
        let _ = std::fs::remove_file(tmp);
        return Err(ReportError::Draw { path: shown, message });
    }
    // Plots are rewritten every round; they need no fsync, only never to be seen half drawn.
    std::fs::rename(tmp, path).map_err(|source| {
        let _ = std::fs::remove_file(tmp);
        ReportError::Io { path: shown, source }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn renders_png_and_svg_with_text() {
        let dir = std::env::temp_dir().join(format!("covla-plot-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let chart = LineChart {
            title: "distance to optimum".into(),
            x_label: "round".into(),
            y_label: "relative distance".into(),
            log_y: true,
            series: vec![
                Series {
                    label: "co_vla".into(),
                    points: (1..50).map(|i| (f64::from(i), 0.8f64.powi(i))).collect(),
                    marker: Some(10.0),
                },
                Series {
                    label: "fedavg".into(),
                    points: (1..50).map(|i| (f64::from(i), 0.3 + 0.5f64.powi(i))).collect(),
                    marker: None,
                },
            ],
        };
        let png = dir.join("c.png");
        chart.save_png(&png, 640, 400).unwrap();
        let bytes = std::fs::read(&png).unwrap();
        assert_eq!(&bytes[1..4], b"PNG");
        let svg = dir.join("c.svg");
        chart.save_svg(&svg, 640, 400).unwrap();
        let text = std::fs::read_to_string(&svg).unwrap();
        assert!(text.contains("co_vla") && text.contains("relative distance"));
        let empty = LineChart { series: vec![], ..chart };
        assert!(matches!(empty.save_png(&png, 10, 10), Err(ReportError::Empty(_))));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    fn rec(run: &str, round: u64, loss: Option<f64>) -> Record {
        Record {
            run: run.into(),
            round,
            step: round * 4,
            wall_s: 0.0,
            values: loss.map(|l| ("loss".to_string(), l)).into_iter().collect(),
        }
    }

    #[test]
    fn a_marker_sits_on_its_curve_or_nowhere() {
        let series = |marker| Series {
            label: "run".into(),
            points: vec![(1.0, 4.0), (2.0, 2.0), (3.0, 1.9)],
            marker,
        };
        let chart = |marker| LineChart {
            title: "t".into(),
            x_label: "round".into(),
            y_label: "loss".into(),
            log_y: true,
            series: vec![series(marker)],
        };
        assert_eq!(chart(Some(3.0)).clean()[0].2, Some((3.0, 1.9)));
        // A marker at a round the curve lacks draws nothing rather than a stray dot.
        assert_eq!(chart(Some(7.0)).clean()[0].2, None);
        assert_eq!(chart(None).clean()[0].2, None);
    }

    #[test]
    fn metric_chart_groups_by_run() {
        let records = vec![
            rec("fedavg", 2, Some(0.5)),
            rec("co_vla", 1, Some(0.9)),
            rec("fedavg", 1, Some(0.8)),
            rec("co_vla", 2, None),
            rec("fedavg", 2, Some(0.4)),
        ];
        let chart = metric_chart(&records, "loss", "loss", false);
        let got: Vec<(&str, &[(f64, f64)])> =
            chart.series.iter().map(|s| (s.label.as_str(), s.points.as_slice())).collect();
        assert_eq!(
            got,
            vec![("fedavg", &[(1.0, 0.8), (2.0, 0.4)][..]), ("co_vla", &[(1.0, 0.9)][..])]
        );
        let steps = metric_chart(&records, "step", "s", false);
        assert_eq!(steps.series[1].points, vec![(1.0, 4.0), (2.0, 8.0)]);

        let dir = std::env::temp_dir().join(format!("covla-plot-metric-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let (png, svg) = (dir.join("loss.png"), dir.join("loss.svg"));
        plot_metric(&records, "loss", "training loss", true, &png, &svg).unwrap();
        assert_eq!(&std::fs::read(&png).unwrap()[1..4], b"PNG");
        let text = std::fs::read_to_string(&svg).unwrap();
        assert!(
            text.contains("fedavg") && text.contains("co_vla") && text.contains("training loss")
        );
        let missing = plot_metric(&records, "acc", "acc", false, &png, &svg);
        assert!(matches!(missing, Err(ReportError::Empty(_))));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
