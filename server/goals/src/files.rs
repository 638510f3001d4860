//! Goals from files and from the command line's choices: a 16-bit grey PNG in mm, a JSON grid,
//! text in a font, or a Gaussian pile; none of them means the pile task's pile.

use std::path::{Path, PathBuf};

use anyhow::Context as _;
use scoopnet_world::{Goal, HeightMap, SimConfig, TrayGrid};

use crate::holdable::{Holdable, holdable};
use crate::region::{RegionChoice, shape_goal};
use crate::remainder::Remainder;
use crate::shapes::{
    GlyphSpec, GoalError, GoalGrid, LIBRE_BASKERVILLE_BOLD, PileSpec, glyph_goal, pile_goal,
    validate_goal,
};

/// Where a goal comes from (what `plan --goal/--glyph/--pile` and `eval` choose between).
/// Each is a *shape*; [`GoalSource::resolve`] completes it with a [`Remainder`] rule so that
/// the goal holds the tray's media.
#[derive(Debug, Clone, Default, PartialEq)]
pub enum GoalSource {
    /// A goal file: `.png` (16-bit grey, mm) or `.json` (a [`GoalGrid`]).
    File(PathBuf),
    /// Text over the empty half (the paper's G task's placement), in `font` or Libre
    /// Baskerville Bold.
    Glyph { text: String, font: Option<PathBuf> },
    /// A Gaussian pile.
    Pile(PileSpec),
    /// The pile task's pile.
    #[default]
    PaperPile,
}

impl GoalSource {
    /// The goal's short name (for reports and file names) and its shape, checked against the
    /// tray.
    pub fn shape(&self, config: &SimConfig) -> anyhow::Result<(String, HeightMap)> {
        match self {
            GoalSource::File(path) => {
                let name = path
                    .file_stem()
                    .map_or("goal".into(), |s| s.to_string_lossy().into_owned());
                Ok((name, load_goal_file(path, config)?))
            }
            GoalSource::Glyph { text, font } => {
                let font = match font {
                    Some(path) => std::fs::read(path)
                        .with_context(|| format!("--font: reading {}", path.display()))?,
                    None => LIBRE_BASKERVILLE_BOLD.to_vec(),
                };
                let spec = GlyphSpec {
                    text: text.clone(),
                    ..GlyphSpec::paper_g(config)
                };
                let goal = glyph_goal(config, &spec, &font).context("--glyph")?;
                Ok((format!("glyph-{text}"), goal))
            }
            GoalSource::Pile(spec) => {
                spec.validate(config).context("--pile")?;
                Ok(("pile".into(), pile_goal(config, spec)))
            }
            GoalSource::PaperPile => Ok((
                "pile".into(),
                pile_goal(config, &PileSpec::paper_default(config)),
            )),
        }
    }

    /// The goal made from this source by `options`: its shape completed by the remainder
    /// rule, judged on its region, and its nearest holdable shape ([`holdable`]).
    pub fn resolve(
        &self,
        config: &SimConfig,
        options: &GoalOptions,
    ) -> anyhow::Result<ResolvedGoal> {
        let (name, shape) = self.shape(config)?;
        // A goal file's own region, unless another was asked for.
        let region = match (&options.region, self) {
            (RegionChoice::Auto, GoalSource::File(path)) => {
                file_region(path)?.map_or(RegionChoice::Auto, RegionChoice::Cells)
            }
            (choice, _) => choice.clone(),
        };
        let drawn = shape_goal(config, &shape, options.remainder, &region)
            .with_context(|| format!("goal {name:?} with {}", options.remainder.describe()))?;
        Ok(ResolvedGoal::new(config, name, drawn, options.target))
    }
}

/// Which goal the planner is given: the drawn one, or its nearest holdable shape.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash)]
pub enum Target {
    /// The nearest shape the media can hold at the same volume ([`holdable`]); the drawn
    /// goal itself when it is already holdable. The default.
    #[default]
    Holdable,
    /// The goal as drawn, however steep.
    Drawn,
}

impl Target {
    pub const ALL: [Target; 2] = [Target::Holdable, Target::Drawn];

    pub fn name(self) -> &'static str {
        match self {
            Target::Holdable => "holdable",
            Target::Drawn => "drawn",
        }
    }
}

impl std::fmt::Display for Target {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Target {
    type Err = GoalError;

    fn from_str(text: &str) -> Result<Self, GoalError> {
        Target::ALL
            .into_iter()
            .find(|t| t.name() == text.trim())
            .ok_or_else(|| GoalError {
                field: "target",
                reason: format!("{text:?} is not one of holdable, drawn"),
            })
    }
}

/// How a shape becomes a goal.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct GoalOptions {
    /// Where the media the shape does not hold goes.
    pub remainder: Remainder,
    /// Where the goal is judged.
    pub region: RegionChoice,
    /// Whether the planner gets the drawn goal or its holdable shape.
    pub target: Target,
}

/// A goal as drawn, its nearest holdable shape, and which of the two the planner is given.
#[derive(Debug, Clone, PartialEq)]
pub struct ResolvedGoal {
    /// The goal's short name (for reports and file names).
    pub name: String,
    /// The goal as drawn (completed, with its region).
    pub drawn: Goal,
    /// Its nearest holdable shape and how far that is from the drawing.
    pub holdable: Holdable,
    pub target: Target,
    /// The region in words (`the right half`).
    pub region_description: String,
}

impl ResolvedGoal {
    pub fn new(config: &SimConfig, name: String, drawn: Goal, target: Target) -> Self {
        let holdable = holdable(config, &drawn);
        let region_description = drawn.region.describe(&TrayGrid::new(&config.tray));
        Self {
            name,
            drawn,
            holdable,
            target,
            region_description,
        }
    }

    /// What the planner is given.
    pub fn goal(&self) -> &Goal {
        match self.target {
            Target::Holdable => &self.holdable.goal,
            Target::Drawn => &self.drawn,
        }
    }

    pub fn into_goal(self) -> Goal {
        match self.target {
            Target::Holdable => self.holdable.goal,
            Target::Drawn => self.drawn,
        }
    }
}

/// The pile task: the paper's Gaussian pile (1,000 cm³, σ = 6 cm) centred on the empty half,
/// judged on that half, the rest of the tray's media levelled over the source half. The pile
/// stands within the angle of repose, so its holdable shape is itself.
pub fn pile_task(config: &SimConfig) -> ResolvedGoal {
    let pile = pile_goal(config, &PileSpec::paper_default(config));
    let drawn = shape_goal(config, &pile, Remainder::SourceHalf, &RegionChoice::Auto)
        .expect("the paper's pile fits any valid tray with room for its media");
    ResolvedGoal::new(config, "pile".into(), drawn, Target::Holdable)
}

/// The pile task's goal ([`pile_task`]).
pub fn pile_task_goal(config: &SimConfig) -> Goal {
    pile_task(config).into_goal()
}

/// The letter-G task: the paper's G in Libre Baskerville Bold, upright on the empty half
/// (1,000 cm³) and judged there, the rest of the media levelled over the source half. Its
/// strokes stand far steeper than beans can, so the planner is given the holdable G; the
/// drawn G and its distance (the floor) stay beside it.
pub fn g_task(config: &SimConfig) -> Result<ResolvedGoal, GoalError> {
    let g = glyph_goal(config, &GlyphSpec::paper_g(config), LIBRE_BASKERVILLE_BOLD)?;
    let drawn = shape_goal(config, &g, Remainder::SourceHalf, &RegionChoice::Auto)?;
    Ok(ResolvedGoal::new(
        config,
        "G".into(),
        drawn,
        Target::Holdable,
    ))
}

/// The letter-G task's goal: the holdable G ([`g_task`]).
pub fn g_task_goal(config: &SimConfig) -> Result<Goal, GoalError> {
    Ok(g_task(config)?.into_goal())
}

/// The region a JSON goal file carries (PNG files carry none).
fn file_region(path: &Path) -> anyhow::Result<Option<scoopnet_world::Region>> {
    let is_json = path
        .extension()
        .is_some_and(|e| e.to_string_lossy().eq_ignore_ascii_case("json"));
    if !is_json {
        return Ok(None);
    }
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let grid: GoalGrid = serde_json::from_str(&text)
        .with_context(|| format!("--goal {}: not a goal grid", path.display()))?;
    Ok(grid.region)
}

/// A goal file, by extension: `.png` or `.json`.
pub fn load_goal_file(path: &Path, config: &SimConfig) -> anyhow::Result<HeightMap> {
    let extension = path
        .extension()
        .map(|e| e.to_string_lossy().to_lowercase())
        .unwrap_or_default();
    let map = match extension.as_str() {
        "png" => load_height_map_mm(path, config.tray.cell_cm as f32)?,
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

/// Writes an 8- or 16-bit PNG (`data` row-major, big-endian samples for 16-bit).
pub fn write_png(
    path: &Path,
    width: u32,
    height: u32,
    colour: png::ColorType,
    depth: png::BitDepth,
    data: &[u8],
) -> anyhow::Result<()> {
    let file =
        std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
    let mut encoder = png::Encoder::new(std::io::BufWriter::new(file), width, height);
    encoder.set_color(colour);
    encoder.set_depth(depth);
    let mut writer = encoder
        .write_header()
        .with_context(|| format!("writing {}", path.display()))?;
    writer
        .write_image_data(data)
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

/// A height-map as a 16-bit grey PNG, one pixel per cell, values in whole mm, row 0 at y = 0
/// (the grid's own order, so the file is data rather than a picture).
pub fn save_height_map_mm(map: &HeightMap, path: &Path) -> anyhow::Result<()> {
    let bytes: Vec<u8> = map
        .heights_mm()
        .iter()
        .flat_map(|h| (h.round().clamp(0.0, 65535.0) as u16).to_be_bytes())
        .collect();
    write_png(
        path,
        map.width() as u32,
        map.height() as u32,
        png::ColorType::Grayscale,
        png::BitDepth::Sixteen,
        &bytes,
    )
}

/// Reads a grey PNG (16- or 8-bit, one pixel per cell, values in mm, row 0 at y = 0) as a
/// height-map with `cell_cm` cells: the format [`save_height_map_mm`] writes.
pub fn load_height_map_mm(path: &Path, cell_cm: f32) -> anyhow::Result<HeightMap> {
    let file = std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let mut decoder = png::Decoder::new(std::io::BufReader::new(file));
    decoder.set_transformations(png::Transformations::IDENTITY);
    let mut reader = decoder
        .read_info()
        .with_context(|| format!("{}: not a PNG", path.display()))?;
    let info = reader.info();
    let (width, height, colour, depth) = (
        info.width as usize,
        info.height as usize,
        info.color_type,
        info.bit_depth,
    );
    anyhow::ensure!(
        colour == png::ColorType::Grayscale,
        "{}: expected a greyscale PNG (heights in mm), got {colour:?}",
        path.display()
    );
    anyhow::ensure!(
        width * height <= 1 << 20,
        "{}: {width} x {height} is far larger than any tray grid",
        path.display()
    );
    let mut buffer = vec![0u8; reader.output_buffer_size().context("PNG too large")?];
    let frame = reader
        .next_frame(&mut buffer)
        .with_context(|| format!("{}: truncated or corrupt PNG", path.display()))?;
    let bytes = &buffer[..frame.buffer_size()];
    let heights: Vec<f32> = match depth {
        png::BitDepth::Sixteen => bytes
            .chunks_exact(2)
            .map(|b| f32::from(u16::from_be_bytes([b[0], b[1]])))
            .collect(),
        png::BitDepth::Eight => bytes.iter().map(|&b| f32::from(b)).collect(),
        other => anyhow::bail!(
            "{}: expected 8- or 16-bit grey, got {other:?}",
            path.display()
        ),
    };
    HeightMap::from_vec(width, height, cell_cm, heights).with_context(|| {
        format!(
            "{}: pixel count does not match {width} x {height}",
            path.display()
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn png_and_json_goals_load_and_bad_ones_name_the_file_and_field() {
        let config = SimConfig::default();
        let dir = std::env::temp_dir().join(format!("scoopnet-goals-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let pile = pile_task_goal(&config).map;
        let png = dir.join("pile.png");
        save_height_map_mm(&pile, &png).unwrap();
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
        save_height_map_mm(&HeightMap::zeros(8, 8, 1.0), &small).unwrap();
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
        let args = GoalSource::Glyph {
            text: "G".into(),
            font: None,
        };
        let (name, g) = args.shape(&config).unwrap();
        assert_eq!(name, "glyph-G");
        assert!((g.volume_cm3() - 1000.0).abs() < 1.0);
        let options = |remainder| GoalOptions {
            remainder,
            ..GoalOptions::default()
        };
        let resolved = args
            .resolve(&config, &options(Remainder::SourceHalf))
            .unwrap();
        let completed = &resolved.goal().map;
        let media = config.media.initial_volume_cm3();
        assert!((completed.volume_cm3() - media).abs() < 1.0);
        assert_eq!(resolved.goal(), &g_task_goal(&config).unwrap());
        // The G is steep: the planner gets its holdable shape unless told otherwise.
        assert!(resolved.holdable.distance_mm > 1.0);
        let drawn = GoalSource::Glyph {
            text: "G".into(),
            font: None,
        }
        .resolve(
            &config,
            &GoalOptions {
                target: Target::Drawn,
                ..options(Remainder::SourceHalf)
            },
        )
        .unwrap();
        assert_eq!(drawn.goal(), &drawn.drawn);
        let args = GoalSource::Pile("20,10,4,300".parse().unwrap());
        let p = args
            .resolve(&config, &options(Remainder::None))
            .unwrap()
            .into_goal()
            .map;
        assert!((p.volume_cm3() - 300.0).abs() < 0.5);
        assert!(p.get(20, 10) > p.get(28, 10));
        // A pile on the source half sits on the levelled remainder.
        let on_source = args
            .resolve(&config, &options(Remainder::SourceHalf))
            .unwrap()
            .into_goal()
            .map;
        assert!((on_source.volume_cm3() - media).abs() < 1.0);
        assert!(on_source.get(20, 10) > on_source.get(28, 10));
        assert!(on_source.get(28, 40) > 20.0);
    }
}
