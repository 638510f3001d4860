//! Colour maps shared by the browser's canvases and the server's PNGs, and the pixel buffers
//! the canvases draw. Pure Rust: tested on the host.

/// Samples of the viridis colour map (perceptually uniform), interpolated linearly.
const VIRIDIS: [[f32; 3]; 9] = [
    [68.0, 1.0, 84.0],
    [71.0, 44.0, 122.0],
    [59.0, 81.0, 139.0],
    [44.0, 113.0, 142.0],
    [33.0, 144.0, 141.0],
    [39.0, 173.0, 129.0],
    [92.0, 200.0, 99.0],
    [170.0, 220.0, 50.0],
    [253.0, 231.0, 37.0],
];

/// Blue, white, red: a diverging map for differences (under the goal blue, over it red).
const DIVERGING: [[f32; 3]; 5] = [
    [33.0, 102.0, 172.0],
    [146.0, 197.0, 222.0],
    [247.0, 247.0, 247.0],
    [244.0, 165.0, 130.0],
    [178.0, 24.0, 43.0],
];

fn sample(table: &[[f32; 3]], t: f32) -> [u8; 3] {
    let t = if t.is_finite() {
        t.clamp(0.0, 1.0)
    } else {
        0.0
    } * (table.len() - 1) as f32;
    let k = (t.floor() as usize).min(table.len() - 2);
    let f = t - k as f32;
    std::array::from_fn(|c| (table[k][c] * (1.0 - f) + table[k + 1][c] * f).round() as u8)
}

/// The viridis colour of `t` ∈ [0, 1].
pub fn viridis(t: f32) -> [u8; 3] {
    sample(&VIRIDIS, t)
}

/// The diverging colour of `t` ∈ [-1, 1] (0 is white).
pub fn diverging(t: f32) -> [u8; 3] {
    sample(&DIVERGING, (t + 1.0) / 2.0)
}

/// How values become colours.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Scale {
    /// Viridis from 0 to `max`.
    Sequential { max: f32 },
    /// Diverging from −`span` (blue) to +`span` (red).
    Diverging { span: f32 },
    /// Grey from `near` (white) to `far` (black); 0 (no return) is drawn dark red.
    Depth { near: f32, far: f32 },
}

impl Scale {
    pub fn colour(&self, value: f32) -> [u8; 3] {
        match *self {
            Scale::Sequential { max } => viridis(value / max.max(1e-6)),
            Scale::Diverging { span } => diverging(value / span.max(1e-6)),
            Scale::Depth { near, far } => {
                if value <= 0.0 {
                    return [36, 40, 52];
                }
                let t = ((value - near) / (far - near).max(1e-6)).clamp(0.0, 1.0);
                let g = (235.0 - 215.0 * t).round() as u8;
                [g, g, g]
            }
        }
    }
}

/// RGBA pixels of a row-major grid (row 0 first), flipped so that row 0 is at the bottom (the
/// tray's y axis points up, as in the server's PNGs). Depth images keep row 0 at the top.
pub fn grid_rgba(values: &[f32], width: usize, height: usize, scale: Scale, y_up: bool) -> Vec<u8> {
    let mut out = vec![255u8; width * height * 4];
    for j in 0..height {
        let row = if y_up { height - 1 - j } else { j };
        for i in 0..width {
            let [r, g, b] = scale.colour(values[j * width + i]);
            let k = (row * width + i) * 4;
            out[k] = r;
            out[k + 1] = g;
            out[k + 2] = b;
        }
    }
    out
}

/// Rounded legend ticks from 0 to `max`: 0, max/4, ..., max.
pub fn legend_ticks(max: f32) -> [f32; 5] {
    std::array::from_fn(|k| max * k as f32 / 4.0)
}

/// The one height scale of the app: every height-map on every page (live tiles, the cell
/// view, goal thumbnails, the designer, previews, replays) is drawn on 0 to this many mm, so
/// a colour means the same height everywhere. 80 mm holds the levelled bed (32 mm), the
/// pile task's pile (44 mm) and most drawn goals below saturation; taller cells (up to the
/// 100 mm walls) read as the top colour.
pub const HEIGHT_SCALE_MM: f32 = 80.0;

/// `#rrggbb`.
pub fn hex([r, g, b]: [u8; 3]) -> String {
    format!("#{r:02x}{g:02x}{b:02x}")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn viridis_runs_from_purple_to_yellow_and_clamps() {
        assert_eq!(viridis(0.0), [68, 1, 84]);
        assert_eq!(viridis(1.0), [253, 231, 37]);
        assert_eq!(viridis(-3.0), viridis(0.0));
        assert_eq!(viridis(f32::NAN), viridis(0.0));
        // Perceptually uniform maps get brighter all the way.
        let luma = |[r, g, b]: [u8; 3]| {
            0.2126 * f32::from(r) + 0.7152 * f32::from(g) + 0.0722 * f32::from(b)
        };
        let mut last = -1.0;
        for k in 0..=20 {
            let l = luma(viridis(k as f32 / 20.0));
            assert!(l > last, "luma falls at {k}");
            last = l;
        }
    }

    #[test]
    fn diverging_is_white_at_zero_blue_under_red_over() {
        assert_eq!(diverging(0.0), [247, 247, 247]);
        let (under, over) = (diverging(-1.0), diverging(1.0));
        assert!(under[2] > under[0] && over[0] > over[2]);
    }

    #[test]
    fn grids_flip_so_row_zero_is_at_the_bottom() {
        let values = [0.0, 0.0, 10.0, 10.0];
        let pixels = grid_rgba(&values, 2, 2, Scale::Sequential { max: 10.0 }, true);
        // The top-left pixel is row 1 of the grid (10 mm: yellow).
        assert_eq!(&pixels[..4], &[253, 231, 37, 255]);
        assert_eq!(&pixels[8..12], &[68, 1, 84, 255]);
        let depth = grid_rgba(
            &values,
            2,
            2,
            Scale::Depth {
                near: 0.0,
                far: 10.0,
            },
            false,
        );
        assert_eq!(&depth[..4], &[36, 40, 52, 255], "no return");
    }

    #[test]
    fn the_legend_ticks_divide_the_one_scale_evenly() {
        assert_eq!(legend_ticks(40.0), [0.0, 10.0, 20.0, 30.0, 40.0]);
        assert_eq!(legend_ticks(HEIGHT_SCALE_MM), [0.0, 20.0, 40.0, 60.0, 80.0]);
        assert_eq!(hex([255, 0, 16]), "#ff0010");
    }
}
