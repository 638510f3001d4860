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

/// The designer's undo and redo: the grids before each edit, at most `limit` of them (the
/// oldest go first). An edit records the grid it starts from; undo swaps back.
#[derive(Debug, Clone, Default)]
pub struct History {
    undo: Vec<Grid>,
    redo: Vec<Grid>,
    limit: usize,
}

impl History {
    pub fn new(limit: usize) -> Self {
        Self {
            undo: Vec::new(),
            redo: Vec::new(),
            limit: limit.max(1),
        }
    }

    /// An edit is about to change `before`: it can be undone, and what was undone can no
    /// longer be redone.
    pub fn record(&mut self, before: &Grid) {
        if self.undo.len() == self.limit {
            self.undo.remove(0);
        }
        self.undo.push(before.clone());
        self.redo.clear();
    }

    /// The grid before the last edit (`current` becomes redoable), if any.
    pub fn undo(&mut self, current: &Grid) -> Option<Grid> {
        let previous = self.undo.pop()?;
        self.redo.push(current.clone());
        Some(previous)
    }

    /// The grid the last undo left (`current` becomes undoable again), if any.
    pub fn redo(&mut self, current: &Grid) -> Option<Grid> {
        let next = self.redo.pop()?;
        self.undo.push(current.clone());
        Some(next)
    }

    pub fn can_undo(&self) -> bool {
        !self.undo.is_empty()
    }

    pub fn can_redo(&self) -> bool {
        !self.redo.is_empty()
    }
}

/// `text` as one URL path segment: every byte but the unreserved ones (letters, digits,
/// `-._~`) percent-encoded, so "my goal/../x" stays one name (which the server may refuse)
/// instead of becoming another path.
pub fn path_segment(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for byte in text.bytes() {
        if byte.is_ascii_alphanumeric() || b"-._~".contains(&byte) {
            out.push(char::from(byte));
        } else {
            out.push_str(&format!("%{byte:02X}"));
        }
    }
    out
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

    #[test]
    fn undo_and_redo_walk_the_edits_and_a_new_edit_drops_the_redos() {
        let mut history = History::new(3);
        let mut grid = Grid::zeros(4, 4, 1.0);
        let states: Vec<Grid> = (1..=4)
            .map(|k| {
                history.record(&grid);
                grid.heights_mm[0] = k as f32;
                grid.clone()
            })
            .collect();
        // Only the last three edits can be undone.
        let back = history.undo(&grid).unwrap();
        assert_eq!(back, states[2]);
        let back = history.undo(&back).unwrap();
        assert_eq!(back, states[1]);
        let back = history.undo(&back).unwrap();
        assert_eq!(back, states[0]);
        assert!(history.undo(&back).is_none() && !history.can_undo());
        let forward = history.redo(&back).unwrap();
        assert_eq!(forward, states[1]);
        assert!(history.can_redo());
        history.record(&forward);
        assert!(!history.can_redo(), "a new edit forgets the undone ones");
    }

    #[test]
    fn names_become_one_path_segment() {
        assert_eq!(path_segment("pile-2_b"), "pile-2_b");
        assert_eq!(path_segment("my goal/../x"), "my%20goal%2F..%2Fx");
        assert_eq!(path_segment("é"), "%C3%A9");
    }
}
