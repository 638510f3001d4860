//! The training curves of an experiment's nets, from each net's `losses.csv`: the validation
//! loss and, with selection by planning ([`crate::train::PlanningCheck`]), the planning check's
//! score at every validation, as two SVG charts and a report section that says which weights
//! each net kept and where its lowest loss was.

use std::path::Path;

use anyhow::Context as _;

use super::plot::{Chart, Series, model_colour};

/// The nets an experiment trains, by folder under `nets/`.
const NETS: [&str; 4] = ["phase1-scoop-dump", "scoop-dump", "single", "value"];

/// One validation: its step, the validation loss and the planning check's score (mm).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Validation {
    pub step: usize,
    pub loss: f64,
    pub planning_mm: Option<f64>,
}

/// The validations of training on recorded transitions in a `losses.csv` (pre-training's are
/// left out: selection never looks at them).
pub fn read(csv: &str) -> Vec<Validation> {
    csv.lines()
        .skip(1)
        .filter_map(|line| {
            let f: Vec<&str> = line.split(',').collect();
            if f.first() != Some(&"train") {
                return None;
            }
            Some(Validation {
                step: f.get(1)?.parse().ok()?,
                loss: f.get(3)?.parse().ok()?,
                planning_mm: f.get(4).and_then(|p| p.parse().ok()),
            })
        })
        .collect()
}

/// Writes `training-loss.svg` and `training-planning.svg` into `eval` and puts the
/// "Training curves" section into `eval/report.md` (replacing an earlier one).
pub fn write(nets: &Path, eval: &Path) -> anyhow::Result<()> {
    let mut curves = Vec::new();
    for net in NETS {
        let path = nets.join(net).join("losses.csv");
        if let Ok(text) = std::fs::read_to_string(&path) {
            curves.push((net, read(&text)));
        }
    }
    let colour = |net: &str| model_colour(net.trim_start_matches("phase1-"));
    let chart = |title: &str, y: &str, value: &dyn Fn(&Validation) -> Option<f64>| Chart {
        title: title.into(),
        x_label: "training step".into(),
        y_label: y.into(),
        series: curves
            .iter()
            .map(|(net, v)| Series {
                name: (*net).into(),
                colour: colour(net),
                dashed: net.starts_with("phase1-"),
                points: v
                    .iter()
                    .filter_map(|v| Some((v.step as f64, value(v)?, 0.0)))
                    .collect(),
            })
            .filter(|s| !s.points.is_empty())
            .collect(),
    };
    std::fs::create_dir_all(eval).with_context(|| format!("creating {}", eval.display()))?;
    std::fs::write(
        eval.join("training-loss.svg"),
        chart("Validation loss (L2)", "validation loss", &|v| Some(v.loss)).to_svg(),
    )?;
    let planning = chart(
        "Selection by planning: the check's final region error",
        "planning check (mm)",
        &|v| v.planning_mm,
    );
    let planned = !planning.series.is_empty();
    if planned {
        std::fs::write(eval.join("training-planning.svg"), planning.to_svg())?;
    }
    let report = eval.join("report.md");
    let md = std::fs::read_to_string(&report).unwrap_or_default();
    std::fs::write(&report, with_section(&md, &section(&curves, planned)))
        .with_context(|| format!("writing {}", report.display()))?;
    Ok(())
}

const HEADER: &str = "\n## Training curves\n";

/// `md` with its training-curves section replaced by `section` (placed before the seed study's
/// section, or at the end).
fn with_section(md: &str, section: &str) -> String {
    let mut md = md.to_owned();
    if let Some(at) = md.find(HEADER) {
        let rest = &md[at + HEADER.len()..];
        let end = rest
            .find("\n## ")
            .map_or(md.len(), |k| at + HEADER.len() + k);
        md.replace_range(at..end, "");
    }
    let at = md.find("\n## Training seeds\n").unwrap_or(md.len());
    md.insert_str(at, section);
    md
}

fn section(curves: &[(&str, Vec<Validation>)], planned: bool) -> String {
    let mut md = String::from(HEADER);
    md.push_str("\n![validation loss](training-loss.svg)\n");
    if !planned {
        md.push_str("\nEach net kept the weights of its lowest validation loss.\n");
        return md;
    }
    md.push_str(
        "\n![planning check](training-planning.svg)\n\nEach net kept the weights that planned \
         best in the check (short episodes toward random operator goals on fresh beds, from a \
         seed no collection or evaluation uses), not those of its lowest loss:\n\n| net | kept: \
         step, check (mm), loss | lowest loss: step, check (mm), loss | check, first → best \
         (mm) |\n| --- | --- | --- | --- |\n",
    );
    for (net, v) in curves {
        let scored: Vec<&Validation> = v.iter().filter(|v| v.planning_mm.is_some()).collect();
        let (Some(kept), Some(lowest), Some(first)) = (
            scored
                .iter()
                .min_by(|a, b| a.planning_mm.total_cmp(&b.planning_mm)),
            scored.iter().min_by(|a, b| a.loss.total_cmp(&b.loss)),
            scored.first(),
        ) else {
            continue;
        };
        let cell = |v: &Validation| {
            format!(
                "{}, {:.2}, {:.5}",
                v.step,
                v.planning_mm.unwrap_or(f64::NAN),
                v.loss
            )
        };
        md.push_str(&format!(
            "| {net} | {} | {} | {:.2} → {:.2} |\n",
            cell(kept),
            cell(lowest),
            first.planning_mm.unwrap_or(f64::NAN),
            kept.planning_mm.unwrap_or(f64::NAN)
        ));
    }
    md
}

trait TotalCmpOption {
    fn total_cmp(&self, other: &Self) -> std::cmp::Ordering;
}

impl TotalCmpOption for Option<f64> {
    fn total_cmp(&self, other: &Self) -> std::cmp::Ordering {
        self.unwrap_or(f64::INFINITY)
            .total_cmp(&other.unwrap_or(f64::INFINITY))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_curves_name_the_kept_step_and_the_lowest_loss_and_the_section_is_replaced() {
        let csv = "phase,step,train_loss,validation_loss,planning_mm\n\
                   pretrain,2,0.1,0.05,\n\
                   train,4,0.1,0.04,7.5\n\
                   train,5,0.1,,\n\
                   train,6,0.1,0.03,7.1\n\
                   train,8,0.1,0.02,7.3\n";
        let v = read(csv);
        assert_eq!(v.len(), 3);
        assert_eq!(v[1].planning_mm, Some(7.1));
        let s = section(&[("single", v)], true);
        assert!(
            s.contains("| single | 6, 7.10, 0.03000 | 8, 7.30, 0.02000 | 7.50 → 7.10 |"),
            "{s}"
        );
        let md = "# r\n\n## (b) The pile task\nx\n\n## Training seeds\ny\n";
        let once = with_section(md, &s);
        assert!(once.find(HEADER).unwrap() < once.find("## Training seeds").unwrap());
        let twice = with_section(&once, &s);
        assert_eq!(once, twice, "replaced, not added again");
        let old = "# r\n\n## (b) The pile task\nx\n";
        assert!(with_section(old, &s).ends_with(&s));
    }
}
