//! Goals from files and from the command line's choices: a 16-bit grey PNG in mm, a JSON grid,
//! text in a font, or a Gaussian pile; none of them means the pile task's pile.

use std::path::{Path, PathBuf};

use anyhow::Context as _;
use scoopnet_world::{HeightMap, SimConfig};

use crate::remainder::{Remainder, complete_goal};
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

    /// The goal's short name and the goal: its shape completed by `remainder`
    /// ([`complete_goal`]).
    pub fn resolve(
        &self,
        config: &SimConfig,
        remainder: Remainder,
    ) -> anyhow::Result<(String, HeightMap)> {
        let (name, shape) = self.shape(config)?;
        let goal = complete_goal(config, &shape, remainder)
            .with_context(|| format!("goal {name:?} with {}", remainder.describe()))?;
        Ok((name, goal))
    }
}

/// The pile task's goal: the paper's Gaussian pile (1,000 cm³, σ = 6 cm) centred on the
/// empty half, and the rest of the tray's media levelled over the source half.
pub fn pile_task_goal(config: &SimConfig) -> HeightMap {
    let pile = pile_goal(config, &PileSpec::paper_default(config));
    complete_goal(config, &pile, Remainder::SourceHalf)
        .expect("the paper's pile fits any valid tray with room for its media")
}

/// The letter-G task's goal: the paper's G in Libre Baskerville Bold, upright on the empty
/// half (1,000 cm³), and the rest of the media levelled over the source half.
pub fn g_task_goal(config: &SimConfig) -> Result<HeightMap, GoalError> {
    let g = glyph_goal(config, &GlyphSpec::paper_g(config), LIBRE_BASKERVILLE_BOLD)?;
    complete_goal(config, &g, Remainder::SourceHalf)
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
        let pile = pile_task_goal(&config);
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
        let (_, completed) = args.resolve(&config, Remainder::SourceHalf).unwrap();
        let media = config.media.initial_volume_cm3();
        assert!((completed.volume_cm3() - media).abs() < 1.0);
        assert!((completed.volume_cm3() - g_task_goal(&config).unwrap().volume_cm3()).abs() < 1e-3);
        let args = GoalSource::Pile("20,10,4,300".parse().unwrap());
        let (_, p) = args.resolve(&config, Remainder::None).unwrap();
        assert!((p.volume_cm3() - 300.0).abs() < 0.5);
        assert!(p.get(20, 10) > p.get(28, 10));
        // A pile on the source half sits on the levelled remainder.
        let (_, on_source) = args.resolve(&config, Remainder::SourceHalf).unwrap();
        assert!((on_source.volume_cm3() - media).abs() < 1.0);
        assert!(on_source.get(20, 10) > on_source.get(28, 10));
        assert!(on_source.get(28, 40) > 20.0);
    }
}
