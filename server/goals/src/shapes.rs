//! Goal shapes: Gaussian piles, glyphs, drawn grids, and their validation.

use scoopnet_world::{Goal, HeightMap, Region, SimConfig, TrayGrid};
use serde::{Deserialize, Serialize};

/// A Gaussian pile goal.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PileSpec {
    /// Centre, tray frame, cm.
    pub x_cm: f64,
    pub y_cm: f64,
    /// Spread, cm.
    pub sigma_cm: f64,
    /// Volume of media in the pile, cm³.
    pub volume_cm3: f64,
}

impl PileSpec {
    /// The pile task's default: centred on the empty half, σ = 6 cm, 1000 cm³ (about a fifth of
    /// the media; 44 mm high, its flanks below the angle of repose).
    pub fn paper_default(config: &SimConfig) -> Self {
        let grid = TrayGrid::new(&config.tray);
        let (lo, hi) = grid.x_range_cm(config.media.initial_half.other());
        Self {
            x_cm: (lo + hi) / 2.0,
            y_cm: config.tray.width_y_cm / 2.0,
            sigma_cm: 6.0,
            volume_cm3: 1000.0,
        }
    }
}

/// The pile task's goal (paper §5.3): a Gaussian pile on the empty half and no media anywhere
/// else, so every bean scooped off the full half and every bean poured into the pile brings
/// the tray closer.
pub fn pile_goal(config: &SimConfig, pile: &PileSpec) -> HeightMap {
    let grid = TrayGrid::new(&config.tray);
    let c = grid.cell_cm;
    let mut goal = HeightMap::zeros(grid.nx, grid.ny, c as f32);
    // The pile stays on the half its centre is on.
    let pile_half = grid.half_of_x(pile.x_cm);
    let mut weights = vec![0.0f64; grid.len()];
    let mut total = 0.0;
    for j in 0..grid.ny {
        for i in 0..grid.nx {
            if grid.half_of_column(i) != pile_half {
                continue;
            }
            let (dx, dy) = (
                (i as f64 + 0.5) * c - pile.x_cm,
                (j as f64 + 0.5) * c - pile.y_cm,
            );
            let w = (-(dx * dx + dy * dy) / (2.0 * pile.sigma_cm * pile.sigma_cm)).exp();
            weights[j * grid.nx + i] = w;
            total += w;
        }
    }
    let heights = goal.heights_mm_mut();
    for j in 0..grid.ny {
        for i in 0..grid.nx {
            let k = j * grid.nx + i;
            let pile_mm = if total > 0.0 {
                weights[k] / total * pile.volume_cm3 / grid.cm3_per_mm()
            } else {
                0.0
            };
            heights[k] = pile_mm as f32;
        }
    }
    goal
}

/// A bad goal, naming the field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("goal.{field}: {reason}")]
pub struct GoalError {
    pub field: &'static str,
    pub reason: String,
}

fn goal_error<T>(field: &'static str, reason: impl Into<String>) -> Result<T, GoalError> {
    Err(GoalError {
        field,
        reason: reason.into(),
    })
}

impl std::str::FromStr for PileSpec {
    type Err = GoalError;

    /// `x,y,sigma,volume`: centre in cm (tray frame), σ in cm, volume in cm³.
    fn from_str(text: &str) -> Result<Self, GoalError> {
        let values: Vec<f64> = text
            .split(',')
            .map(|v| v.trim().parse::<f64>())
            .collect::<Result<_, _>>()
            .or_else(|e| {
                goal_error("pile", format!("{text:?}: {e} (expected x,y,sigma,volume)"))
            })?;
        let [x_cm, y_cm, sigma_cm, volume_cm3] = values[..] else {
            return goal_error(
                "pile",
                format!(
                    "{text:?}: expected 4 numbers x,y,sigma,volume, got {}",
                    values.len()
                ),
            );
        };
        Ok(Self {
            x_cm,
            y_cm,
            sigma_cm,
            volume_cm3,
        })
    }
}

impl PileSpec {
    /// Checks the pile against the tray: centre inside a half, σ and volume positive and
    /// finite.
    pub fn validate(&self, config: &SimConfig) -> Result<(), GoalError> {
        let tray = &config.tray;
        if !(self.x_cm.is_finite() && (0.0..=tray.length_x_cm).contains(&self.x_cm)) {
            return goal_error(
                "pile.x_cm",
                format!("must be in [0, {}] cm, got {}", tray.length_x_cm, self.x_cm),
            );
        }
        if !(self.y_cm.is_finite() && (0.0..=tray.width_y_cm).contains(&self.y_cm)) {
            return goal_error(
                "pile.y_cm",
                format!("must be in [0, {}] cm, got {}", tray.width_y_cm, self.y_cm),
            );
        }
        if TrayGrid::new(tray).half_of_x(self.x_cm).is_none() {
            return goal_error("pile.x_cm", format!("{} cm is on the divider", self.x_cm));
        }
        if !(self.sigma_cm.is_finite() && self.sigma_cm >= 0.5 && self.sigma_cm <= 50.0) {
            return goal_error(
                "pile.sigma_cm",
                format!("must be in [0.5, 50] cm, got {}", self.sigma_cm),
            );
        }
        let media = config.media.initial_volume_cm3();
        if !(self.volume_cm3.is_finite() && self.volume_cm3 > 0.0 && self.volume_cm3 <= media) {
            return goal_error(
                "pile.volume_cm3",
                format!(
                    "must be in (0, {media:.0}] cm³ (the media in the tray), got {}",
                    self.volume_cm3
                ),
            );
        }
        Ok(())
    }
}

/// Libre Baskerville Bold (SIL Open Font License 1.1, `assets/fonts/OFL.txt`): the face of
/// the letter-G task.
pub const LIBRE_BASKERVILLE_BOLD: &[u8] =
    include_bytes!("../../../assets/fonts/LibreBaskerville-Bold.ttf");

/// A glyph or short text goal: the text's ink, rasterised with anti-aliasing onto the tray
/// grid, raised to a uniform height that holds `volume_cm3`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GlyphSpec {
    pub text: String,
    /// Centre of the ink's bounding box, tray frame, cm.
    pub x_cm: f64,
    pub y_cm: f64,
    /// Height of the ink's bounding box, cm.
    pub size_cm: f64,
    /// Volume of media in the glyph, cm³.
    pub volume_cm3: f64,
}

impl GlyphSpec {
    /// The letter-G task (paper §6.4): a G filling most of the empty half, holding the same
    /// 1000 cm³ as the pile task's pile.
    pub fn paper_g(config: &SimConfig) -> Self {
        let grid = TrayGrid::new(&config.tray);
        let (lo, hi) = grid.x_range_cm(config.media.initial_half.other());
        Self {
            text: "G".into(),
            x_cm: (lo + hi) / 2.0,
            y_cm: config.tray.width_y_cm / 2.0,
            size_cm: (0.8 * (hi - lo)).min(0.8 * config.tray.width_y_cm),
            volume_cm3: 1000.0,
        }
    }
}

/// Supersampling per cell side when rasterising a glyph.
const GLYPH_SUPERSAMPLE: f32 = 4.0;

/// Rasterises `spec` with the TrueType/OpenType font `font` (the media is confined to the
/// half the text's centre lies on). The font's rows run down and the tray's y runs up, so
/// the text reads upright seen from above with y up (as every height-map image draws it).
pub fn glyph_goal(
    config: &SimConfig,
    spec: &GlyphSpec,
    font: &[u8],
) -> Result<HeightMap, GoalError> {
    use ab_glyph::{Font, FontRef, PxScale, ScaleFont, point};
    let grid = TrayGrid::new(&config.tray);
    if spec.text.trim().is_empty() {
        return goal_error("glyph.text", "is empty");
    }
    if spec.text.chars().count() > 32 {
        return goal_error("glyph.text", "at most 32 characters");
    }
    for (field, v, max) in [
        ("glyph.x_cm", spec.x_cm, config.tray.length_x_cm),
        ("glyph.y_cm", spec.y_cm, config.tray.width_y_cm),
        ("glyph.size_cm", spec.size_cm, config.tray.length_x_cm),
    ] {
        if !(v.is_finite() && v > 0.0 && v <= max) {
            return goal_error(field, format!("must be in (0, {max}] cm, got {v}"));
        }
    }
    let media = config.media.initial_volume_cm3();
    if !(spec.volume_cm3.is_finite() && spec.volume_cm3 > 0.0 && spec.volume_cm3 <= media) {
        return goal_error(
            "glyph.volume_cm3",
            format!(
                "must be in (0, {media:.0}] cm³ (the media in the tray), got {}",
                spec.volume_cm3
            ),
        );
    }
    let Some(half) = grid.half_of_x(spec.x_cm) else {
        return goal_error("glyph.x_cm", format!("{} cm is on the divider", spec.x_cm));
    };
    let font = FontRef::try_from_slice(font)
        .or_else(|e| goal_error("glyph.font", format!("not a TrueType/OpenType font: {e}")))?;
    // Lay the text out at a nominal scale in pixels, measure its ink, then rescale so the
    // ink is `size_cm` tall at GLYPH_SUPERSAMPLE pixels per cell.
    let layout = |px: f32| {
        let scaled = font.as_scaled(PxScale::from(px));
        let mut caret = 0.0f32;
        let mut previous = None;
        let mut outlines = Vec::new();
        for ch in spec.text.chars() {
            let id = scaled.glyph_id(ch);
            if let Some(prev) = previous {
                caret += scaled.kern(prev, id);
            }
            let glyph = id.with_scale_and_position(px, point(caret, scaled.ascent()));
            caret += scaled.h_advance(id);
            previous = Some(id);
            if let Some(outline) = font.outline_glyph(glyph) {
                outlines.push(outline);
            }
        }
        outlines
    };
    let ink = |outlines: &[ab_glyph::OutlinedGlyph]| {
        outlines
            .iter()
            .map(|o| o.px_bounds())
            .reduce(|a, b| ab_glyph::Rect {
                min: point(a.min.x.min(b.min.x), a.min.y.min(b.min.y)),
                max: point(a.max.x.max(b.max.x), a.max.y.max(b.max.y)),
            })
    };
    let nominal = 100.0;
    let Some(bounds) = ink(&layout(nominal)) else {
        return goal_error(
            "glyph.text",
            format!("{:?} has no ink in this font", spec.text),
        );
    };
    let px_per_cm = GLYPH_SUPERSAMPLE / grid.cell_cm as f32;
    let target_px = spec.size_cm as f32 * px_per_cm;
    let outlines = layout(nominal * target_px / bounds.height().max(1e-3));
    let bounds = ink(&outlines).expect("the same text has ink at any scale");
    // Pixel (0, 0) of the supersampled raster is this tray position, cm.
    let origin_x = spec.x_cm as f32 - bounds.width() / 2.0 / px_per_cm;
    let origin_y = spec.y_cm as f32 - bounds.height() / 2.0 / px_per_cm;
    let mut coverage = vec![0.0f64; grid.len()];
    let per_cell = f64::from(GLYPH_SUPERSAMPLE * GLYPH_SUPERSAMPLE);
    for outline in &outlines {
        let b = outline.px_bounds();
        outline.draw(|x, y, c| {
            let px = b.min.x - bounds.min.x + x as f32 + 0.5;
            let py = b.min.y - bounds.min.y + y as f32 + 0.5;
            // The glyph's top row (py = 0) goes to the largest y.
            let (xc, yc) = (
                origin_x + px / px_per_cm,
                origin_y + (bounds.height() - py) / px_per_cm,
            );
            let (i, j) = (
                (xc as f64 / grid.cell_cm).floor(),
                (yc as f64 / grid.cell_cm).floor(),
            );
            if i < 0.0 || j < 0.0 || i >= grid.nx as f64 || j >= grid.ny as f64 {
                return;
            }
            let (i, j) = (i as usize, j as usize);
            if grid.half_of_column(i) == Some(half) {
                coverage[j * grid.nx + i] += f64::from(c) / per_cell;
            }
        });
    }
    let total: f64 = coverage.iter().sum();
    if total <= 0.0 {
        return goal_error("glyph", "the text falls outside its half of the tray");
    }
    let mm_per_coverage = spec.volume_cm3 / (total * grid.cm3_per_mm());
    let heights = coverage
        .iter()
        .map(|c| (c.min(1.0) * mm_per_coverage) as f32)
        .collect();
    let goal =
        HeightMap::from_vec(grid.nx, grid.ny, grid.cell_cm as f32, heights).expect("grid shape");
    validate_goal(config, &goal)?;
    Ok(goal)
}

/// Checks a goal against the tray: its shape is the tray's grid, every height is finite and
/// in `[0, wall height]`, and it holds no more media than the tray.
pub fn validate_goal(config: &SimConfig, goal: &HeightMap) -> Result<(), GoalError> {
    let grid = TrayGrid::new(&config.tray);
    if (goal.width(), goal.height()) != (grid.nx, grid.ny) {
        return goal_error(
            "shape",
            format!(
                "the tray's grid is {} x {} cells, got {} x {}",
                grid.nx,
                grid.ny,
                goal.width(),
                goal.height()
            ),
        );
    }
    if (f64::from(goal.cell_cm()) - grid.cell_cm).abs() > 1e-6 {
        return goal_error(
            "cell_cm",
            format!(
                "the tray's cells are {} cm, got {}",
                grid.cell_cm,
                goal.cell_cm()
            ),
        );
    }
    let top = config.tray.wall_height_cm * 10.0;
    if let Some((k, h)) = goal
        .heights_mm()
        .iter()
        .enumerate()
        .find(|(_, h)| !(h.is_finite() && (0.0..=top as f32).contains(*h)))
    {
        return goal_error(
            "heights_mm",
            format!(
                "cell ({}, {}) is {h} mm; heights must be finite and in [0, {top}] mm",
                k % grid.nx,
                k / grid.nx
            ),
        );
    }
    let media = config.media.initial_volume_cm3();
    if goal.volume_cm3() > media * 1.05 {
        return goal_error(
            "heights_mm",
            format!(
                "the goal holds {:.0} cm³, more than the {media:.0} cm³ of media in the tray",
                goal.volume_cm3()
            ),
        );
    }
    Ok(())
}

/// A goal as JSON: `{"width", "height", "cell_cm", "heights_mm": [row-major, mm]}`, and the
/// region it is judged on (`"region": {"width", "height", "runs": [[start, len], ...]}`,
/// [`Region`]) where one was chosen. A file without a region is judged by the rule its reader
/// states ([`GoalGrid::into_goal`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GoalGrid {
    pub width: usize,
    pub height: usize,
    pub cell_cm: f32,
    pub heights_mm: Vec<f32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub region: Option<Region>,
}

impl GoalGrid {
    /// A height-map without a region.
    pub fn from_map(map: &HeightMap) -> Self {
        Self {
            width: map.width(),
            height: map.height(),
            cell_cm: map.cell_cm(),
            heights_mm: map.heights_mm().to_vec(),
            region: None,
        }
    }

    /// A goal with its region.
    pub fn from_goal(goal: &Goal) -> Self {
        Self {
            region: Some(goal.region.clone()),
            ..Self::from_map(&goal.map)
        }
    }

    /// The goal, checked against the tray: its region where the grid has one, else
    /// `default_region` of the height-map. A region that does not cover the grid, or that holds
    /// no floor cell, is refused by name.
    pub fn into_goal(
        self,
        config: &SimConfig,
        default_region: impl FnOnce(&HeightMap) -> Region,
    ) -> Result<Goal, GoalError> {
        let region = self.region.clone();
        let map = self.into_map(config)?;
        let region = match region {
            Some(region) => crate::region::RegionChoice::Cells(region).resolve(config, &map)?,
            None => default_region(&map),
        };
        Ok(Goal::new(map, region))
    }

    /// The height-map, checked against the tray ([`validate_goal`]).
    pub fn into_map(self, config: &SimConfig) -> Result<HeightMap, GoalError> {
        if self.heights_mm.len() != self.width * self.height {
            return goal_error(
                "heights_mm",
                format!(
                    "{} values for a {} x {} grid (expected {})",
                    self.heights_mm.len(),
                    self.width,
                    self.height,
                    self.width * self.height
                ),
            );
        }
        if !(self.cell_cm.is_finite() && self.cell_cm > 0.0) {
            return goal_error("cell_cm", format!("must be positive, got {}", self.cell_cm));
        }
        if let Some(region) = &self.region
            && (region.width(), region.height()) != (self.width, self.height)
        {
            return goal_error(
                "region",
                format!(
                    "covers {} x {} cells, the grid {} x {}",
                    region.width(),
                    region.height(),
                    self.width,
                    self.height
                ),
            );
        }
        let map = HeightMap::from_vec(self.width, self.height, self.cell_cm, self.heights_mm)
            .expect("length checked above");
        validate_goal(config, &map)?;
        Ok(map)
    }

    /// Parses and checks a JSON goal.
    pub fn parse(text: &str, config: &SimConfig) -> Result<HeightMap, GoalError> {
        let grid: GoalGrid =
            serde_json::from_str(text).or_else(|e| goal_error("json", e.to_string()))?;
        grid.into_map(config)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_pile_goal_is_a_gaussian_of_the_given_volume_on_the_empty_half() {
        let config = SimConfig::default();
        let spec = PileSpec::paper_default(&config);
        let goal = pile_goal(&config, &spec);
        assert!((goal.volume_cm3() - spec.volume_cm3).abs() < 0.5);
        assert_eq!(goal.get(10, 24), 0.0, "the full half is to be emptied");
        let peak = goal.get(48, 24);
        assert!((40.0..48.0).contains(&peak), "{peak}");
        assert_eq!(goal.get(32, 24), 0.0, "nothing on the divider");
    }

    #[test]
    fn the_g_goal_holds_its_volume_on_the_empty_half_and_is_shaped_like_a_g() {
        let config = SimConfig::default();
        let spec = GlyphSpec::paper_g(&config);
        let goal = glyph_goal(&config, &spec, LIBRE_BASKERVILLE_BOLD).unwrap();
        assert!((goal.volume_cm3() - spec.volume_cm3).abs() < 0.5);
        let grid = TrayGrid::new(&config.tray);
        let empty = config.media.initial_half.other();
        let (w, h) = (goal.width(), goal.height());
        let inked = |i: usize, j: usize| goal.get(i, j) > 1.0;
        for j in 0..h {
            for i in 0..w {
                if grid.half_of_column(i) != Some(empty) {
                    assert_eq!(goal.get(i, j), 0.0, "media only on the empty half");
                }
            }
        }
        // A G: a counter (hole) in the middle, ink on the left of the bowl, and the opening
        // on the right above the bar, so the upper right is emptier than the lower right.
        let (cx, cy) = (
            (spec.x_cm / grid.cell_cm) as usize,
            (spec.y_cm / grid.cell_cm) as usize,
        );
        let r = (spec.size_cm / 2.0 / grid.cell_cm) as usize;
        assert!(!inked(cx, cy), "the counter is empty");
        assert!(
            (0..4).any(|d| inked(cx - r + 1 + d, cy)),
            "the left of the bowl is inked"
        );
        let column_ink = |i0: usize, j0: usize, j1: usize| {
            (j0..j1)
                .filter(|&j| (i0..i0 + 3).any(|i| inked(i, j)))
                .count()
        };
        // y (row j) runs up: the upper half of the G is above its centre row.
        let upper = column_ink(cx + r / 3, cy, cy + r / 2);
        let lower = column_ink(cx + r / 3, cy - r / 2, cy);
        assert!(
            lower > upper,
            "the bar of the G is on the lower right (upper {upper}, lower {lower})"
        );
        let peak = goal.max_mm();
        assert!(
            (10.0..=config.tray.wall_height_cm as f32 * 10.0).contains(&peak),
            "{peak}"
        );
    }

    #[test]
    fn glyph_goals_reject_bad_specs_by_field() {
        let config = SimConfig::default();
        let good = GlyphSpec::paper_g(&config);
        let err = |spec: GlyphSpec| {
            glyph_goal(&config, &spec, LIBRE_BASKERVILLE_BOLD)
                .unwrap_err()
                .field
        };
        assert_eq!(
            err(GlyphSpec {
                text: " ".into(),
                ..good.clone()
            }),
            "glyph.text"
        );
        assert_eq!(
            err(GlyphSpec {
                volume_cm3: 1e9,
                ..good.clone()
            }),
            "glyph.volume_cm3"
        );
        assert_eq!(
            err(GlyphSpec {
                size_cm: f64::NAN,
                ..good.clone()
            }),
            "glyph.size_cm"
        );
        let bad_font = glyph_goal(&config, &good, b"not a font").unwrap_err();
        assert_eq!(bad_font.field, "glyph.font");
    }

    #[test]
    fn json_goals_round_trip_and_bad_grids_name_the_problem() {
        let config = SimConfig::default();
        let goal = pile_goal(&config, &PileSpec::paper_default(&config));
        let text = serde_json::to_string(&GoalGrid::from_map(&goal)).unwrap();
        assert_eq!(GoalGrid::parse(&text, &config).unwrap(), goal);
        let mut grid = GoalGrid::from_map(&goal);
        grid.heights_mm[5] = f32::NAN;
        assert_eq!(grid.into_map(&config).unwrap_err().field, "heights_mm");
        let mut grid = GoalGrid::from_map(&goal);
        grid.heights_mm[7] = -1.0;
        let e = grid.into_map(&config).unwrap_err();
        assert!(e.to_string().contains("cell (7, 0)"), "{e}");
        let small = GoalGrid {
            width: 3,
            height: 2,
            cell_cm: 1.0,
            heights_mm: vec![0.0; 6],
            region: None,
        };
        assert_eq!(small.into_map(&config).unwrap_err().field, "shape");
        let short = GoalGrid {
            width: 64,
            height: 48,
            cell_cm: 1.0,
            heights_mm: vec![0.0; 6],
            region: None,
        };
        assert_eq!(short.into_map(&config).unwrap_err().field, "heights_mm");
        // A region of another grid's size is refused by name.
        let mut framed = GoalGrid::from_map(&goal);
        framed.region = Some(Region::all(3, 3));
        assert_eq!(framed.into_map(&config).unwrap_err().field, "region");
        let judged = GoalGrid::from_goal(&Goal::new(goal.clone(), Region::all(64, 48)));
        let back = judged.into_goal(&config, |_| unreachable!()).unwrap();
        // The divider's cells are never part of a region.
        assert_eq!(back.region.len(), 64 * 48 - 48);
        assert_eq!(GoalGrid::parse("{", &config).unwrap_err().field, "json");
    }

    #[test]
    fn pile_specs_parse_from_four_numbers_and_validate() {
        let config = SimConfig::default();
        let spec: PileSpec = "48, 24, 6, 1000".parse().unwrap();
        assert_eq!(
            spec,
            PileSpec {
                x_cm: 48.0,
                y_cm: 24.0,
                sigma_cm: 6.0,
                volume_cm3: 1000.0
            }
        );
        spec.validate(&config).unwrap();
        assert_eq!("1,2,3".parse::<PileSpec>().unwrap_err().field, "pile");
        assert_eq!("1,2,x,4".parse::<PileSpec>().unwrap_err().field, "pile");
        let off: PileSpec = "48,24,6,-5".parse().unwrap();
        assert_eq!(off.validate(&config).unwrap_err().field, "pile.volume_cm3");
    }
}
