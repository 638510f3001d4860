//! What a cell is asked to make: a target height-map and the region of the tray it is judged
//! on.
//!
//! An operator who draws a pile on the empty half cares about that half; the other half is the
//! supply, dug up by every scoop. So a [`Goal`] carries a [`Region`], a mask over the tray's
//! cells, and the error every planner, report and chart uses is measured inside it (media
//! outside the region is neither error nor progress; media over the rim always counts).

use serde::{Deserialize, Serialize};

use crate::config::Half;
use crate::heightmap::HeightMap;
use crate::tray::TrayGrid;

/// A set of the tray's cells: where a goal matters. Row-major like [`HeightMap`]
/// (`j * width + i`).
///
/// Serialised as runs of cells that are in (`{"width", "height", "runs": [[start, len], ...]}`),
/// so a half of the default tray is 48 pairs rather than 3,072 flags.
#[derive(Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "RegionRuns", into = "RegionRuns")]
pub struct Region {
    width: usize,
    height: usize,
    cells: Vec<bool>,
}

impl std::fmt::Debug for Region {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Region")
            .field("width", &self.width)
            .field("height", &self.height)
            .field("cells_in", &self.len())
            .finish()
    }
}

/// A region's wire and file form.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct RegionRuns {
    width: usize,
    height: usize,
    /// `[first cell, cells]` of each run of cells in the region, row-major, in order.
    runs: Vec<[usize; 2]>,
}

/// A region that does not fit its grid.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("region: {0}")]
pub struct RegionError(pub String);

impl TryFrom<RegionRuns> for Region {
    type Error = RegionError;

    fn try_from(runs: RegionRuns) -> Result<Self, RegionError> {
        Region::from_runs(runs.width, runs.height, &runs.runs)
    }
}

impl Region {
    /// A region from runs of cells (`[first cell, cells]`, row-major, in order, not
    /// overlapping), as it is serialised; a run that leaves the grid is refused by name.
    pub fn from_runs(
        width: usize,
        height: usize,
        runs: &[[usize; 2]],
    ) -> Result<Self, RegionError> {
        let runs = RegionRuns {
            width,
            height,
            runs: runs.to_vec(),
        };
        let n = runs
            .width
            .checked_mul(runs.height)
            .filter(|&n| n <= 1 << 20)
            .ok_or_else(|| {
                RegionError(format!(
                    "a {} x {} grid is too large",
                    runs.width, runs.height
                ))
            })?;
        let mut cells = vec![false; n];
        let mut next = 0;
        for &[start, len] in &runs.runs {
            let end = start.checked_add(len).filter(|&end| end <= n);
            let Some(end) = end.filter(|_| start >= next && len > 0) else {
                return Err(RegionError(format!(
                    "run [{start}, {len}] is empty, overlaps the one before or leaves the {n} \
                     cells of a {} x {} grid",
                    runs.width, runs.height
                )));
            };
            cells[start..end].iter_mut().for_each(|c| *c = true);
            next = end;
        }
        Ok(Self {
            width: runs.width,
            height: runs.height,
            cells,
        })
    }
}

impl From<Region> for RegionRuns {
    fn from(region: Region) -> Self {
        let mut runs = Vec::new();
        let mut k = 0;
        while k < region.cells.len() {
            if region.cells[k] {
                let start = k;
                while k < region.cells.len() && region.cells[k] {
                    k += 1;
                }
                runs.push([start, k - start]);
            } else {
                k += 1;
            }
        }
        Self {
            width: region.width,
            height: region.height,
            runs,
        }
    }
}

impl Region {
    /// Every cell of a `width × height` grid.
    pub fn all(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            cells: vec![true; width * height],
        }
    }

    /// A mask, row-major; `None` if its length is not `width × height`.
    pub fn from_cells(width: usize, height: usize, cells: Vec<bool>) -> Option<Self> {
        (cells.len() == width * height).then_some(Self {
            width,
            height,
            cells,
        })
    }

    /// The cells where `keep(i, j)` holds.
    pub fn from_fn(width: usize, height: usize, keep: impl Fn(usize, usize) -> bool) -> Self {
        let cells = (0..height)
            .flat_map(|j| (0..width).map(move |i| (i, j)))
            .map(|(i, j)| keep(i, j))
            .collect();
        Self {
            width,
            height,
            cells,
        }
    }

    /// The tray's floor: every cell but the divider's.
    pub fn floor(grid: &TrayGrid) -> Self {
        Self::from_fn(grid.nx, grid.ny, |i, _| grid.half_of_column(i).is_some())
    }

    /// The floor of one half.
    pub fn half(grid: &TrayGrid, half: Half) -> Self {
        Self::from_fn(grid.nx, grid.ny, |i, _| {
            grid.half_of_column(i) == Some(half)
        })
    }

    pub fn width(&self) -> usize {
        self.width
    }

    pub fn height(&self) -> usize {
        self.height
    }

    /// The mask, row-major.
    pub fn cells(&self) -> &[bool] {
        &self.cells
    }

    /// Whether cell `k` (row-major index) is in the region.
    #[inline]
    pub fn contains(&self, k: usize) -> bool {
        self.cells[k]
    }

    /// Cells in the region.
    pub fn len(&self) -> usize {
        self.cells.iter().filter(|&&c| c).count()
    }

    pub fn is_empty(&self) -> bool {
        !self.cells.iter().any(|&c| c)
    }

    /// Row-major indices of the cells in the region.
    pub fn indices(&self) -> impl Iterator<Item = usize> + '_ {
        self.cells
            .iter()
            .enumerate()
            .filter_map(|(k, &c)| c.then_some(k))
    }

    /// The cells in either region.
    pub fn union(&self, other: &Region) -> Region {
        assert_eq!(
            (self.width, self.height),
            (other.width, other.height),
            "region shapes differ"
        );
        let cells = self
            .cells
            .iter()
            .zip(&other.cells)
            .map(|(a, b)| *a || *b)
            .collect();
        Region { cells, ..*self }
    }

    /// What the region is on `grid`, in words: `the right half`, `the whole tray`, or
    /// `N cells` for any other mask.
    pub fn describe(&self, grid: &TrayGrid) -> String {
        if *self == Region::floor(grid) {
            "the whole tray".into()
        } else if *self == Region::half(grid, Half::Left) {
            "the left half".into()
        } else if *self == Region::half(grid, Half::Right) {
            "the right half".into()
        } else {
            format!("{} cells", self.len())
        }
    }
}

/// A goal: the heights to make, and the region they are judged on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "GoalParts")]
pub struct Goal {
    /// The target surface, mm over the tray's grid.
    pub map: HeightMap,
    /// Where the target matters; never empty.
    pub region: Region,
}

/// A goal as it arrives from a file or a peer, before its parts are checked to fit.
#[derive(Deserialize)]
struct GoalParts {
    map: HeightMap,
    region: Region,
}

impl TryFrom<GoalParts> for Goal {
    type Error = RegionError;

    fn try_from(parts: GoalParts) -> Result<Self, RegionError> {
        let (map, region) = (parts.map, parts.region);
        if (map.width(), map.height()) != (region.width(), region.height()) {
            return Err(RegionError(format!(
                "covers {} x {} cells, the goal's grid {} x {}",
                region.width(),
                region.height(),
                map.width(),
                map.height()
            )));
        }
        if map.heights_mm().len() != map.width() * map.height() {
            return Err(RegionError(
                "the goal's heights do not fill its grid".into(),
            ));
        }
        if region.is_empty() {
            return Err(RegionError(
                "holds no cell; a goal must matter somewhere".into(),
            ));
        }
        Ok(Goal { map, region })
    }
}

impl Goal {
    /// `map` judged on `region`. Panics if their grids differ or the region is empty (a
    /// broken invariant: regions are made for their goal's grid, and checked on the way in).
    pub fn new(map: HeightMap, region: Region) -> Self {
        assert_eq!(
            (map.width(), map.height()),
            (region.width(), region.height()),
            "a goal's region covers its grid"
        );
        assert!(
            !region.is_empty(),
            "a goal's region holds at least one cell"
        );
        Self { map, region }
    }

    /// `map` judged over the whole tray's floor (goals that predate regions, and shapes that
    /// span both halves).
    pub fn whole_tray(map: HeightMap, grid: &TrayGrid) -> Self {
        Self::new(map, Region::floor(grid))
    }

    /// Mean |state − goal| over the region, mm.
    pub fn region_l1_mm(&self, state: &HeightMap) -> f64 {
        assert_eq!(
            (state.width(), state.height()),
            (self.map.width(), self.map.height()),
            "height-map shapes differ"
        );
        let (mut sum, mut n) = (0.0f64, 0usize);
        for ((h, g), &inside) in state
            .heights_mm()
            .iter()
            .zip(self.map.heights_mm())
            .zip(&self.region.cells)
        {
            if inside {
                sum += f64::from((h - g).abs());
                n += 1;
            }
        }
        sum / n.max(1) as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::TrayConfig;

    #[test]
    fn halves_and_floor_partition_the_tray_and_runs_round_trip() {
        let grid = TrayGrid::new(&TrayConfig::default());
        let (left, right) = (
            Region::half(&grid, Half::Left),
            Region::half(&grid, Half::Right),
        );
        let floor = Region::floor(&grid);
        assert_eq!(left.len() + right.len(), floor.len());
        assert_eq!(left.union(&right), floor);
        assert_eq!(
            floor.len(),
            grid.len() - grid.ny * (grid.divider_hi - grid.divider_lo)
        );
        assert_eq!(right.describe(&grid), "the right half");
        assert_eq!(floor.describe(&grid), "the whole tray");
        for region in [left, right, floor, Region::all(3, 2)] {
            let json = serde_json::to_string(&region).unwrap();
            let back: Region = serde_json::from_str(&json).unwrap();
            assert_eq!(back, region);
        }
        let json = serde_json::to_string(&Region::half(&grid, Half::Right)).unwrap();
        assert!(json.len() < 600, "{} bytes", json.len());
    }

    #[test]
    fn bad_runs_are_refused_by_name() {
        for (text, what) in [
            (
                r#"{"width":4,"height":2,"runs":[[6,3]]}"#,
                "leaves the 8 cells",
            ),
            (r#"{"width":4,"height":2,"runs":[[2,3],[3,1]]}"#, "overlaps"),
            (r#"{"width":4,"height":2,"runs":[[2,0]]}"#, "is empty"),
            (
                r#"{"width":4000000,"height":4000000,"runs":[]}"#,
                "too large",
            ),
        ] {
            let error = serde_json::from_str::<Region>(text)
                .unwrap_err()
                .to_string();
            assert!(error.contains(what), "{text}: {error}");
        }
    }

    #[test]
    fn a_goal_whose_region_does_not_fit_is_refused_on_the_way_in() {
        let goal = Goal::new(HeightMap::zeros(4, 2, 1.0), Region::all(4, 2));
        let json = serde_json::to_string(&goal).unwrap();
        assert_eq!(serde_json::from_str::<Goal>(&json).unwrap(), goal);
        let other = serde_json::to_string(&Region::all(3, 2)).unwrap();
        let bad = json.replace(&serde_json::to_string(&goal.region).unwrap(), &other);
        let error = serde_json::from_str::<Goal>(&bad).unwrap_err().to_string();
        assert!(error.contains("covers 3 x 2 cells"), "{error}");
        let empty = json.replace(r#""runs":[[0,8]]"#, r#""runs":[]"#);
        let error = serde_json::from_str::<Goal>(&empty)
            .unwrap_err()
            .to_string();
        assert!(error.contains("no cell"), "{error}");
    }

    #[test]
    fn the_region_l1_counts_only_cells_inside() {
        let mut goal_map = HeightMap::zeros(4, 1, 1.0);
        goal_map.set(3, 0, 10.0);
        let goal = Goal::new(goal_map, Region::from_fn(4, 1, |i, _| i >= 2));
        let mut state = HeightMap::zeros(4, 1, 1.0);
        state.set(0, 0, 50.0); // outside: neither error nor progress
        state.set(3, 0, 4.0);
        assert_eq!(goal.region_l1_mm(&state), 3.0);
    }
}
