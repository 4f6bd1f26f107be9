//! A labelled matrix drawn as a heat map (the cross-task loss figure), PNG and SVG.

use std::path::Path;

use plotters::prelude::*;

use crate::plot::{FAMILY, FONT, REGISTER, ReportError, finish, temp_path};

/// A matrix of values with row and column labels; non-finite cells are drawn grey.
#[derive(Debug, Clone)]
pub struct Heatmap {
    /// Title above the map.
    pub title: String,
    /// What the rows are (left axis).
    pub row_label: String,
    /// What the columns are (bottom axis).
    pub col_label: String,
    /// Row labels, top to bottom.
    pub rows: Vec<String>,
    /// Column labels, left to right.
    pub cols: Vec<String>,
    /// `values[r][c]`.
    pub values: Vec<Vec<f64>>,
}

/// Light (low) to dark (high): white through orange to dark red.
fn color(t: f64) -> RGBColor {
    let t = t.clamp(0.0, 1.0);
    let lerp = |a: f64, b: f64| (a + (b - a) * t).round() as u8;
    RGBColor(lerp(255.0, 140.0), lerp(245.0, 20.0), lerp(235.0, 20.0))
}

impl Heatmap {
    fn check(&self) -> Result<(f64, f64), ReportError> {
        REGISTER.call_once(|| {
            let _ = plotters::style::register_font(FAMILY, FontStyle::Normal, FONT);
        });
        let shape_ok = self.values.len() == self.rows.len()
            && self.values.iter().all(|r| r.len() == self.cols.len());
        let finite: Vec<f64> =
            self.values.iter().flatten().copied().filter(|v| v.is_finite()).collect();
        if !shape_ok || finite.is_empty() {
            return Err(ReportError::Empty(self.title.clone()));
        }
        let lo = finite.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = finite.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        Ok((lo, hi))
    }

    fn draw<DB: DrawingBackend>(
        &self,
        root: &DrawingArea<DB, plotters::coord::Shift>,
        (lo, hi): (f64, f64),
    ) -> Result<(), String>
    where
        DB::ErrorType: 'static,
    {
        let (nr, nc) = (self.rows.len(), self.cols.len());
        let font = |size: u32| (FAMILY, size).into_font();
        root.fill(&WHITE).map_err(|e| e.to_string())?;
        let mut chart = ChartBuilder::on(root)
            .caption(&self.title, font(18))
            .margin(14)
            .x_label_area_size(44)
            .y_label_area_size(90)
            .build_cartesian_2d((0..nc - 1).into_segmented(), (0..nr - 1).into_segmented())
            .map_err(|e| e.to_string())?;
        let rows = self.rows.clone();
        let cols = self.cols.clone();
        // Labels sit at segment centres; row 0 is drawn at the top.
        let centre = |v: &SegmentValue<usize>| match v {
            SegmentValue::CenterOf(i) => Some(*i),
            _ => None,
        };
        chart
            .configure_mesh()
            .disable_mesh()
            .x_desc(&self.col_label)
            .y_desc(&self.row_label)
            .x_labels(nc)
            .y_labels(nr)
            .label_style(font(14))
            .axis_desc_style(font(16))
            .x_label_formatter(&|x| {
                centre(x).and_then(|i| cols.get(i).cloned()).unwrap_or_default()
            })
            .y_label_formatter(&|y| {
                centre(y)
                    .and_then(|i| rows.get(nr.checked_sub(1 + i)?).cloned())
                    .unwrap_or_default()
            })
            .draw()
            .map_err(|e| e.to_string())?;
        let span = if hi > lo { hi - lo } else { 1.0 };
        let cells = self.values.iter().enumerate().flat_map(|(r, row)| {
            row.iter().enumerate().map(move |(c, v)| {
                let y = nr - 1 - r;
                let fill =
                    if v.is_finite() { color((v - lo) / span) } else { RGBColor(200, 200, 200) };
                Rectangle::new(
                    [
                        (SegmentValue::Exact(c), SegmentValue::Exact(y)),
                        (SegmentValue::Exact(c + 1), SegmentValue::Exact(y + 1)),
                    ],
                    fill.filled(),
                )
            })
        });
        chart.draw_series(cells).map_err(|e| e.to_string())?;
        let labels = self.values.iter().enumerate().flat_map(|(r, row)| {
            row.iter().enumerate().map(move |(c, v)| {
                let t = if v.is_finite() { (v - lo) / span } else { 0.0 };
                let ink = if t > 0.6 { WHITE } else { BLACK };
                let style = font(12).color(&ink).pos(plotters::style::text_anchor::Pos::new(
                    plotters::style::text_anchor::HPos::Center,
                    plotters::style::text_anchor::VPos::Center,
                ));
                Text::new(
                    format!("{v:.2}"),
                    (SegmentValue::CenterOf(c), SegmentValue::CenterOf(nr - 1 - r)),
                    style,
                )
            })
        });
        chart.draw_series(labels).map_err(|e| e.to_string())?;
        root.present().map_err(|e| e.to_string())
    }

    /// Writes the map as a PNG and an SVG (atomically), 70 pixels a cell plus margins.
    pub fn save(&self, png: &Path, svg: &Path) -> Result<(), ReportError> {
        let range = self.check()?;
        let w = (160 + 70 * self.cols.len() as u32).max(640);
        let h = 120 + 60 * self.rows.len() as u32;
        let tmp = temp_path(png, "png");
        let result = {
            let root = BitMapBackend::new(&tmp, (w, h)).into_drawing_area();
            self.draw(&root, range)
        };
        finish(result, &tmp, png)?;
        let tmp = temp_path(svg, "svg");
        let result = {
            let root = SVGBackend::new(&tmp, (w, h)).into_drawing_area();
            self.draw(&root, range)
        };
        finish(result, &tmp, svg)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn map(values: Vec<Vec<f64>>) -> Heatmap {
        Heatmap {
            title: "cross-task loss".into(),
            row_label: "fine-tuned on".into(),
            col_label: "evaluated on".into(),
            rows: vec!["t0".into(), "t1".into()],
            cols: vec!["t0".into(), "t1".into()],
            values,
        }
    }

    #[test]
    fn writes_png_and_svg_with_the_labels_and_refuses_a_ragged_matrix() {
        let dir = std::env::temp_dir().join(format!("covla-heatmap-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let (png, svg) = (dir.join("m.png"), dir.join("m.svg"));
        map(vec![vec![0.1, 0.9], vec![f64::NAN, 0.2]]).save(&png, &svg).unwrap();
        assert!(std::fs::read(&png).unwrap().starts_with(b"\x89PNG"));
        let text = std::fs::read_to_string(&svg).unwrap();
        assert!(text.contains("evaluated on") && text.contains("0.90"), "labels and values");
        assert!(map(vec![vec![0.1], vec![0.2, 0.3]]).save(&png, &svg).is_err());
        assert!(map(vec![vec![f64::NAN; 2]; 2]).save(&png, &svg).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
