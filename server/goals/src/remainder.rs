//! Goals that hold the tray's media.
//!
//! A shape (a pile, a glyph, a drawn grid) usually holds less media than the tray: the paper's
//! pile and G hold 1,000 cm³ of the 4,870 cm³ in the default tray. Scored against such a goal
//! even a perfect robot ends (4,870 − 1,000) / 3,072 cells = 12.6 mm away, and the only way
//! below that floor is to pour beans over the rim. So every goal a cell or an evaluation is
//! given is *completed*: the media the shape does not use (the remainder) is placed by a
//! stated [`Remainder`] rule, and a shape that holds more than the tray is refused.

use std::fmt;
use std::str::FromStr;

use scoopnet_world::{HeightMap, SimConfig, TrayGrid};
use serde::{Deserialize, Serialize};

use crate::shapes::{GoalError, validate_goal};

/// A shape may hold this much more than the tray's media (relative) and still be completed
/// (as nothing): rasterisation and drawing round a little.
pub const OVERFULL_TOLERANCE: f64 = 0.01;

/// Where the media a goal's shape leaves over goes.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Remainder {
    /// Levelled over the half the media starts in (`media.initial_half`): the robot moves
    /// exactly the shape's media across the divider and leaves the rest flat. The default.
    #[default]
    SourceHalf,
    /// Levelled over both halves (every cell but the divider's).
    WholeTray,
    /// Not placed: the goal is the shape alone, as in the paper. Its error cannot reach 0
    /// (the floor is the remainder over the tray's cells).
    None,
}

impl Remainder {
    pub const ALL: [Remainder; 3] = [Remainder::SourceHalf, Remainder::WholeTray, Remainder::None];

    /// The name on the command line, in TOML and on the wire.
    pub fn name(self) -> &'static str {
        match self {
            Remainder::SourceHalf => "source-half",
            Remainder::WholeTray => "whole-tray",
            Remainder::None => "none",
        }
    }

    /// In words, for reports and `--help`.
    pub fn describe(self) -> &'static str {
        match self {
            Remainder::SourceHalf => "the rest of the media levelled over the source half",
            Remainder::WholeTray => "the rest of the media levelled over both halves",
            Remainder::None => "the shape alone (the paper's goal; its error cannot reach 0)",
        }
    }
}

impl fmt::Display for Remainder {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Remainder {
    type Err = GoalError;

    fn from_str(text: &str) -> Result<Self, GoalError> {
        let text = text.trim().replace('_', "-");
        Remainder::ALL
            .into_iter()
            .find(|r| r.name() == text)
            .ok_or_else(|| GoalError {
                field: "remainder",
                reason: format!("{text:?} is not one of source-half, whole-tray, none"),
            })
    }
}

/// `shape` completed by `rule`: the tray's media (`config.media`) minus what the shape holds,
/// spread evenly over the cells the rule names, on top of the shape. The result holds the
/// tray's media to within rounding (or is the shape alone for [`Remainder::None`]).
///
/// Refused, naming the problem: a shape that is not a valid goal ([`validate_goal`]), one
/// that holds more than the tray's media (by more than [`OVERFULL_TOLERANCE`]), and one whose
/// completion would rise above the walls.
pub fn complete_goal(
    config: &SimConfig,
    shape: &HeightMap,
    rule: Remainder,
) -> Result<HeightMap, GoalError> {
    validate_goal(config, shape)?;
    let media = config.media.initial_volume_cm3();
    let held = shape.volume_cm3();
    if held > media * (1.0 + OVERFULL_TOLERANCE) {
        return Err(GoalError {
            field: "volume_cm3",
            reason: format!(
                "the shape holds {held:.0} cm³, more than the {media:.0} cm³ of media in the \
                 tray; make it smaller or scale its heights by {:.3}",
                media / held
            ),
        });
    }
    if rule == Remainder::None {
        return Ok(shape.clone());
    }
    let grid = TrayGrid::new(&config.tray);
    let source = config.media.initial_half;
    let cells: Vec<usize> = (0..grid.ny)
        .flat_map(|j| (0..grid.nx).map(move |i| (i, j)))
        .filter(|&(i, _)| match (rule, grid.half_of_column(i)) {
            (_, None) => false,
            (Remainder::SourceHalf, Some(half)) => half == source,
            _ => true,
        })
        .map(|(i, j)| j * grid.nx + i)
        .collect();
    let remainder_cm3 = (media - held).max(0.0);
    let layer_mm = (remainder_cm3 / (cells.len().max(1) as f64 * grid.cm3_per_mm())) as f32;
    let mut goal = shape.clone();
    let heights = goal.heights_mm_mut();
    for k in cells {
        heights[k] += layer_mm;
    }
    let wall = (config.tray.wall_height_cm * 10.0) as f32;
    if let Some(top) = goal.heights_mm().iter().copied().find(|h| *h > wall) {
        return Err(GoalError {
            field: "remainder",
            reason: format!(
                "the rest of the media ({remainder_cm3:.0} cm³, {layer_mm:.1} mm {}) on top \
                 of the shape rises to {top:.0} mm, above the {wall:.0} mm walls; choose \
                 another rule or a lower shape",
                match rule {
                    Remainder::SourceHalf => "levelled over the source half",
                    _ => "levelled over both halves",
                }
            ),
        });
    }
    Ok(goal)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shapes::{PileSpec, pile_goal};
    use scoopnet_world::Half;

    #[test]
    fn a_completed_pile_goal_holds_the_tray_s_media_with_the_rest_levelled_on_the_source_half() {
        let config = SimConfig::default();
        let media = config.media.initial_volume_cm3();
        let pile = pile_goal(&config, &PileSpec::paper_default(&config));
        let goal = complete_goal(&config, &pile, Remainder::SourceHalf).unwrap();
        assert!(
            (goal.volume_cm3() - media).abs() < 1.0,
            "{} vs {media}",
            goal.volume_cm3()
        );
        let grid = TrayGrid::new(&config.tray);
        assert_eq!(config.media.initial_half, Half::Left);
        // Level on the source half, the pile untouched on the other, nothing on the divider.
        let layer = (media - pile.volume_cm3()) / (grid.columns(Half::Left).len() as f64 * 48.0);
        for j in [0, 24, 47] {
            assert!((f64::from(goal.get(3, j)) - layer / grid.cm3_per_mm()).abs() < 1e-3);
            assert_eq!(goal.get(48, j), pile.get(48, j));
            assert_eq!(goal.get(32, j), 0.0);
        }
        // Completing twice changes nothing.
        let again = complete_goal(&config, &goal, Remainder::SourceHalf).unwrap();
        assert!(again.mean_abs_diff_mm(&goal) < 1e-4);
    }

    #[test]
    fn each_rule_places_the_remainder_where_it_says() {
        let config = SimConfig::default();
        let media = config.media.initial_volume_cm3();
        let pile = pile_goal(&config, &PileSpec::paper_default(&config));
        let whole = complete_goal(&config, &pile, Remainder::WholeTray).unwrap();
        assert!((whole.volume_cm3() - media).abs() < 1.0);
        assert!(whole.get(3, 3) > 0.0 && whole.get(60, 3) > pile.get(60, 3));
        assert_eq!(whole.get(32, 3), 0.0, "never on the divider");
        let alone = complete_goal(&config, &pile, Remainder::None).unwrap();
        assert_eq!(alone, pile);
        for rule in Remainder::ALL {
            assert_eq!(rule.name().parse::<Remainder>().unwrap(), rule);
        }
        assert_eq!(
            "source_half".parse::<Remainder>(),
            Ok(Remainder::SourceHalf)
        );
        assert_eq!(
            "levelled".parse::<Remainder>().unwrap_err().field,
            "remainder"
        );
    }

    #[test]
    fn shapes_holding_more_than_the_tray_or_rising_above_the_walls_are_refused_by_name() {
        let config = SimConfig::default();
        let media = config.media.initial_volume_cm3();
        let grid = TrayGrid::new(&config.tray);
        // 3 % more media than the tray, spread evenly (validate_goal lets it through).
        let mm = (media * 1.03 / (grid.len() as f64 * grid.cm3_per_mm())) as f32;
        let full = HeightMap::from_vec(grid.nx, grid.ny, 1.0, vec![mm; grid.len()]).unwrap();
        let e = complete_goal(&config, &full, Remainder::SourceHalf).unwrap_err();
        assert_eq!(e.field, "volume_cm3");
        assert!(e.to_string().contains("more than the 4870 cm³"), "{e}");
        // A tall block on the source half leaves no room for the remainder below the walls.
        let mut tall = HeightMap::zeros(grid.nx, grid.ny, 1.0);
        for j in 0..grid.ny {
            for i in 0..4 {
                tall.heights_mm_mut()[j * grid.nx + i] = 85.0;
            }
        }
        let e = complete_goal(&config, &tall, Remainder::SourceHalf).unwrap_err();
        assert_eq!(e.field, "remainder");
        assert!(e.to_string().contains("above the 100 mm walls"), "{e}");
        assert!(complete_goal(&config, &tall, Remainder::WholeTray).is_ok());
    }
}
