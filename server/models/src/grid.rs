//! The planning grid: a net may see the 1 cm state grid pooled into coarser cells
//! ([`NetConfig::pool`](crate::nets::NetConfig)), which makes every conv `pool²` times cheaper.
//! A prediction made on the coarse grid comes back to the fine grid as a *change*, so cells the
//! action did not touch keep their full-resolution heights.

use std::sync::Arc;

use scoopnet_world::{HeightMap, ScoopDump};

use crate::{Dynamics, Prediction};

/// The map with each `pool × pool` block of cells replaced by its mean height (cells
/// `pool` times larger; a partial block at the far edge averages the cells it has). The
/// volume is preserved exactly when the sides divide by `pool`.
pub fn pool_mean(map: &HeightMap, pool: usize) -> HeightMap {
    if pool <= 1 {
        return map.clone();
    }
    let (w, h) = (map.width(), map.height());
    let (cw, ch) = (w.div_ceil(pool), h.div_ceil(pool));
    let mut sums = vec![0.0f32; cw * ch];
    let mut counts = vec![0u32; cw * ch];
    for j in 0..h {
        for i in 0..w {
            let k = (j / pool) * cw + i / pool;
            sums[k] += map.get(i, j);
            counts[k] += 1;
        }
    }
    let heights = sums
        .iter()
        .zip(&counts)
        .map(|(s, &n)| s / n as f32)
        .collect();
    HeightMap::from_vec(cw, ch, map.cell_cm() * pool as f32, heights).expect("pooled shape")
}

/// `fine` plus the change from `coarse_before` to `coarse_after`, each coarse cell's change
/// spread evenly over the fine cells it covers (nearest-neighbour, so the change in volume
/// carries over exactly), clamped at zero height.
pub fn apply_coarse_change(
    fine: &HeightMap,
    coarse_before: &HeightMap,
    coarse_after: &HeightMap,
    pool: usize,
) -> HeightMap {
    let mut out = fine.clone();
    let cw = coarse_before.width();
    let (w, h) = (fine.width(), fine.height());
    let before = coarse_before.heights_mm();
    let after = coarse_after.heights_mm();
    let heights = out.heights_mm_mut();
    for j in 0..h {
        for i in 0..w {
            let k = (j / pool) * cw + i / pool;
            let v = &mut heights[j * w + i];
            *v = (*v + after[k] - before[k]).max(0.0);
        }
    }
    out
}

/// A dynamics model seen through a pooled planning grid: each prediction pooled into
/// `pool × pool` blocks and brought back to the fine grid as a coarse change
/// ([`apply_coarse_change`]), as a pooled net's prediction is. Over the simulator it is the best
/// a pooled net could predict, so it tells the grid's share of such a net's error from the
/// net's own (`oracle-2cm` in `scoopnet eval` and `scoopnet diagnose`).
pub struct Coarsened {
    name: String,
    inner: Arc<dyn Dynamics>,
    pool: usize,
}

impl Coarsened {
    pub fn new(name: impl Into<String>, inner: Arc<dyn Dynamics>, pool: usize) -> Self {
        Self {
            name: name.into(),
            inner,
            pool: pool.max(1),
        }
    }
}

impl Dynamics for Coarsened {
    fn name(&self) -> &str {
        &self.name
    }

    fn predict(&self, state: &HeightMap, actions: &[ScoopDump]) -> Vec<Prediction> {
        let before = pool_mean(state, self.pool);
        self.inner
            .predict(state, actions)
            .into_iter()
            .map(|p| Prediction {
                next: apply_coarse_change(
                    state,
                    &before,
                    &pool_mean(&p.next, self.pool),
                    self.pool,
                ),
                after_scoop: None,
            })
            .collect()
    }
}

/// How a fine height-map enters a dynamics net on its planning grid, and how the net's output
/// comes back to the fine grid.
///
/// - **Pooled** (`subcells: false`): each `pool × pool` block enters as its mean height (one
///   plane), and the predicted coarse change is spread evenly over the block
///   ([`apply_coarse_change`]). Cheap, but a change finer than a block is lost: in the
///   multi-step test the simulator itself, seen through the 2 cm grid, scores 0.68 mm one step
///   ahead instead of 0.39 (`oracle-2cm` in `scoopnet eval`).
/// - **Sub-cells** (`subcells: true`): each block enters as its `pool²` fine heights, one
///   plane per position in the block ("space to depth"), and the net predicts a change for
///   each fine cell the same way. The convolutions still run on the coarse grid (only the
///   first conv's input and the 1×1 head widen), and nothing is lost to the grid.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PlanningGrid {
    pub pool: usize,
    pub subcells: bool,
}

impl PlanningGrid {
    pub fn new(pool: usize, subcells: bool) -> Self {
        let pool = pool.max(1);
        Self {
            pool,
            subcells: subcells && pool > 1,
        }
    }

    /// Planes per coarse cell: `pool²` with sub-cells, else 1.
    pub fn planes(&self) -> usize {
        if self.subcells {
            self.pool * self.pool
        } else {
            1
        }
    }

    /// The planning grid of `fine`: `(width, height, cell_cm)` (a partial block at the far
    /// edge counts as a cell).
    pub fn dims(&self, fine: &HeightMap) -> (usize, usize, f32) {
        (
            fine.width().div_ceil(self.pool),
            fine.height().div_ceil(self.pool),
            fine.cell_cm() * self.pool as f32,
        )
    }

    /// `fine` as the net's state input, mm: `[planes, height, width]` planar. With sub-cells,
    /// plane `dy * pool + dx` holds fine cell `(pool·x + dx, pool·y + dy)` of coarse cell
    /// `(x, y)`; a partial block repeats the last fine row or column it has.
    pub fn encode(&self, fine: &HeightMap) -> Vec<f32> {
        if !self.subcells {
            return pool_mean(fine, self.pool).into_vec();
        }
        let (cw, ch, _) = self.dims(fine);
        let (w, h, p) = (fine.width(), fine.height(), self.pool);
        let mut out = vec![0.0; self.planes() * cw * ch];
        for dy in 0..p {
            for dx in 0..p {
                let plane = &mut out[(dy * p + dx) * cw * ch..][..cw * ch];
                for y in 0..ch {
                    for x in 0..cw {
                        let (i, j) = ((p * x + dx).min(w - 1), (p * y + dy).min(h - 1));
                        plane[y * cw + x] = fine.get(i, j);
                    }
                }
            }
        }
        out
    }

    /// A prediction back on `fine`'s grid: `predicted` is the net's state after the action
    /// (`[planes, height, width]`, mm) and `encoded` what [`encode`](Self::encode) gave for
    /// `fine`. Heights are clamped at zero.
    pub fn decode(&self, fine: &HeightMap, encoded: &[f32], predicted: &[f32]) -> HeightMap {
        let (cw, ch, cell) = self.dims(fine);
        if !self.subcells {
            let coarse = |values: &[f32]| {
                HeightMap::from_vec(cw, ch, cell, values.iter().map(|v| v.max(0.0)).collect())
                    .expect("planning-grid shape")
            };
            let after = coarse(predicted);
            if self.pool == 1 {
                return after;
            }
            return apply_coarse_change(fine, &coarse(encoded), &after, self.pool);
        }
        let mut out = fine.clone();
        let (w, p) = (fine.width(), self.pool);
        let heights = out.heights_mm_mut();
        for (j, row) in heights.chunks_exact_mut(w).enumerate() {
            for (i, v) in row.iter_mut().enumerate() {
                let plane = (j % p) * p + i % p;
                *v = predicted[(plane * ch + j / p) * cw + i / p].max(0.0);
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ramp(w: usize, h: usize) -> HeightMap {
        let v = (0..w * h)
            .map(|k| (k % 7) as f32 + (k / w) as f32)
            .collect();
        HeightMap::from_vec(w, h, 1.0, v).unwrap()
    }

    #[test]
    fn pooling_keeps_volume_and_averages_blocks() {
        let fine = ramp(64, 48);
        let coarse = pool_mean(&fine, 2);
        assert_eq!(
            (coarse.width(), coarse.height(), coarse.cell_cm()),
            (32, 24, 2.0)
        );
        assert!((coarse.volume_cm3() - fine.volume_cm3()).abs() < 1e-3);
        let block = (fine.get(2, 4) + fine.get(3, 4) + fine.get(2, 5) + fine.get(3, 5)) / 4.0;
        assert_eq!(coarse.get(1, 2), block);
    }

    const ACTION: ScoopDump = ScoopDump {
        start_x_cm: 10.0,
        start_y_cm: 10.0,
        start_angle_deg: 0.0,
        end_x_cm: 20.0,
        end_y_cm: 10.0,
        end_angle_deg: 0.0,
        roll_deg: 0.0,
        dump_x_cm: 40.0,
        dump_y_cm: 20.0,
    };

    /// A model that raises one fine cell by 4 mm and a whole 2 × 2 block by 1 mm.
    struct Raise;

    impl Dynamics for Raise {
        fn name(&self) -> &str {
            "raise"
        }

        fn predict(&self, state: &HeightMap, actions: &[ScoopDump]) -> Vec<Prediction> {
            let mut next = state.clone();
            next.set(5, 3, next.get(5, 3) + 4.0);
            for (i, j) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                next.set(i, j, next.get(i, j) + 1.0);
            }
            let p = Prediction {
                next,
                after_scoop: None,
            };
            vec![p; actions.len()]
        }
    }

    #[test]
    fn a_coarsened_model_keeps_block_changes_and_spreads_finer_ones_over_their_block() {
        let state = ramp(8, 6);
        let coarse = Coarsened::new("raise-2cm", Arc::new(Raise), 2);
        assert_eq!(coarse.name(), "raise-2cm");
        let fine = Raise.predict(&state, &[ACTION]).remove(0).next;
        let seen = coarse.predict(&state, &[ACTION]).remove(0).next;
        // A change the grid can hold passes as it is.
        for (i, j) in [(0, 0), (1, 1)] {
            assert!((seen.get(i, j) - fine.get(i, j)).abs() < 1e-5);
        }
        // One finer than a block is spread over it: the block (4..6, 2..4) rises 1 mm each.
        for (i, j) in [(4, 2), (5, 2), (4, 3), (5, 3)] {
            assert!(
                (seen.get(i, j) - state.get(i, j) - 1.0).abs() < 1e-5,
                "({i}, {j})"
            );
        }
        assert!((seen.volume_cm3() - fine.volume_cm3()).abs() < 1e-4);
    }

    #[test]
    fn partial_blocks_average_what_they_have() {
        let fine = ramp(5, 3);
        let coarse = pool_mean(&fine, 2);
        assert_eq!((coarse.width(), coarse.height()), (3, 2));
        assert_eq!(coarse.get(2, 1), fine.get(4, 2));
    }

    #[test]
    fn a_coarse_change_lands_only_where_it_happened() {
        let fine = ramp(64, 48);
        let before = pool_mean(&fine, 2);
        let mut after = before.clone();
        after.set(10, 10, before.get(10, 10) + 4.0);
        let out = apply_coarse_change(&fine, &before, &after, 2);
        assert_eq!(out.get(20, 20), fine.get(20, 20) + 4.0);
        assert_eq!(out.get(21, 21), fine.get(21, 21) + 4.0);
        assert_eq!(out.get(22, 20), fine.get(22, 20));
        assert!((out.volume_cm3() - fine.volume_cm3() - 4.0 * 4.0 * 0.1).abs() < 1e-3);
        assert_eq!(apply_coarse_change(&fine, &before, &before, 2), fine);
    }

    #[test]
    fn sub_cells_carry_every_fine_cell_through_the_planning_grid() {
        let fine = ramp(64, 48);
        let grid = PlanningGrid::new(2, true);
        let encoded = grid.encode(&fine);
        assert_eq!(encoded.len(), 4 * 32 * 24);
        // Plane dy * 2 + dx holds fine cell (2x + dx, 2y + dy).
        assert_eq!(encoded[(3 * 24 + 5) * 32 + 7], fine.get(15, 11));
        assert_eq!(grid.decode(&fine, &encoded, &encoded), fine);
        // A change to one fine cell lands on that cell alone.
        let mut predicted = encoded.clone();
        predicted[(2 * 24 + 5) * 32 + 7] += 4.0;
        let out = grid.decode(&fine, &encoded, &predicted);
        assert_eq!(out.get(14, 11), fine.get(14, 11) + 4.0);
        assert_eq!(out.get(15, 11), fine.get(15, 11));
        assert_eq!(out.get(14, 10), fine.get(14, 10));
        // A partial block repeats its edge and decodes to the fine shape.
        let odd = ramp(5, 3);
        let encoded = grid.encode(&odd);
        assert_eq!(encoded.len(), 4 * 3 * 2);
        assert_eq!(grid.decode(&odd, &encoded, &encoded), odd);
    }

    #[test]
    fn the_pooled_grid_decodes_as_a_coarse_change() {
        let fine = ramp(64, 48);
        let grid = PlanningGrid::new(2, false);
        assert_eq!(grid.planes(), 1);
        let encoded = grid.encode(&fine);
        let mut predicted = encoded.clone();
        predicted[10 * 32 + 10] += 4.0;
        let coarse = |v: &[f32]| HeightMap::from_vec(32, 24, 2.0, v.to_vec()).unwrap();
        assert_eq!(
            grid.decode(&fine, &encoded, &predicted),
            apply_coarse_change(&fine, &coarse(&encoded), &coarse(&predicted), 2)
        );
        assert_eq!(
            PlanningGrid::new(1, true).planes(),
            1,
            "no sub-cells at pool 1"
        );
    }
}
