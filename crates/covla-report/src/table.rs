//! Aligned tables for reports (Markdown) and terminals (plain text). Cells that parse as numbers
//! are right-aligned so digits line up; everything else is left-aligned. A lone `-` (a value
//! that does not apply) counts as a number, so it sits in a numeric column's alignment.

/// Whether a cell reads as a number, or the `-` placeholder (and so is right-aligned).
fn is_number(cell: &str) -> bool {
    let c = cell.trim();
    c == "-" || c.parse::<f64>().is_ok()
}

fn width(s: &str) -> usize {
    s.chars().count()
}

/// Cells laid out per column: widths, and whether each column's non-empty body cells are all
/// numbers (Markdown can only align whole columns).
struct Layout {
    cols: usize,
    widths: Vec<usize>,
    numeric: Vec<bool>,
}

fn layout(headers: &[String], rows: &[Vec<String>], min_width: usize) -> Layout {
    let cols = rows.iter().map(Vec::len).chain([headers.len()]).max().unwrap_or(0);
    let mut widths = vec![min_width; cols];
    let mut numeric = vec![true; cols];
    let mut any = vec![false; cols];
    for (i, h) in headers.iter().enumerate() {
        widths[i] = widths[i].max(width(h));
    }
    for row in rows {
        for (i, c) in row.iter().enumerate() {
            widths[i] = widths[i].max(width(c));
            if !c.trim().is_empty() {
                any[i] = true;
                numeric[i] &= is_number(c);
            }
        }
    }
    for (n, a) in numeric.iter_mut().zip(any) {
        *n &= a;
    }
    Layout { cols, widths, numeric }
}

fn pad(cell: &str, w: usize, right: bool) -> String {
    let fill = " ".repeat(w.saturating_sub(width(cell)));
    if right { format!("{fill}{cell}") } else { format!("{cell}{fill}") }
}

fn line(cells: &[String], l: &Layout, sep: &str, edges: bool, header: bool) -> String {
    let empty = String::new();
    let parts: Vec<String> = (0..l.cols)
        .map(|i| {
            let c = cells.get(i).unwrap_or(&empty);
            // Headers follow their column's alignment; body cells their own content.
            let right = if header { l.numeric[i] } else { is_number(c) };
            pad(c, l.widths[i], right)
        })
        .collect();
    let body = parts.join(sep);
    let text = if edges { format!("| {body} |") } else { body };
    format!("{}\n", text.trim_end())
}

/// A GitHub-flavoured Markdown table with padded columns; numeric columns are marked `---:`.
pub fn markdown_table(headers: &[&str], rows: &[Vec<String>]) -> String {
    // A literal pipe would end the cell early.
    let esc = |s: &str| s.replace('|', "\\|");
    let headers: Vec<String> = headers.iter().map(|h| esc(h)).collect();
    let rows: Vec<Vec<String>> = rows.iter().map(|r| r.iter().map(|c| esc(c)).collect()).collect();
    let l = layout(&headers, &rows, 3);
    let mut out = line(&headers, &l, " | ", true, true);
    let rule: Vec<String> = (0..l.cols)
        .map(|i| {
            let w = l.widths[i];
            if l.numeric[i] { format!("{}:", "-".repeat(w - 1)) } else { "-".repeat(w) }
        })
        .collect();
    out.push_str(&format!("| {} |\n", rule.join(" | ")));
    for r in &rows {
        out.push_str(&line(r, &l, " | ", true, false));
    }
    out
}

/// A plain-text table for terminals: columns two spaces apart, a dashed rule under the header.
pub fn text_table(headers: &[&str], rows: &[Vec<String>]) -> String {
    let headers: Vec<String> = headers.iter().map(|h| h.to_string()).collect();
    let l = layout(&headers, rows, 0);
    let mut out = line(&headers, &l, "  ", false, true);
    let rule: Vec<String> = l.widths.iter().map(|&w| "-".repeat(w)).collect();
    out.push_str(&format!("{}\n", rule.join("  ")));
    for r in rows {
        out.push_str(&line(r, &l, "  ", false, false));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rows() -> Vec<Vec<String>> {
        vec![
            vec!["co_vla".into(), "0.91".into(), "12".into()],
            vec!["fedavg|x".into(), "0.5".into(), "n/a".into()],
            vec!["dilo".into()],
        ]
    }

    #[test]
    fn markdown_layout() {
        let t = markdown_table(&["strategy", "success", "rounds"], &rows());
        let want = "\
| strategy  | success | rounds |
| --------- | ------: | ------ |
| co_vla    |    0.91 |     12 |
| fedavg\\|x |     0.5 | n/a    |
| dilo      |         |        |
";
        assert_eq!(t, want);
    }

    #[test]
    fn text_layout() {
        let t = text_table(
            &["run", "loss"],
            &[vec!["a".into(), "1.25".into()], vec!["longer".into(), "-3e-4".into()]],
        );
        let want = "\
run      loss
------  -----
a        1.25
longer  -3e-4
";
        assert_eq!(t, want);
    }

    #[test]
    fn unicode_widths_and_empty() {
        let t = text_table(&["é"], &[vec!["ab".into()]]);
        assert_eq!(t, "é\n--\nab\n");
        assert_eq!(markdown_table(&[], &[]), "|  |\n|  |\n");
    }
}
