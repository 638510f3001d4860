//! The tray's state and physics: a height field of media over a solid floor and divider, with
//! mass-exact avalanching down to the angle of repose, and exact volume bookkeeping.

use serde::{Deserialize, Serialize};

use crate::config::{Half, MediaConfig, TrayConfig};
use crate::heightmap::HeightMap;
use crate::rng::SimRng;

/// The tray's grid: which cells are floor and which are divider.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrayGrid {
    /// Cells along x and y.
    pub nx: usize,
    pub ny: usize,
    pub cell_cm: f64,
    /// Divider columns `divider_lo..divider_hi`.
    pub divider_lo: usize,
    pub divider_hi: usize,
    pub divider_height_mm: f64,
    pub wall_height_mm: f64,
}

impl TrayGrid {
    pub fn new(tray: &TrayConfig) -> Self {
        let c = tray.cell_cm;
        let nx = (tray.length_x_cm / c).round() as usize;
        let ny = (tray.width_y_cm / c).round() as usize;
        let divider_lo = (tray.divider_x_cm / c).floor() as usize;
        let divider_hi = (((tray.divider_x_cm + tray.divider_thickness_cm) / c).ceil() as usize)
            .max(divider_lo + 1)
            .min(nx - 1);
        Self {
            nx,
            ny,
            cell_cm: c,
            divider_lo,
            divider_hi,
            divider_height_mm: tray.divider_height_cm * 10.0,
            wall_height_mm: tray.wall_height_cm * 10.0,
        }
    }

    pub fn len(&self) -> usize {
        self.nx * self.ny
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Which half column `i` lies in; `None` for the divider.
    pub fn half_of_column(&self, i: usize) -> Option<Half> {
        if i < self.divider_lo {
            Some(Half::Left)
        } else if i >= self.divider_hi {
            Some(Half::Right)
        } else {
            None
        }
    }

    /// Which half an x position lies in; `None` on the divider.
    pub fn half_of_x(&self, x_cm: f64) -> Option<Half> {
        let i = (x_cm / self.cell_cm)
            .floor()
            .clamp(0.0, (self.nx - 1) as f64) as usize;
        self.half_of_column(i)
    }

    /// Columns of a half.
    pub fn columns(&self, half: Half) -> std::ops::Range<usize> {
        match half {
            Half::Left => 0..self.divider_lo,
            Half::Right => self.divider_hi..self.nx,
        }
    }

    /// x range of a half, cm.
    pub fn x_range_cm(&self, half: Half) -> (f64, f64) {
        let cols = self.columns(half);
        (
            cols.start as f64 * self.cell_cm,
            cols.end as f64 * self.cell_cm,
        )
    }

    pub fn cell_area_cm2(&self) -> f64 {
        self.cell_cm * self.cell_cm
    }

    /// Volume in cm³ of `mm` millimetres of media over one cell.
    pub fn cm3_per_mm(&self) -> f64 {
        self.cell_area_cm2() * 0.1
    }

    /// The solid height under each cell: 0 on the floor, the divider's height on the divider.
    pub fn base_mm(&self) -> Vec<f64> {
        let mut base = vec![0.0; self.len()];
        for j in 0..self.ny {
            for i in self.divider_lo..self.divider_hi {
                base[j * self.nx + i] = self.divider_height_mm;
            }
        }
        base
    }
}

/// Knobs of the avalanche relaxation, derived from [`MediaConfig`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RelaxParams {
    /// Largest stable height difference to an axis neighbour / diagonal neighbour, mm.
    pub max_step_axis_mm: f64,
    pub max_step_diag_mm: f64,
    /// Random reduction of each transfer, 0..1.
    pub jitter: f64,
    /// Sweeps stop when no cell moves more than this, mm.
    pub tolerance_mm: f64,
    pub max_sweeps: usize,
    /// How much further than the stable step a cell at rest holds before it starts to slide
    /// (grains interlock: the static angle stands above the angle of repose), mm. A cell that
    /// has started to slide, or that the spoon disturbed, slides down to the stable step.
    pub interlock_mm: f64,
}

/// The slope ratio (height over *8-neighbour chamfer* distance) that makes piles come out at
/// the configured angle of repose when measured radially; measured by `scoopnet sim report`.
pub const CHAMFER_SLOPE_FACTOR: f64 = 0.96;

impl RelaxParams {
    pub fn new(media: &MediaConfig, grid: &TrayGrid) -> Self {
        let slope = media.repose_deg.to_radians().tan() * CHAMFER_SLOPE_FACTOR;
        let cell_mm = grid.cell_cm * 10.0;
        Self {
            max_step_axis_mm: slope * cell_mm,
            max_step_diag_mm: slope * cell_mm * std::f64::consts::SQRT_2,
            jitter: media.avalanche_jitter,
            tolerance_mm: 0.02,
            max_sweeps: 400,
            interlock_mm: media.interlock_mm,
        }
    }
}

/// A rectangle of cells `[i0, i1) × [j0, j1)`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CellRect {
    pub i0: usize,
    pub i1: usize,
    pub j0: usize,
    pub j1: usize,
}

impl CellRect {
    pub fn empty() -> Self {
        Self {
            i0: usize::MAX,
            i1: 0,
            j0: usize::MAX,
            j1: 0,
        }
    }

    pub fn is_empty(&self) -> bool {
        self.i0 >= self.i1 || self.j0 >= self.j1
    }

    pub fn include(&mut self, i: usize, j: usize) {
        self.i0 = self.i0.min(i);
        self.i1 = self.i1.max(i + 1);
        self.j0 = self.j0.min(j);
        self.j1 = self.j1.max(j + 1);
    }

    /// Sets the flags of this rectangle's cells in `mask` (one per cell, row-major, rows of
    /// `nx`).
    pub fn mark(&self, mask: &mut [bool], nx: usize) {
        if self.is_empty() {
            return;
        }
        for j in self.j0..self.j1 {
            mask[j * nx + self.i0..j * nx + self.i1].fill(true);
        }
    }

    pub fn grown(&self, by: usize, grid: &TrayGrid) -> Self {
        if self.is_empty() {
            return *self;
        }
        Self {
            i0: self.i0.saturating_sub(by),
            i1: (self.i1 + by).min(grid.nx),
            j0: self.j0.saturating_sub(by),
            j1: (self.j1 + by).min(grid.ny),
        }
    }
}

/// The tray's state: media thickness per cell, and where the rest of the media is.
///
/// Volume in the tray + in the spoon + spilled into the catch tray = the initial volume, up to
/// floating-point rounding (checked by `conservation_error_rel`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Tray {
    pub grid: TrayGrid,
    base_mm: Vec<f64>,
    media_mm: Vec<f64>,
    /// Media in the catch tray around the tray.
    pub spilled_cm3: f64,
    /// Media still in the spoon (stuck in the bowl after a dump).
    pub in_spoon_cm3: f64,
    initial_cm3: f64,
}

impl Tray {
    /// An empty tray.
    pub fn empty(tray: &TrayConfig) -> Self {
        let grid = TrayGrid::new(tray);
        let base_mm = grid.base_mm();
        let media_mm = vec![0.0; grid.len()];
        Self {
            grid,
            base_mm,
            media_mm,
            spilled_cm3: 0.0,
            in_spoon_cm3: 0.0,
            initial_cm3: 0.0,
        }
    }

    /// The start of an episode: the initial media levelled in one half.
    pub fn levelled(tray: &TrayConfig, media: &MediaConfig) -> Self {
        let mut state = Self::empty(tray);
        let cols = state.grid.columns(media.initial_half);
        let cells = (cols.len() * state.grid.ny) as f64;
        let depth_mm = media.initial_volume_cm3() / (cells * state.grid.cm3_per_mm());
        for j in 0..state.grid.ny {
            for i in cols.clone() {
                state.media_mm[j * state.grid.nx + i] = depth_mm;
            }
        }
        state.initial_cm3 = state.tray_volume_cm3();
        state
    }

    /// Builds a tray from a height-map of media (heights above the floor; on the divider,
    /// above the divider's top). Used to start the oracle from a perceived state.
    pub fn from_height_map(tray: &TrayConfig, map: &HeightMap) -> Option<Self> {
        let mut state = Self::empty(tray);
        if map.width() != state.grid.nx || map.height() != state.grid.ny {
            return None;
        }
        // Height-maps hold media thickness everywhere (on the divider: above its top).
        for (media, &h) in state.media_mm.iter_mut().zip(map.heights_mm()) {
            *media = f64::from(h.max(0.0));
        }
        state.initial_cm3 = state.tray_volume_cm3();
        Some(state)
    }

    pub fn media_mm(&self) -> &[f64] {
        &self.media_mm
    }

    pub fn base_mm(&self) -> &[f64] {
        &self.base_mm
    }

    #[inline]
    pub fn index(&self, i: usize, j: usize) -> usize {
        j * self.grid.nx + i
    }

    /// Surface height (solid + media) of a cell, mm above the floor.
    #[inline]
    pub fn surface_mm(&self, k: usize) -> f64 {
        self.base_mm[k] + self.media_mm[k]
    }

    /// Media volume inside the tray.
    pub fn tray_volume_cm3(&self) -> f64 {
        self.media_mm.iter().sum::<f64>() * self.grid.cm3_per_mm()
    }

    /// Media volume in one half (the divider's top excluded).
    pub fn half_volume_cm3(&self, half: Half) -> f64 {
        let mut sum = 0.0;
        for j in 0..self.grid.ny {
            for i in self.grid.columns(half) {
                sum += self.media_mm[self.index(i, j)];
            }
        }
        sum * self.grid.cm3_per_mm()
    }

    pub fn initial_volume_cm3(&self) -> f64 {
        self.initial_cm3
    }

    /// |tray + spoon + spilled − initial| / initial.
    pub fn conservation_error_rel(&self) -> f64 {
        let total = self.tray_volume_cm3() + self.in_spoon_cm3 + self.spilled_cm3;
        ((total - self.initial_cm3) / self.initial_cm3.max(1e-12)).abs()
    }

    /// The true height-map: the media surface above the floor (divider cells: media on top of
    /// the divider, usually 0).
    pub fn height_map(&self) -> HeightMap {
        let heights = self
            .media_mm
            .iter()
            .zip(&self.base_mm)
            .map(|(&m, &b)| if b > 0.0 { m as f32 } else { (b + m) as f32 });
        HeightMap::from_vec(
            self.grid.nx,
            self.grid.ny,
            self.grid.cell_cm as f32,
            heights.collect(),
        )
        .expect("grid shape")
    }

    /// Takes up to `volume_cm3` of media from cell `k`, above `keep_mm`; returns what it took.
    pub(crate) fn take(&mut self, k: usize, keep_mm: f64) -> f64 {
        let available_mm = (self.media_mm[k] - keep_mm).max(0.0);
        self.media_mm[k] -= available_mm;
        available_mm * self.grid.cm3_per_mm()
    }

    /// Adds media to cell `k`.
    pub(crate) fn add(&mut self, k: usize, volume_cm3: f64) {
        self.media_mm[k] += volume_cm3 / self.grid.cm3_per_mm();
    }

    /// Avalanches until every slope is at or below the angle of repose (within tolerance) or
    /// the sweep budget runs out. Starts from `dirty` and grows only where media moves.
    /// Every cell in `dirty` counts as disturbed (see [`RelaxParams::interlock_mm`]).
    /// Returns the number of sweeps.
    pub fn relax(&mut self, params: &RelaxParams, rng: &mut SimRng, dirty: CellRect) -> usize {
        let mut disturbed = vec![false; self.grid.len()];
        dirty.mark(&mut disturbed, self.grid.nx);
        self.relax_disturbed(params, rng, dirty, disturbed)
    }

    /// [`Tray::relax`] where only the cells marked in `disturbed` (one per cell, row-major)
    /// start out sliding; the others hold until a step exceeds the stable one by
    /// [`RelaxParams::interlock_mm`].
    pub fn relax_disturbed(
        &mut self,
        params: &RelaxParams,
        rng: &mut SimRng,
        dirty: CellRect,
        mut disturbed: Vec<bool>,
    ) -> usize {
        assert_eq!(disturbed.len(), self.grid.len(), "one flag per cell");
        let mut region = dirty.grown(1, &self.grid);
        let (nx, ny) = (self.grid.nx as isize, self.grid.ny as isize);
        let wall_mm = self.grid.wall_height_mm;
        const NEIGHBOURS: [(isize, isize, bool); 8] = [
            (1, 0, false),
            (-1, 0, false),
            (0, 1, false),
            (0, -1, false),
            (1, 1, true),
            (1, -1, true),
            (-1, 1, true),
            (-1, -1, true),
        ];
        let mut sweeps = 0;
        while !region.is_empty() && sweeps < params.max_sweeps {
            let mut moved = CellRect::empty();
            let forward = sweeps % 2 == 0;
            let rows: Vec<usize> = if forward {
                (region.j0..region.j1).collect()
            } else {
                (region.j0..region.j1).rev().collect()
            };
            for j in rows {
                for step in 0..(region.i1 - region.i0) {
                    let i = if forward {
                        region.i0 + step
                    } else {
                        region.i1 - 1 - step
                    };
                    let k = j * self.grid.nx + i;
                    let media = self.media_mm[k];
                    if media <= 0.0 {
                        continue;
                    }
                    let surface = self.base_mm[k] + media;
                    let hold_mm = if disturbed[k] {
                        0.0
                    } else {
                        params.interlock_mm
                    };
                    let mut excess = [0.0f64; 8];
                    let mut total = 0.0;
                    let mut largest = 0.0f64;
                    for (n, &(di, dj, diagonal)) in NEIGHBOURS.iter().enumerate() {
                        let (ni, nj) = (i as isize + di, j as isize + dj);
                        let step_mm = if diagonal {
                            params.max_step_diag_mm
                        } else {
                            params.max_step_axis_mm
                        };
                        let other = if ni < 0 || nj < 0 || ni >= nx || nj >= ny {
                            wall_mm // over the wall only when piled above it
                        } else {
                            let kn = nj as usize * self.grid.nx + ni as usize;
                            self.base_mm[kn] + self.media_mm[kn]
                        };
                        let e = surface - other - step_mm;
                        if e > params.tolerance_mm + hold_mm {
                            excess[n] = e;
                            total += e;
                            largest = largest.max(e);
                        }
                    }
                    if total <= 0.0 {
                        continue;
                    }
                    let jitter = 1.0 - params.jitter * rng.uniform();
                    let out_mm = (0.5 * largest * jitter).min(media);
                    if out_mm <= params.tolerance_mm * 0.5 {
                        continue;
                    }
                    self.media_mm[k] -= out_mm;
                    disturbed[k] = true;
                    moved.include(i, j);
                    for (n, &(di, dj, _)) in NEIGHBOURS.iter().enumerate() {
                        if excess[n] <= 0.0 {
                            continue;
                        }
                        let share_mm = out_mm * excess[n] / total;
                        let (ni, nj) = (i as isize + di, j as isize + dj);
                        if ni < 0 || nj < 0 || ni >= nx || nj >= ny {
                            self.spilled_cm3 += share_mm * self.grid.cm3_per_mm();
                        } else {
                            self.media_mm[nj as usize * self.grid.nx + ni as usize] += share_mm;
                            moved.include(ni as usize, nj as usize);
                        }
                    }
                }
            }
            region = moved.grown(1, &self.grid);
            sweeps += 1;
        }
        sweeps
    }

    /// Pours `volume_cm3` from above at `(x_cm, y_cm)` and lets it settle: a cone at the angle
    /// of repose, then avalanching. Returns the volume that landed outside the tray.
    pub fn pour(
        &mut self,
        x_cm: f64,
        y_cm: f64,
        volume_cm3: f64,
        params: &RelaxParams,
        slope: f64,
        rng: &mut SimRng,
    ) -> f64 {
        let (spilled, touched) = self.deposit_cone(x_cm, y_cm, volume_cm3, slope, None);
        self.initial_cm3 += volume_cm3;
        self.relax(params, rng, touched);
        spilled
    }

    /// The whole grid as a rectangle.
    pub fn all_cells(&self) -> CellRect {
        CellRect {
            i0: 0,
            i1: self.grid.nx,
            j0: 0,
            j1: self.grid.ny,
        }
    }

    /// Pours `volume_cm3` from above onto `(x_cm, y_cm)` as a cone at slope `slope` (height
    /// over distance). Media landing outside the tray goes to the catch tray. With `confine`,
    /// media is kept on that half (used for what the spoon pushes along the floor).
    /// Returns (spilled volume, touched cells).
    pub(crate) fn deposit_cone(
        &mut self,
        x_cm: f64,
        y_cm: f64,
        volume_cm3: f64,
        slope: f64,
        confine: Option<Half>,
    ) -> (f64, CellRect) {
        let mut touched = CellRect::empty();
        if volume_cm3 <= 0.0 {
            return (0.0, touched);
        }
        let c = self.grid.cell_cm;
        let radius_cm = (3.0 * volume_cm3 / (std::f64::consts::PI * slope))
            .cbrt()
            .max(0.75 * c);
        let i_lo = ((x_cm - radius_cm) / c).floor() as isize;
        let i_hi = ((x_cm + radius_cm) / c).ceil() as isize;
        let j_lo = ((y_cm - radius_cm) / c).floor() as isize;
        let j_hi = ((y_cm + radius_cm) / c).ceil() as isize;
        let mut cells: Vec<(isize, isize, f64)> =
            Vec::with_capacity(((i_hi - i_lo + 1) * (j_hi - j_lo + 1)) as usize);
        let mut total_weight = 0.0;
        for j in j_lo..=j_hi {
            for i in i_lo..=i_hi {
                let (cx, cy) = ((i as f64 + 0.5) * c, (j as f64 + 0.5) * c);
                let r = ((cx - x_cm).powi(2) + (cy - y_cm).powi(2)).sqrt();
                let weight = radius_cm - r;
                if weight <= 0.0 {
                    continue;
                }
                let inside =
                    i >= 0 && j >= 0 && (i as usize) < self.grid.nx && (j as usize) < self.grid.ny;
                if let Some(half) = confine
                    && (!inside || self.grid.half_of_column(i as usize) != Some(half))
                {
                    continue;
                }
                cells.push((i, j, weight));
                total_weight += weight;
            }
        }
        if cells.is_empty() {
            // A confined pour squeezed against a wall: put it all in the nearest allowed cell.
            let half = confine.expect("an unconfined cone always covers a cell");
            let cols = self.grid.columns(half);
            let i = ((x_cm / c).floor().max(0.0) as usize).clamp(cols.start, cols.end - 1);
            let j = ((y_cm / c).floor().max(0.0) as usize).min(self.grid.ny - 1);
            cells.push((i as isize, j as isize, 1.0));
            total_weight = 1.0;
        }
        let mut spilled = 0.0;
        for (i, j, weight) in cells {
            let share = volume_cm3 * weight / total_weight;
            if i < 0 || j < 0 || i as usize >= self.grid.nx || j as usize >= self.grid.ny {
                spilled += share;
            } else {
                let k = self.index(i as usize, j as usize);
                self.add(k, share);
                touched.include(i as usize, j as usize);
            }
        }
        self.spilled_cm3 += spilled;
        (spilled, touched)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::SimConfig;

    #[test]
    fn levelled_start_has_the_configured_volume_in_one_half() {
        let config = SimConfig::default();
        let tray = Tray::levelled(&config.tray, &config.media);
        let expected = 3750.0 / 0.77;
        assert!((tray.tray_volume_cm3() - expected).abs() < 1e-6);
        assert!((tray.half_volume_cm3(Half::Left) - expected).abs() < 1e-6);
        assert_eq!(tray.half_volume_cm3(Half::Right), 0.0);
        let depth = tray.height_map().get(5, 5);
        assert!((depth - 31.7).abs() < 0.1, "{depth}");
        assert_eq!(
            tray.height_map().get(32, 5),
            0.0,
            "the divider holds no media"
        );
    }

    #[test]
    fn a_column_avalanches_to_a_stable_pile_without_losing_volume() {
        let config = SimConfig::default();
        let mut tray = Tray::empty(&config.tray);
        let k = tray.index(15, 24);
        tray.add(k, 200.0);
        tray.initial_cm3 = 200.0;
        let params = RelaxParams::new(&config.media, &tray.grid);
        let sweeps = tray.relax(&params, &mut SimRng::seed_from_u64(1), tray.all_cells());
        assert!(sweeps < params.max_sweeps, "did not settle");
        assert!(tray.conservation_error_rel() < 1e-12);
        // Every axis step is now within the repose limit (plus tolerance).
        for j in 0..tray.grid.ny {
            for i in 0..tray.grid.nx - 1 {
                let (a, b) = (
                    tray.surface_mm(tray.index(i, j)),
                    tray.surface_mm(tray.index(i + 1, j)),
                );
                if tray.media_mm[tray.index(i, j)] > 0.0
                    || tray.media_mm[tray.index(i + 1, j)] > 0.0
                {
                    assert!(
                        (a - b).abs() <= params.max_step_axis_mm + 0.1,
                        "step {} at {i},{j}",
                        (a - b).abs()
                    );
                }
            }
        }
    }

    /// A bed with grain-sized bumps (a checkerboard of ±4 mm) and one cell dug out. Without
    /// interlock every bump steeper than the angle of repose slides, and the whole bed is
    /// smoothed; with it the bumps stand where nothing disturbed them, while the hole's walls,
    /// far steeper, still slide in, and the cells the spoon touched slide to the angle.
    #[test]
    fn interlocked_grains_keep_their_bumps_until_disturbed() {
        let config = SimConfig::default();
        let rough = || {
            let mut tray = Tray::empty(&config.tray);
            for j in 0..tray.grid.ny {
                for i in tray.grid.columns(Half::Left) {
                    let k = tray.index(i, j);
                    tray.media_mm[k] = if (i + j) % 2 == 0 { 34.0 } else { 26.0 };
                }
            }
            let hole = tray.index(10, 20);
            tray.media_mm[hole] = 0.0;
            tray.initial_cm3 = tray.tray_volume_cm3();
            tray
        };
        let bumpiness = |tray: &Tray, j: std::ops::Range<usize>| {
            let mut sum = 0.0;
            for j in j {
                for i in 0..19 {
                    sum += (tray.surface_mm(tray.index(i, j))
                        - tray.surface_mm(tray.index(i + 1, j)))
                    .abs();
                }
            }
            sum
        };
        let far = 35..45; // rows far from the hole
        let mut params = RelaxParams::new(&config.media, &TrayGrid::new(&config.tray));
        let mut free = rough();
        let before = bumpiness(&free, far.clone());
        let hole_rect = CellRect {
            i0: 10,
            i1: 11,
            j0: 20,
            j1: 21,
        };
        free.relax(&params, &mut SimRng::seed_from_u64(3), free.all_cells());
        assert!(
            bumpiness(&free, far.clone()) < 0.8 * before,
            "8 mm steps exceed 32° (6 mm a cell): they slide down to it"
        );

        params.interlock_mm = 4.0;
        let mut held = rough();
        held.relax(&params, &mut SimRng::seed_from_u64(3), hole_rect);
        assert!(held.conservation_error_rel() < 1e-12);
        assert_eq!(
            bumpiness(&held, far.clone()),
            before,
            "far from the hole nothing moves"
        );
        let refilled = held.media_mm[held.index(10, 20)];
        assert!(
            refilled > 5.0,
            "the hole's 26–34 mm walls slide in: {refilled} mm"
        );

        // Marked as disturbed (as the spoon marks what it touches), the same bed slides to
        // the angle everywhere, as without interlock.
        let mut touched = rough();
        let all = touched.all_cells();
        touched.relax(&params, &mut SimRng::seed_from_u64(3), all);
        assert!(bumpiness(&touched, far.clone()) < 0.8 * before);
    }

    #[test]
    fn media_crosses_the_divider_only_when_piled_above_it() {
        let config = SimConfig::default();
        let params = |tray: &Tray| RelaxParams::new(&config.media, &tray.grid);
        let mut low = Tray::empty(&config.tray);
        // 50 mm against the divider: below its 60 mm top.
        for j in 0..low.grid.ny {
            let k = low.index(31, j);
            low.add(k, 5.0);
        }
        low.initial_cm3 = low.tray_volume_cm3();
        let p = params(&low);
        low.relax(&p, &mut SimRng::seed_from_u64(2), low.all_cells());
        assert_eq!(low.half_volume_cm3(Half::Right), 0.0);

        let mut high = Tray::empty(&config.tray);
        let k = high.index(31, 20);
        high.add(k, 30.0); // a 300 mm spike beside the divider
        high.initial_cm3 = high.tray_volume_cm3();
        high.relax(&p, &mut SimRng::seed_from_u64(2), high.all_cells());
        assert!(high.half_volume_cm3(Half::Right) > 0.0);
        assert!(high.conservation_error_rel() < 1e-12);
    }
}
