//! The planning grid: a net may see the 1 cm state grid pooled into coarser cells
//! ([`NetConfig::pool`](crate::nets::NetConfig)), which makes every conv `pool²` times cheaper.
//! A prediction made on the coarse grid comes back to the fine grid as a *change*, so cells the
//! action did not touch keep their full-resolution heights.

use scoopnet_world::HeightMap;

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
}
