//! Where a goal is judged: the region rules, and goals made from a shape, a remainder rule
//! and a region.

use std::fmt;
use std::str::FromStr;

use scoopnet_world::{Goal, Half, HeightMap, Region, SimConfig, TrayGrid};

use crate::remainder::{Remainder, complete_goal};
use crate::shapes::GoalError;

/// A goal cell holds media above this height, mm (a drawn grid's rounding stays below it).
pub const SHAPE_MEDIA_MM: f32 = 0.5;

/// Which cells a goal is judged on.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub enum RegionChoice {
    /// From the shape ([`shape_region`]): the half it lies in, the other half being the
    /// supply; the whole tray when it spans both halves. The default.
    #[default]
    Auto,
    /// One half's floor.
    Half(Half),
    /// Every floor cell (the divider is never part of a region).
    WholeTray,
    /// A drawn mask over the tray's grid (its divider cells are dropped).
    Cells(Region),
}

impl RegionChoice {
    /// The names on the command line and in TOML (a mask has none).
    pub const NAMED: [RegionChoice; 4] = [
        RegionChoice::Auto,
        RegionChoice::Half(Half::Left),
        RegionChoice::Half(Half::Right),
        RegionChoice::WholeTray,
    ];

    pub fn name(&self) -> &'static str {
        match self {
            RegionChoice::Auto => "auto",
            RegionChoice::Half(Half::Left) => "left-half",
            RegionChoice::Half(Half::Right) => "right-half",
            RegionChoice::WholeTray => "whole-tray",
            RegionChoice::Cells(_) => "cells",
        }
    }

    /// The region this choice gives `shape` on `config`'s tray.
    pub fn resolve(&self, config: &SimConfig, shape: &HeightMap) -> Result<Region, GoalError> {
        let grid = TrayGrid::new(&config.tray);
        let region = match self {
            RegionChoice::Auto => shape_region(config, shape),
            RegionChoice::Half(half) => Region::half(&grid, *half),
            RegionChoice::WholeTray => Region::floor(&grid),
            RegionChoice::Cells(cells) => {
                if (cells.width(), cells.height()) != (grid.nx, grid.ny) {
                    return Err(GoalError {
                        field: "region",
                        reason: format!(
                            "the tray's grid is {} x {} cells, the region's {} x {}",
                            grid.nx,
                            grid.ny,
                            cells.width(),
                            cells.height()
                        ),
                    });
                }
                let floor = Region::floor(&grid);
                let kept: Vec<bool> = cells
                    .cells()
                    .iter()
                    .zip(floor.cells())
                    .map(|(a, b)| *a && *b)
                    .collect();
                Region::from_cells(grid.nx, grid.ny, kept).expect("grid shape")
            }
        };
        if region.is_empty() {
            return Err(GoalError {
                field: "region",
                reason: "holds no floor cell; a goal must matter somewhere".into(),
            });
        }
        Ok(region)
    }
}

impl fmt::Display for RegionChoice {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for RegionChoice {
    type Err = GoalError;

    fn from_str(text: &str) -> Result<Self, GoalError> {
        let text = text.trim().replace('_', "-");
        RegionChoice::NAMED
            .into_iter()
            .find(|r| r.name() == text)
            .ok_or_else(|| GoalError {
                field: "region",
                reason: format!("{text:?} is not one of auto, left-half, right-half, whole-tray"),
            })
    }
}

/// The region a shape is judged on by default: the floor of the half its media lies in when it
/// lies in one half (the other half is the supply, dug up by every scoop), the whole tray's
/// floor when it spans both or holds no media.
pub fn shape_region(config: &SimConfig, shape: &HeightMap) -> Region {
    let grid = TrayGrid::new(&config.tray);
    let mut halves = [false, false];
    for j in 0..grid.ny.min(shape.height()) {
        for i in 0..grid.nx.min(shape.width()) {
            if shape.get(i, j) > SHAPE_MEDIA_MM {
                match grid.half_of_column(i) {
                    Some(Half::Left) => halves[0] = true,
                    Some(Half::Right) => halves[1] = true,
                    None => {}
                }
            }
        }
    }
    match halves {
        [true, false] => Region::half(&grid, Half::Left),
        [false, true] => Region::half(&grid, Half::Right),
        _ => Region::floor(&grid),
    }
}

/// The goal a cell is given for `shape`: the shape completed by `remainder` (so the whole-tray
/// error has a goal that holds the tray's media) and judged on `region` (chosen from the
/// shape, before completion).
pub fn shape_goal(
    config: &SimConfig,
    shape: &HeightMap,
    remainder: Remainder,
    region: &RegionChoice,
) -> Result<Goal, GoalError> {
    let region = region.resolve(config, shape)?;
    let map = complete_goal(config, shape, remainder)?;
    Ok(Goal::new(map, region))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shapes::{PileSpec, pile_goal};

    #[test]
    fn a_shape_in_one_half_is_judged_there_and_one_across_both_on_the_whole_tray() {
        let config = SimConfig::default();
        let grid = TrayGrid::new(&config.tray);
        let pile = pile_goal(&config, &PileSpec::paper_default(&config));
        assert_eq!(
            shape_region(&config, &pile),
            Region::half(&grid, Half::Right)
        );
        let mut both = pile.clone();
        both.set(3, 3, 10.0);
        assert_eq!(shape_region(&config, &both), Region::floor(&grid));
        let goal = shape_goal(&config, &pile, Remainder::SourceHalf, &RegionChoice::Auto).unwrap();
        assert_eq!(goal.region, Region::half(&grid, Half::Right));
        assert!((goal.map.volume_cm3() - config.media.initial_volume_cm3()).abs() < 1.0);
    }

    #[test]
    fn region_choices_parse_resolve_and_refuse_by_name() {
        let config = SimConfig::default();
        let grid = TrayGrid::new(&config.tray);
        let pile = pile_goal(&config, &PileSpec::paper_default(&config));
        for choice in RegionChoice::NAMED {
            assert_eq!(choice.name().parse::<RegionChoice>().unwrap(), choice);
        }
        assert_eq!(
            RegionChoice::WholeTray.resolve(&config, &pile).unwrap(),
            Region::floor(&grid)
        );
        // A drawn mask loses its divider cells; one that holds only divider cells is refused.
        let divider = Region::from_fn(grid.nx, grid.ny, |i, _| grid.half_of_column(i).is_none());
        let e = RegionChoice::Cells(divider)
            .resolve(&config, &pile)
            .unwrap_err();
        assert_eq!(e.field, "region");
        let e = RegionChoice::Cells(Region::all(3, 3))
            .resolve(&config, &pile)
            .unwrap_err();
        assert!(e.reason.contains("64 x 48"), "{e}");
        assert_eq!(
            "corner".parse::<RegionChoice>().unwrap_err().field,
            "region"
        );
    }
}
