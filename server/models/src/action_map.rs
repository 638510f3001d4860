//! The action map (paper §3.1): the 9 action parameters drawn as 6 channels aligned with the
//! height-map, so a fully-convolutional network sees them in the state's own coordinates.

use scoopnet_world::{ANGLE_RANGE_DEG, ROLL_RANGE_DEG, ScoopDump};

/// Channels: red, green (the line from start to end, red fading to green along it), blue (a
/// dot at the dump location), then the start angle, end angle and roll, each tiled over the
/// whole map.
pub const ACTION_CHANNELS: usize = 6;

/// An action map: `[channel][row j][column i]`, row-major per channel.
#[derive(Debug, Clone, PartialEq)]
pub struct ActionMap {
    pub width: usize,
    pub height: usize,
    /// `ACTION_CHANNELS * height * width` values.
    pub data: Vec<f32>,
}

impl ActionMap {
    /// Draws `action` on a `width × height` grid of `cell_cm` cells.
    ///
    /// - Every cell the segment from start to end passes through gets red = 1 − t and
    ///   green = t, where t ∈ [0, 1] is where the cell's centre projects onto the segment.
    /// - The cell holding the dump location gets blue = 1.
    /// - Angles are normalised: start and end angle / 45° ∈ [−1, 1], roll / 90° ∈ [0, 1].
    pub fn render(action: &ScoopDump, width: usize, height: usize, cell_cm: f64) -> Self {
        let mut data = vec![0.0; ACTION_CHANNELS * width * height];
        draw(action, width, height, cell_cm, &mut data);
        Self {
            width,
            height,
            data,
        }
    }

    /// The values of channel `c`.
    pub fn channel(&self, c: usize) -> &[f32] {
        let n = self.width * self.height;
        &self.data[c * n..(c + 1) * n]
    }

    /// The value at channel `c`, cell `(i, j)`.
    pub fn get(&self, c: usize, i: usize, j: usize) -> f32 {
        self.data[(c * self.height + j) * self.width + i]
    }

    /// Writes one action map into a `[6, height, width]` slice (for batching into tensors).
    pub fn write(action: &ScoopDump, width: usize, height: usize, cell_cm: f64, out: &mut [f32]) {
        assert_eq!(
            out.len(),
            ACTION_CHANNELS * width * height,
            "action map slice has the wrong length"
        );
        out.fill(0.0);
        draw(action, width, height, cell_cm, out);
    }
}

/// Draws into a zeroed `[6, h, w]` slice.
fn draw(action: &ScoopDump, w: usize, h: usize, cell_cm: f64, data: &mut [f32]) {
    let n = w * h;
    let cell_of = |x: f64, y: f64| -> Option<(usize, usize)> {
        let (i, j) = ((x / cell_cm).floor(), (y / cell_cm).floor());
        (i >= 0.0 && j >= 0.0 && (i as usize) < w && (j as usize) < h)
            .then_some((i as usize, j as usize))
    };
    let (sx, sy, ex, ey) = (
        action.start_x_cm,
        action.start_y_cm,
        action.end_x_cm,
        action.end_y_cm,
    );
    let (dx, dy) = (ex - sx, ey - sy);
    let length_sq = dx * dx + dy * dy;
    let length = length_sq.sqrt();
    // Walk the segment in quarter-cell steps; colour each visited cell once by where its
    // centre projects onto the segment.
    let steps = ((length / cell_cm) * 4.0).ceil().max(1.0) as usize;
    for s in 0..=steps {
        let f = s as f64 / steps as f64;
        let Some((i, j)) = cell_of(sx + dx * f, sy + dy * f) else {
            continue;
        };
        let t = if length_sq > 0.0 {
            let (cx, cy) = ((i as f64 + 0.5) * cell_cm, (j as f64 + 0.5) * cell_cm);
            (((cx - sx) * dx + (cy - sy) * dy) / length_sq).clamp(0.0, 1.0)
        } else {
            0.0
        };
        let k = j * w + i;
        data[k] = (1.0 - t) as f32;
        data[n + k] = t as f32;
    }
    if let Some((i, j)) = cell_of(action.dump_x_cm, action.dump_y_cm) {
        data[2 * n + j * w + i] = 1.0;
    }
    let angle_scale = ANGLE_RANGE_DEG.1;
    let tiles = [
        (action.start_angle_deg / angle_scale) as f32,
        (action.end_angle_deg / angle_scale) as f32,
        (action.roll_deg / ROLL_RANGE_DEG.1) as f32,
    ];
    for (c, value) in tiles.into_iter().enumerate() {
        data[(3 + c) * n..(4 + c) * n].fill(value);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn action(start: (f64, f64), end: (f64, f64), dump: (f64, f64)) -> ScoopDump {
        ScoopDump {
            start_x_cm: start.0,
            start_y_cm: start.1,
            start_angle_deg: 22.5,
            end_x_cm: end.0,
            end_y_cm: end.1,
            end_angle_deg: -45.0,
            roll_deg: 45.0,
            dump_x_cm: dump.0,
            dump_y_cm: dump.1,
        }
    }

    #[test]
    fn a_horizontal_line_fades_from_red_to_green_cell_by_cell() {
        let map = ActionMap::render(&action((2.5, 3.5), (12.5, 3.5), (40.2, 20.9)), 64, 48, 1.0);
        for i in 2..=12 {
            let t = (i - 2) as f32 / 10.0;
            assert!((map.get(0, i, 3) - (1.0 - t)).abs() < 1e-6, "red at {i}");
            assert!((map.get(1, i, 3) - t).abs() < 1e-6, "green at {i}");
        }
        // Nothing before the start, after the end, or off the line.
        assert_eq!(map.get(0, 1, 3), 0.0);
        assert_eq!(map.get(1, 13, 3), 0.0);
        assert_eq!(map.get(0, 7, 4), 0.0);
        let lit: usize = map
            .channel(0)
            .iter()
            .zip(map.channel(1))
            .filter(|(r, g)| **r + **g > 0.0)
            .count();
        assert_eq!(lit, 11);
    }

    #[test]
    fn the_dump_is_one_blue_cell_and_angles_are_tiled_normalised() {
        let map = ActionMap::render(&action((2.5, 3.5), (12.5, 3.5), (40.2, 20.9)), 64, 48, 1.0);
        assert_eq!(map.get(2, 40, 20), 1.0);
        assert_eq!(map.channel(2).iter().filter(|b| **b != 0.0).count(), 1);
        assert!(map.channel(3).iter().all(|v| *v == 0.5));
        assert!(map.channel(4).iter().all(|v| *v == -1.0));
        assert!(map.channel(5).iter().all(|v| *v == 0.5));
    }

    #[test]
    fn a_diagonal_line_is_connected_and_write_matches_render() {
        let a = action((0.5, 0.5), (20.5, 10.5), (63.9, 47.9));
        let map = ActionMap::render(&a, 64, 48, 1.0);
        assert_eq!(map.get(0, 0, 0), 1.0);
        assert_eq!(map.get(1, 20, 10), 1.0);
        assert_eq!(map.get(2, 63, 47), 1.0);
        let mut out = vec![9.0; ACTION_CHANNELS * 64 * 48];
        ActionMap::write(&a, 64, 48, 1.0, &mut out);
        assert_eq!(out, map.data);
    }
}
