//! Random goals of the kinds operators draw, for data collection and for evaluating a recipe
//! on goals it was never tuned on: Gaussian piles anywhere in a half, letters and digits in
//! Libre Baskerville, and brush strokes (a polyline with a Gaussian cross-section), drawn on
//! the empty half, on the source half (on top of its levelled media) or across both halves.
//!
//! Every goal is completed and judged as the designer does it ([`shape_goal`] with the region
//! chosen from the shape) and planned for as its nearest holdable shape ([`Target::Holdable`]).
//! The same seed draws the same goal.

use scoopnet_world::{Half, HeightMap, SimConfig, SimRng, TrayGrid};
use serde::{Deserialize, Serialize};

use crate::files::{ResolvedGoal, Target};
use crate::region::{RegionChoice, shape_goal};
use crate::remainder::Remainder;
use crate::shapes::{
    GlyphSpec, GoalError, LIBRE_BASKERVILLE_BOLD, PileSpec, glyph_goal, pile_goal,
};

/// What a random goal's shape is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ShapeKind {
    Pile,
    Glyph,
    Stroke,
}

impl ShapeKind {
    pub fn name(self) -> &'static str {
        match self {
            ShapeKind::Pile => "pile",
            ShapeKind::Glyph => "glyph",
            ShapeKind::Stroke => "stroke",
        }
    }
}

/// Where a random goal's shape is drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Placement {
    /// On the half the media does not start in (the rest levelled over the source half).
    EmptyHalf,
    /// On the source half, on top of the media levelled there.
    SourceHalf,
    /// One shape on each half, judged over the whole tray (the rest levelled over both).
    Across,
}

impl Placement {
    pub fn name(self) -> &'static str {
        match self {
            Placement::EmptyHalf => "empty-half",
            Placement::SourceHalf => "source-half",
            Placement::Across => "across",
        }
    }
}

/// The mixture random goals are drawn from: weights of each kind and placement.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GoalMix {
    /// Weights of pile, glyph and stroke.
    pub kinds: [f64; 3],
    /// Weights of the empty half, the source half and across both.
    pub placements: [f64; 3],
    /// The volume a shape holds is drawn uniformly from this range, cm³ (a pair of shapes
    /// across both halves splits it).
    pub volume_cm3: (f64, f64),
    /// The letters and digits glyph goals are drawn from.
    pub glyphs: String,
}

impl Default for GoalMix {
    /// Piles, glyphs and strokes 4 : 3 : 3; the empty half, the source half and across both
    /// 6 : 1.5 : 2.5; 500 to 1,500 cm³ (the paper's tasks hold 1,000).
    fn default() -> Self {
        Self {
            kinds: [4.0, 3.0, 3.0],
            placements: [6.0, 1.5, 2.5],
            volume_cm3: (500.0, 1500.0),
            glyphs: "ABCDEGHKLMNOPRSTUVXZ235689".into(),
        }
    }
}

/// A random goal and how it was drawn.
#[derive(Debug, Clone)]
pub struct RandomGoal {
    pub kind: ShapeKind,
    pub placement: Placement,
    /// The drawn shape (before completion), for pictures.
    pub shape: HeightMap,
    pub goal: ResolvedGoal,
}

fn pick(weights: &[f64], rng: &mut SimRng) -> usize {
    let total: f64 = weights.iter().map(|w| w.max(0.0)).sum();
    let mut u = rng.uniform() * total;
    for (k, w) in weights.iter().enumerate() {
        u -= w.max(0.0);
        if u < 0.0 {
            return k;
        }
    }
    weights.len() - 1
}

/// Draws one goal from `mix`. Shapes that cannot be completed on this tray (a tall glyph on
/// a deep bed rising above the walls) are drawn again, a bounded number of times.
pub fn random_goal(
    config: &SimConfig,
    mix: &GoalMix,
    rng: &mut SimRng,
) -> Result<RandomGoal, GoalError> {
    let mut last = None;
    for _ in 0..16 {
        match try_random_goal(config, mix, rng) {
            Ok(goal) => return Ok(goal),
            Err(e) => last = Some(e),
        }
    }
    Err(last.expect("at least one try"))
}

fn try_random_goal(
    config: &SimConfig,
    mix: &GoalMix,
    rng: &mut SimRng,
) -> Result<RandomGoal, GoalError> {
    let kind = [ShapeKind::Pile, ShapeKind::Glyph, ShapeKind::Stroke][pick(&mix.kinds, rng)];
    let placement = [
        Placement::EmptyHalf,
        Placement::SourceHalf,
        Placement::Across,
    ][pick(&mix.placements, rng)];
    let (lo, hi) = mix.volume_cm3;
    let volume = rng.range(lo.min(hi), hi.max(lo));
    let source = config.media.initial_half;
    let (shape, remainder) = match placement {
        Placement::EmptyHalf => (
            shape_on(config, kind, source.other(), volume, mix, rng)?,
            Remainder::SourceHalf,
        ),
        Placement::SourceHalf => (
            shape_on(config, kind, source, volume, mix, rng)?,
            Remainder::SourceHalf,
        ),
        Placement::Across => {
            let mut a = shape_on(config, kind, Half::Left, volume / 2.0, mix, rng)?;
            let b = shape_on(config, kind, Half::Right, volume / 2.0, mix, rng)?;
            for (x, y) in a.heights_mm_mut().iter_mut().zip(b.heights_mm()) {
                *x += y;
            }
            (a, Remainder::WholeTray)
        }
    };
    let drawn = shape_goal(config, &shape, remainder, &RegionChoice::Auto)?;
    let name = format!("{}-{}-{volume:.0}", kind.name(), placement.name());
    Ok(RandomGoal {
        kind,
        placement,
        shape,
        goal: ResolvedGoal::new(config, name, drawn, Target::Holdable),
    })
}

/// A random shape of `kind` holding `volume` cm³ on `half`.
fn shape_on(
    config: &SimConfig,
    kind: ShapeKind,
    half: Half,
    volume: f64,
    mix: &GoalMix,
    rng: &mut SimRng,
) -> Result<HeightMap, GoalError> {
    let grid = TrayGrid::new(&config.tray);
    let (lo, hi) = grid.x_range_cm(half);
    let width = config.tray.width_y_cm;
    match kind {
        ShapeKind::Pile => {
            let sigma = rng.range(4.5, 8.0);
            let margin = (1.5 * sigma).min((hi - lo) / 2.0 - 1.0).max(1.0);
            let pile = PileSpec {
                x_cm: rng.range(lo + margin, hi - margin),
                y_cm: rng.range(margin, width - margin),
                sigma_cm: sigma,
                volume_cm3: volume,
            };
            Ok(pile_goal(config, &pile))
        }
        ShapeKind::Glyph => {
            let chars: Vec<char> = mix.glyphs.chars().filter(|c| !c.is_whitespace()).collect();
            let text = if chars.is_empty() {
                "G".to_owned()
            } else {
                chars[rng.below(chars.len())].to_string()
            };
            let room = (hi - lo).min(width);
            let size = rng.range(0.45, 0.8) * room;
            let margin = size / 2.0 + 1.0;
            let spec = GlyphSpec {
                text,
                x_cm: rng.range(lo + margin, (hi - margin).max(lo + margin)),
                y_cm: rng.range(margin, (width - margin).max(margin)),
                size_cm: size,
                volume_cm3: volume,
            };
            glyph_goal(config, &spec, LIBRE_BASKERVILLE_BOLD)
        }
        ShapeKind::Stroke => {
            let sigma = rng.range(2.0, 3.5);
            let margin = 2.0 * sigma;
            let points: Vec<(f64, f64)> = (0..2 + rng.below(2))
                .map(|_| {
                    (
                        rng.range(lo + margin, hi - margin),
                        rng.range(margin, width - margin),
                    )
                })
                .collect();
            Ok(stroke_goal(config, half, &points, sigma, volume))
        }
    }
}

/// A brush stroke along `points` on `half`: heights fall off as a Gaussian of σ `sigma_cm`
/// with the distance to the polyline, scaled to hold `volume_cm3`.
pub fn stroke_goal(
    config: &SimConfig,
    half: Half,
    points: &[(f64, f64)],
    sigma_cm: f64,
    volume_cm3: f64,
) -> HeightMap {
    let grid = TrayGrid::new(&config.tray);
    let c = grid.cell_cm;
    let mut map = HeightMap::zeros(grid.nx, grid.ny, c as f32);
    let segments: Vec<((f64, f64), (f64, f64))> = match points {
        [] => Vec::new(),
        [p] => vec![(*p, *p)],
        _ => points.windows(2).map(|w| (w[0], w[1])).collect(),
    };
    let distance = |x: f64, y: f64| -> f64 {
        let mut best = f64::INFINITY;
        for &(a, b) in &segments {
            let (dx, dy) = (b.0 - a.0, b.1 - a.1);
            let len2 = dx * dx + dy * dy;
            let t = if len2 > 0.0 {
                (((x - a.0) * dx + (y - a.1) * dy) / len2).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let (px, py) = (a.0 + t * dx, a.1 + t * dy);
            best = best.min(((x - px).powi(2) + (y - py).powi(2)).sqrt());
        }
        best
    };
    let mut weights = vec![0.0f64; grid.len()];
    let mut total = 0.0;
    for j in 0..grid.ny {
        for i in 0..grid.nx {
            if grid.half_of_column(i) != Some(half) || points.is_empty() {
                continue;
            }
            let d = distance((i as f64 + 0.5) * c, (j as f64 + 0.5) * c);
            let w = (-(d * d) / (2.0 * sigma_cm * sigma_cm)).exp();
            weights[j * grid.nx + i] = w;
            total += w;
        }
    }
    if total > 0.0 {
        let mm_per_weight = volume_cm3 / (total * grid.cm3_per_mm());
        for (h, w) in map.heights_mm_mut().iter_mut().zip(&weights) {
            *h = (w * mm_per_weight) as f32;
        }
    }
    map
}

/// `n` goals drawn from `mix` with `seed` (the same seed, the same goals).
pub fn random_goals(
    config: &SimConfig,
    mix: &GoalMix,
    n: usize,
    seed: u64,
) -> Result<Vec<RandomGoal>, GoalError> {
    let mut rng = SimRng::seed_from_u64(seed ^ 0x60A1_5EED);
    (0..n).map(|_| random_goal(config, mix, &mut rng)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use scoopnet_world::Region;

    #[test]
    fn random_goals_hold_the_media_are_holdable_and_cover_every_kind_and_placement() {
        let config = SimConfig::default();
        let grid = TrayGrid::new(&config.tray);
        let goals = random_goals(&config, &GoalMix::default(), 60, 7).unwrap();
        let media = config.media.initial_volume_cm3();
        let mut kinds = std::collections::HashSet::new();
        let mut placements = std::collections::HashSet::new();
        for g in &goals {
            kinds.insert(g.kind);
            placements.insert(g.placement);
            let goal = g.goal.goal();
            assert!(
                (goal.map.volume_cm3() - media).abs() < 0.02 * media,
                "{}: {} of {media} cm³",
                g.goal.name,
                goal.map.volume_cm3()
            );
            let shape_volume = g.shape.volume_cm3();
            assert!((490.0..1510.0).contains(&shape_volume), "{shape_volume}");
            let steep = crate::steepness(&config, &goal.map);
            assert!(
                steep.steepest_deg <= config.media.repose_deg + 1.0,
                "{}: {steep:?}",
                g.goal.name
            );
            let expected = match g.placement {
                Placement::EmptyHalf => Region::half(&grid, config.media.initial_half.other()),
                Placement::SourceHalf => Region::half(&grid, config.media.initial_half),
                Placement::Across => Region::floor(&grid),
            };
            assert_eq!(goal.region, expected, "{}", g.goal.name);
        }
        assert_eq!(kinds.len(), 3, "{kinds:?}");
        assert_eq!(placements.len(), 3, "{placements:?}");
        // The same seed, the same goals; another seed, others.
        let again = random_goals(&config, &GoalMix::default(), 60, 7).unwrap();
        assert!(goals.iter().zip(&again).all(|(a, b)| a.shape == b.shape));
        let other = random_goals(&config, &GoalMix::default(), 60, 8).unwrap();
        assert!(goals.iter().zip(&other).any(|(a, b)| a.shape != b.shape));
    }

    #[test]
    fn a_stroke_holds_its_volume_on_its_half_and_peaks_on_its_line() {
        let config = SimConfig::default();
        let grid = TrayGrid::new(&config.tray);
        let (lo, hi) = grid.x_range_cm(Half::Right);
        let y = config.tray.width_y_cm / 2.0;
        let map = stroke_goal(
            &config,
            Half::Right,
            &[(lo + 5.0, y), (hi - 5.0, y)],
            2.5,
            800.0,
        );
        assert!((map.volume_cm3() - 800.0).abs() < 1.0);
        for j in 0..grid.ny {
            for i in 0..grid.nx {
                if grid.half_of_column(i) != Some(Half::Right) {
                    assert_eq!(map.get(i, j), 0.0);
                }
            }
        }
        let row = (y / grid.cell_cm) as usize;
        let mid = ((lo + hi) / 2.0 / grid.cell_cm) as usize;
        assert!(map.get(mid, row) > 5.0 * map.get(mid, 2).max(0.01));
    }
}
