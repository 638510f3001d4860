//! Line charts as SVG, styled like the paper's Figure 5: one line per model, a shaded band
//! of ±1 standard deviation, a legend, labelled axes. Plain SVG, so the files open in any
//! browser and diff as text.

use std::fmt::Write as _;

/// One line: points `(x, mean, std)`.
#[derive(Debug, Clone)]
pub struct Series {
    pub name: String,
    pub colour: &'static str,
    pub points: Vec<(f64, f64, f64)>,
    /// Dashed (for references such as the oracle or random actions).
    pub dashed: bool,
}

#[derive(Debug, Clone)]
pub struct Chart {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub series: Vec<Series>,
}

/// The colour each model keeps in every chart.
pub fn model_colour(model: &str) -> &'static str {
    match model {
        "heuristic" => "#1f77b4",
        "single" => "#ff7f0e",
        "scoop-dump" => "#2ca02c",
        "value" => "#d62728",
        "oracle" => "#7f7f7f",
        "calibrated" => "#8c564b",
        "oracle-2cm" => "#c7c7c7",
        "random" => "#bcbd22",
        _ => "#9467bd",
    }
}

/// A tick step of 1, 2 or 5 × 10^k giving about `target` ticks over `span`.
fn tick_step(span: f64, target: f64) -> f64 {
    let raw = (span / target).max(1e-9);
    let magnitude = 10f64.powf(raw.log10().floor());
    let n = raw / magnitude;
    let nice = if n <= 1.0 {
        1.0
    } else if n <= 2.0 {
        2.0
    } else if n <= 5.0 {
        5.0
    } else {
        10.0
    };
    nice * magnitude
}

fn escape(text: &str) -> String {
    text.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

impl Chart {
    /// The chart as a standalone SVG document, 640 × 420.
    pub fn to_svg(&self) -> String {
        let (width, height) = (640.0, 420.0);
        let (left, right, top, bottom) = (64.0, 150.0, 36.0, 52.0);
        let (pw, ph) = (width - left - right, height - top - bottom);
        let points = self.series.iter().flat_map(|s| s.points.iter());
        let (mut x0, mut x1, mut y1) = (f64::INFINITY, f64::NEG_INFINITY, 0.0f64);
        for &(x, m, s) in points {
            x0 = x0.min(x);
            x1 = x1.max(x);
            y1 = y1.max(m + s);
        }
        if !x0.is_finite() {
            (x0, x1) = (0.0, 1.0);
        }
        if x1 <= x0 {
            x1 = x0 + 1.0;
        }
        let y_step = tick_step(y1.max(1e-3), 6.0);
        let y1 = (y1 / y_step).ceil().max(1.0) * y_step;
        let sx = |x: f64| left + (x - x0) / (x1 - x0) * pw;
        let sy = |y: f64| top + ph - (y.clamp(0.0, y1) / y1) * ph;
        let mut svg = String::new();
        let _ = write!(
            svg,
            r#"<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" viewBox="0 0 {width} {height}" font-family="Helvetica, Arial, sans-serif" font-size="12">
<rect width="100%" height="100%" fill="white"/>
<text x="{}" y="22" text-anchor="middle" font-size="15">{}</text>
"#,
            left + pw / 2.0,
            escape(&self.title)
        );
        // Grid and ticks.
        let mut y = 0.0;
        while y <= y1 + 1e-9 {
            let py = sy(y);
            let _ = writeln!(
                svg,
                r##"<line x1="{left}" x2="{}" y1="{py:.1}" y2="{py:.1}" stroke="#e5e5e5"/><text x="{}" y="{:.1}" text-anchor="end">{}</text>"##,
                left + pw,
                left - 6.0,
                py + 4.0,
                trim(y)
            );
            y += y_step;
        }
        let x_step = tick_step(x1 - x0, 8.0);
        let mut x = (x0 / x_step).ceil() * x_step;
        while x <= x1 + 1e-9 {
            let px = sx(x);
            let _ = writeln!(
                svg,
                r##"<line x1="{px:.1}" x2="{px:.1}" y1="{top}" y2="{}" stroke="#f0f0f0"/><text x="{px:.1}" y="{}" text-anchor="middle">{}</text>"##,
                top + ph,
                top + ph + 16.0,
                trim(x)
            );
            x += x_step;
        }
        let _ = writeln!(
            svg,
            r##"<rect x="{left}" y="{top}" width="{pw}" height="{ph}" fill="none" stroke="#333"/>
<text x="{}" y="{}" text-anchor="middle">{}</text>
<text transform="translate(18 {}) rotate(-90)" text-anchor="middle">{}</text>"##,
            left + pw / 2.0,
            height - 12.0,
            escape(&self.x_label),
            top + ph / 2.0,
            escape(&self.y_label)
        );
        for s in &self.series {
            if s.points.is_empty() {
                continue;
            }
            // The ±1 σ band: upper edge forward, lower edge back.
            if s.points.iter().any(|p| p.2 > 0.0) {
                let mut d = String::new();
                for (k, &(x, m, sd)) in s.points.iter().enumerate() {
                    let _ = write!(
                        d,
                        "{}{:.1},{:.1} ",
                        if k == 0 { "M" } else { "L" },
                        sx(x),
                        sy(m + sd)
                    );
                }
                for &(x, m, sd) in s.points.iter().rev() {
                    let _ = write!(d, "L{:.1},{:.1} ", sx(x), sy(m - sd));
                }
                let _ = writeln!(
                    svg,
                    r#"<path d="{d}Z" fill="{}" fill-opacity="0.15" stroke="none"/>"#,
                    s.colour
                );
            }
            let line: String = s
                .points
                .iter()
                .map(|&(x, m, _)| format!("{:.1},{:.1}", sx(x), sy(m)))
                .collect::<Vec<_>>()
                .join(" ");
            let dash = if s.dashed {
                r#" stroke-dasharray="6 4""#
            } else {
                ""
            };
            let _ = writeln!(
                svg,
                r#"<polyline points="{line}" fill="none" stroke="{}" stroke-width="2"{dash}/>"#,
                s.colour
            );
            if s.points.len() <= 12 {
                for &(x, m, _) in &s.points {
                    let _ = writeln!(
                        svg,
                        r#"<circle cx="{:.1}" cy="{:.1}" r="3" fill="{}"/>"#,
                        sx(x),
                        sy(m),
                        s.colour
                    );
                }
            }
        }
        for (k, s) in self.series.iter().enumerate() {
            let ly = top + 10.0 + k as f64 * 20.0;
            let lx = left + pw + 14.0;
            let dash = if s.dashed {
                r#" stroke-dasharray="6 4""#
            } else {
                ""
            };
            let _ = writeln!(
                svg,
                r#"<line x1="{lx}" x2="{}" y1="{ly}" y2="{ly}" stroke="{}" stroke-width="2"{dash}/><text x="{}" y="{}">{}</text>"#,
                lx + 22.0,
                s.colour,
                lx + 28.0,
                ly + 4.0,
                escape(&s.name)
            );
        }
        svg.push_str("</svg>\n");
        svg
    }
}

/// A tick label without trailing zeros.
fn trim(v: f64) -> String {
    let text = format!("{v:.3}");
    text.trim_end_matches('0').trim_end_matches('.').to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn charts_draw_every_series_and_escape_labels() {
        let chart = Chart {
            title: "error <mm>".into(),
            x_label: "actions".into(),
            y_label: "L1 (mm)".into(),
            series: vec![
                Series {
                    name: "heuristic".into(),
                    colour: model_colour("heuristic"),
                    points: vec![(0.0, 19.0, 0.5), (1.0, 18.0, 0.4), (2.0, 17.5, 0.3)],
                    dashed: false,
                },
                Series {
                    name: "oracle".into(),
                    colour: model_colour("oracle"),
                    points: vec![(0.0, 19.0, 0.0), (2.0, 10.0, 0.0)],
                    dashed: true,
                },
            ],
        };
        let svg = chart.to_svg();
        assert!(svg.starts_with("<svg") && svg.ends_with("</svg>\n"));
        assert_eq!(svg.matches("<polyline").count(), 2);
        assert_eq!(
            svg.matches("fill-opacity").count(),
            1,
            "only the line with a spread gets a band"
        );
        assert!(svg.contains("error &lt;mm&gt;"));
        assert!(svg.contains(">heuristic<") && svg.contains(">oracle<"));
        assert_eq!(tick_step(19.5, 6.0), 5.0);
        assert_eq!(trim(2.50), "2.5");
    }
}
