//! Goals from the command line: `--goal FILE` (a 16-bit grey PNG in mm, or a JSON grid),
//! `--glyph TEXT [--font FILE]`, or `--pile x,y,sigma,volume`; none of them means the pile
//! task's pile.

use std::path::{Path, PathBuf};

use anyhow::Context as _;
use scoopnet_planner::{GlyphSpec, GoalGrid, PileSpec, glyph_goal, pile_goal, validate_goal};
use scoopnet_world::{HeightMap, SimConfig};

/// The goal options shared by `plan` and `eval`.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct GoalArgs {
    /// A goal height-map: a 16-bit greyscale PNG (one pixel per 1 cm cell, row 0 at y = 0,
    /// values in mm) or a JSON grid {"width","height","cell_cm","heights_mm":[row-major]}.
    #[arg(long, value_name = "FILE", group = "goal_source")]
    pub goal: Option<PathBuf>,
    /// Text as the goal, e.g. G: its ink over the empty half, 1000 cm³ of media, in Libre
    /// Baskerville Bold unless --font is given.
    #[arg(long, value_name = "TEXT", group = "goal_source")]
    pub glyph: Option<String>,
    /// A TrueType/OpenType font for --glyph.
    #[arg(long, value_name = "FILE", requires = "glyph")]
    pub font: Option<PathBuf>,
    /// A Gaussian pile: centre x,y (cm, tray frame), sigma (cm), volume (cm³),
    /// e.g. 48,24,6,1000.
    #[arg(long, value_name = "X,Y,SIGMA,VOLUME", group = "goal_source")]
    pub pile: Option<PileSpec>,
}

impl GoalArgs {
    /// Whether any goal option was given.
    pub fn is_set(&self) -> bool {
        self.goal.is_some() || self.glyph.is_some() || self.pile.is_some()
    }

    /// The goal's short name (for reports and file names) and its height-map, checked
    /// against the tray.
    pub fn resolve(&self, config: &SimConfig) -> anyhow::Result<(String, HeightMap)> {
        if let Some(path) = &self.goal {
            let name = path
                .file_stem()
                .map_or("goal".into(), |s| s.to_string_lossy().into_owned());
            return Ok((name, load_goal_file(path, config)?));
        }
        if let Some(text) = &self.glyph {
            let font = match &self.font {
                Some(path) => std::fs::read(path)
                    .with_context(|| format!("--font: reading {}", path.display()))?,
                None => scoopnet_planner::LIBRE_BASKERVILLE_BOLD.to_vec(),
            };
            let spec = GlyphSpec {
                text: text.clone(),
                ..GlyphSpec::paper_g(config)
            };
            let goal = glyph_goal(config, &spec, &font).context("--glyph")?;
            return Ok((format!("glyph-{text}"), goal));
        }
        let spec = self
            .pile
            .clone()
            .unwrap_or_else(|| PileSpec::paper_default(config));
        spec.validate(config).context("--pile")?;
        Ok(("pile".into(), pile_goal(config, &spec)))
    }
}

/// A goal file, by extension: `.png` or `.json`.
pub fn load_goal_file(path: &Path, config: &SimConfig) -> anyhow::Result<HeightMap> {
    let extension = path
        .extension()
        .map(|e| e.to_string_lossy().to_lowercase())
        .unwrap_or_default();
    let map = match extension.as_str() {
        "png" => crate::images::load_height_map_mm(path, config.tray.cell_cm as f32)?,
        "json" => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading {}", path.display()))?;
            return GoalGrid::parse(&text, config)
                .with_context(|| format!("--goal {}", path.display()));
        }
        other => anyhow::bail!(
            "--goal {}: unknown goal format {other:?} (expected .png or .json)",
            path.display()
        ),
    };
    validate_goal(config, &map).with_context(|| format!("--goal {}", path.display()))?;
    Ok(map)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn png_and_json_goals_load_and_bad_ones_name_the_file_and_field() {
        let config = SimConfig::default();
        let dir = std::env::temp_dir().join(format!("scoopnet-goals-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let (_, pile) = GoalArgs::default().resolve(&config).unwrap();
        let png = dir.join("pile.png");
        crate::images::save_height_map_mm(&pile, &png).unwrap();
        let loaded = load_goal_file(&png, &config).unwrap();
        // Whole millimetres: within half a millimetre everywhere.
        assert!(
            loaded
                .heights_mm()
                .iter()
                .zip(pile.heights_mm())
                .all(|(a, b)| (a - b).abs() <= 0.5)
        );
        let json = dir.join("pile.json");
        std::fs::write(
            &json,
            serde_json::to_string(&GoalGrid::from_map(&pile)).unwrap(),
        )
        .unwrap();
        assert_eq!(load_goal_file(&json, &config).unwrap(), pile);

        let small = dir.join("small.png");
        crate::images::save_height_map_mm(&HeightMap::zeros(8, 8, 1.0), &small).unwrap();
        let e = format!("{:#}", load_goal_file(&small, &config).unwrap_err());
        assert!(e.contains("small.png") && e.contains("goal.shape"), "{e}");
        let truncated = dir.join("truncated.png");
        let bytes = std::fs::read(&png).unwrap();
        std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
        let e = format!("{:#}", load_goal_file(&truncated, &config).unwrap_err());
        assert!(e.contains("truncated.png"), "{e}");
        let e = format!(
            "{:#}",
            load_goal_file(&dir.join("x.tiff"), &config).unwrap_err()
        );
        assert!(e.contains("unknown goal format"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn glyph_and_pile_options_make_goals() {
        let config = SimConfig::default();
        let args = GoalArgs {
            glyph: Some("G".into()),
            ..GoalArgs::default()
        };
        let (name, g) = args.resolve(&config).unwrap();
        assert_eq!(name, "glyph-G");
        assert!((g.volume_cm3() - 1000.0).abs() < 1.0);
        let args = GoalArgs {
            pile: Some("20,10,4,300".parse().unwrap()),
            ..GoalArgs::default()
        };
        let (_, p) = args.resolve(&config).unwrap();
        assert!((p.volume_cm3() - 300.0).abs() < 0.5);
        assert!(p.get(20, 10) > p.get(28, 10));
    }
}
