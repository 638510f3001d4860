//! The state: a height-map of media over the tray floor, in millimetres, one value per cell.

use serde::{Deserialize, Serialize};

/// Heights of the media surface above the tray floor, in mm, on a regular grid in the tray
/// frame. Cell `(i, j)` covers x ∈ [i·c, (i+1)·c), y ∈ [j·c, (j+1)·c) for cell size c; values
/// are stored row by row (`j * width + i`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HeightMap {
    width: usize,
    height: usize,
    cell_cm: f32,
    heights_mm: Vec<f32>,
}

impl HeightMap {
    /// An all-zero map of `width × height` cells.
    pub fn zeros(width: usize, height: usize, cell_cm: f32) -> Self {
        Self {
            width,
            height,
            cell_cm,
            heights_mm: vec![0.0; width * height],
        }
    }

    /// Wraps row-major heights; `None` if the length does not match.
    pub fn from_vec(
        width: usize,
        height: usize,
        cell_cm: f32,
        heights_mm: Vec<f32>,
    ) -> Option<Self> {
        (heights_mm.len() == width * height).then_some(Self {
            width,
            height,
            cell_cm,
            heights_mm,
        })
    }

    /// Cells along x.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Cells along y.
    pub fn height(&self) -> usize {
        self.height
    }

    pub fn cell_cm(&self) -> f32 {
        self.cell_cm
    }

    pub fn heights_mm(&self) -> &[f32] {
        &self.heights_mm
    }

    pub fn heights_mm_mut(&mut self) -> &mut [f32] {
        &mut self.heights_mm
    }

    pub fn into_vec(self) -> Vec<f32> {
        self.heights_mm
    }

    /// Height of cell `(i, j)`.
    pub fn get(&self, i: usize, j: usize) -> f32 {
        self.heights_mm[j * self.width + i]
    }

    pub fn set(&mut self, i: usize, j: usize, height_mm: f32) {
        self.heights_mm[j * self.width + i] = height_mm;
    }

    /// Volume of media the map describes.
    pub fn volume_cm3(&self) -> f64 {
        let area_cm2 = f64::from(self.cell_cm) * f64::from(self.cell_cm);
        self.heights_mm.iter().map(|&h| f64::from(h)).sum::<f64>() * 0.1 * area_cm2
    }

    /// Mean absolute difference to another map of the same shape, in mm (the paper's L1).
    pub fn mean_abs_diff_mm(&self, other: &HeightMap) -> f64 {
        assert_eq!(
            (self.width, self.height),
            (other.width, other.height),
            "height-map shapes differ"
        );
        let sum: f64 = self
            .heights_mm
            .iter()
            .zip(&other.heights_mm)
            .map(|(a, b)| f64::from((a - b).abs()))
            .sum();
        sum / self.heights_mm.len() as f64
    }

    pub fn max_mm(&self) -> f32 {
        self.heights_mm.iter().copied().fold(0.0, f32::max)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn indexing_is_row_major_and_volume_counts_every_cell() {
        let mut map = HeightMap::zeros(4, 3, 1.0);
        map.set(3, 2, 10.0);
        assert_eq!(map.heights_mm()[2 * 4 + 3], 10.0);
        assert!((map.volume_cm3() - 1.0).abs() < 1e-9);
        let other = HeightMap::zeros(4, 3, 1.0);
        assert!((map.mean_abs_diff_mm(&other) - 10.0 / 12.0).abs() < 1e-9);
        assert!(HeightMap::from_vec(4, 3, 1.0, vec![0.0; 11]).is_none());
    }
}
