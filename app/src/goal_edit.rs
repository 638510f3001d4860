//! The goal designer's editing operations on a height grid (mm per cell, row-major, row 0 at
//! y = 0). Pure Rust: the browser calls them from pointer events, the tests call them directly.

use crate::wire::Grid;

/// What a brush stroke does.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Brush {
    Raise,
    Lower,
    Smooth,
    Erase,
}

impl Grid {
    /// An empty (flat zero) goal.
    pub fn zeros(width: usize, height: usize, cell_cm: f32) -> Self {
        Self {
            width,
            height,
            cell_cm,
            heights_mm: vec![0.0; width * height],
        }
    }

    /// Volume in cm³ (mm × cm² / 10).
    pub fn volume_cm3(&self) -> f64 {
        let area = f64::from(self.cell_cm) * f64::from(self.cell_cm);
        self.heights_mm.iter().map(|&h| f64::from(h)).sum::<f64>() * area / 10.0
    }

    pub fn max_mm(&self) -> f32 {
        self.heights_mm.iter().copied().fold(0.0, f32::max)
    }

    /// Adds a Gaussian pile of `volume_cm3` centred at (x, y) cm with spread `sigma_cm`.
    pub fn add_pile(&mut self, x_cm: f64, y_cm: f64, sigma_cm: f64, volume_cm3: f64) {
        let sigma = sigma_cm.max(0.5);
        let cell = f64::from(self.cell_cm);
        let mut weights = vec![0.0f64; self.heights_mm.len()];
        for j in 0..self.height {
            for i in 0..self.width {
                let (x, y) = ((i as f64 + 0.5) * cell, (j as f64 + 0.5) * cell);
                let d2 = (x - x_cm).powi(2) + (y - y_cm).powi(2);
                weights[j * self.width + i] = (-d2 / (2.0 * sigma * sigma)).exp();
            }
        }
        let total: f64 = weights.iter().sum::<f64>() * cell * cell / 10.0;
        if total <= 0.0 {
            return;
        }
        for (h, w) in self.heights_mm.iter_mut().zip(weights) {
            *h += (w * volume_cm3 / total) as f32;
        }
    }

    /// One dab of a brush of `radius_cm` at (x, y); `strength_mm` is the peak change.
    pub fn brush(&mut self, brush: Brush, x_cm: f64, y_cm: f64, radius_cm: f64, strength_mm: f32) {
        let cell = f64::from(self.cell_cm);
        let r = radius_cm.max(cell * 0.5);
        let before = self.heights_mm.clone();
        for j in 0..self.height {
            for i in 0..self.width {
                let (x, y) = ((i as f64 + 0.5) * cell, (j as f64 + 0.5) * cell);
                let d = ((x - x_cm).powi(2) + (y - y_cm).powi(2)).sqrt();
                if d > r {
                    continue;
                }
                // A smooth falloff: 1 at the centre, 0 at the rim.
                let falloff = (0.5 + 0.5 * (std::f64::consts::PI * d / r).cos()) as f32;
                let k = j * self.width + i;
                let h = &mut self.heights_mm[k];
                match brush {
                    Brush::Raise => *h += strength_mm * falloff,
                    Brush::Lower => *h = (*h - strength_mm * falloff).max(0.0),
                    // Clears the inner half of the radius, fading out beyond.
                    Brush::Erase => *h *= 1.0 - (2.0 * falloff).min(1.0),
                    Brush::Smooth => {
                        let mut sum = 0.0;
                        let mut n = 0.0;
                        for (di, dj) in [(0i64, 0i64), (-1, 0), (1, 0), (0, -1), (0, 1)] {
                            let (ni, nj) = (i as i64 + di, j as i64 + dj);
                            if ni >= 0
                                && nj >= 0
                                && (ni as usize) < self.width
                                && (nj as usize) < self.height
                            {
                                sum += before[nj as usize * self.width + ni as usize];
                                n += 1.0;
                            }
                        }
                        *h += (sum / n - *h) * falloff;
                    }
                }
            }
        }
    }

    /// Adds another grid of the same shape (a rendered glyph, say).
    pub fn add(&mut self, other: &Grid) {
        if other.width == self.width && other.height == self.height {
            for (h, o) in self.heights_mm.iter_mut().zip(&other.heights_mm) {
                *h += o;
            }
        }
    }

    /// Caps every height at `max_mm` (the tray's wall).
    pub fn clamp(&mut self, max_mm: f32) {
        for h in &mut self.heights_mm {
            *h = h.clamp(0.0, max_mm);
        }
    }

    /// Sets every height to 0.
    pub fn clear(&mut self) {
        self.heights_mm.iter_mut().for_each(|h| *h = 0.0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_pile_has_the_volume_asked_for_and_peaks_where_placed() {
        let mut grid = Grid::zeros(64, 48, 1.0);
        grid.add_pile(20.5, 24.5, 4.0, 500.0);
        assert!(
            (grid.volume_cm3() - 500.0).abs() < 1e-3,
            "{}",
            grid.volume_cm3()
        );
        let peak = grid
            .heights_mm
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.total_cmp(b.1))
            .unwrap()
            .0;
        assert_eq!(
            (peak % 64, peak / 64),
            (20, 24),
            "the cell whose centre it is on"
        );
    }

    #[test]
    fn brushes_raise_lower_smooth_and_erase_locally() {
        let mut grid = Grid::zeros(20, 20, 1.0);
        grid.brush(Brush::Raise, 10.0, 10.0, 3.0, 5.0);
        let raised = grid.volume_cm3();
        assert!(raised > 0.0);
        assert_eq!(grid.heights_mm[0], 0.0, "far cells untouched");
        let peak = grid.max_mm();
        grid.brush(Brush::Smooth, 10.0, 10.0, 3.0, 0.0);
        assert!(grid.max_mm() < peak, "smoothing lowers the peak");
        assert!((grid.volume_cm3() - raised).abs() < raised * 0.2);
        grid.brush(Brush::Lower, 10.0, 10.0, 3.0, 100.0);
        assert!(
            grid.heights_mm.iter().all(|&h| h >= 0.0),
            "never below the floor"
        );
        grid.brush(Brush::Raise, 5.0, 5.0, 2.0, 5.0);
        grid.brush(Brush::Erase, 5.0, 5.0, 4.0, 0.0);
        assert!(grid.heights_mm[4 * 20 + 4] < 1e-3);
        grid.brush(Brush::Raise, 15.0, 15.0, 2.0, 50.0);
        grid.clamp(30.0);
        assert!(grid.max_mm() <= 30.0);
        grid.clear();
        assert_eq!(grid.volume_cm3(), 0.0);
    }
}
