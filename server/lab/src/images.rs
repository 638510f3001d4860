//! PNG renderings for people: height-maps in a perceptually uniform colour map with a legend
//! in mm, and depth images.

use std::path::Path;

use scoopnet_goals::files::write_png;
use scoopnet_models::ActionMap;
use scoopnet_world::{DepthFrame, HeightMap};

/// The colour maps of the browser's canvases, compiled in from the `app` crate's own source
/// file (which needs nothing but `core`), so that every height-map image uses the browser's
/// colours without this crate linking Leptos.
#[path = "../../../app/src/colormap.rs"]
#[allow(dead_code)]
mod colormap;
pub use colormap::{HEIGHT_SCALE_MM, viridis};

/// 3 × 5 pixel glyphs for the legend's and the strips' labels (capitals for words; `m` is
/// the lowercase of "mm").
fn glyph(ch: char) -> [u8; 5] {
    match ch {
        'A' => [2, 5, 7, 5, 5],
        'B' => [6, 5, 6, 5, 6],
        'C' => [3, 4, 4, 4, 3],
        'D' => [6, 5, 5, 5, 6],
        'E' => [7, 4, 6, 4, 7],
        'F' => [7, 4, 6, 4, 4],
        'G' => [3, 4, 5, 5, 3],
        'H' => [5, 5, 7, 5, 5],
        'I' => [7, 2, 2, 2, 7],
        'J' => [1, 1, 1, 5, 2],
        'K' => [5, 5, 6, 5, 5],
        'L' => [4, 4, 4, 4, 7],
        'M' => [5, 7, 7, 5, 5],
        'N' => [6, 5, 5, 5, 5],
        'O' => [2, 5, 5, 5, 2],
        'P' => [6, 5, 6, 4, 4],
        'Q' => [2, 5, 5, 6, 3],
        'R' => [6, 5, 6, 5, 5],
        'S' => [3, 4, 2, 1, 6],
        'T' => [7, 2, 2, 2, 2],
        'U' => [5, 5, 5, 5, 7],
        'V' => [5, 5, 5, 5, 2],
        'W' => [5, 5, 7, 7, 5],
        'X' => [5, 5, 2, 5, 5],
        'Y' => [5, 5, 2, 2, 2],
        'Z' => [7, 1, 2, 4, 7],
        '-' => [0, 0, 7, 0, 0],
        '&' => [2, 5, 2, 5, 3],
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 7, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 1, 1],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        'm' => [0, 0, 7, 7, 5],
        '.' => [0, 0, 0, 0, 2],
        _ => [0; 5],
    }
}

struct Canvas {
    width: usize,
    height: usize,
    rgb: Vec<u8>,
}

impl Canvas {
    fn new(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            rgb: vec![255; width * height * 3],
        }
    }

    fn fill(&mut self, x: usize, y: usize, w: usize, h: usize, colour: [u8; 3]) {
        for yy in y..(y + h).min(self.height) {
            for xx in x..(x + w).min(self.width) {
                let p = (yy * self.width + xx) * 3;
                self.rgb[p..p + 3].copy_from_slice(&colour);
            }
        }
    }

    fn text(&mut self, x: usize, y: usize, scale: usize, text: &str) {
        for (n, ch) in text.chars().enumerate() {
            for (row, bits) in glyph(ch).iter().enumerate() {
                for col in 0..3 {
                    if bits & (4 >> col) != 0 {
                        self.fill(
                            x + (n * 4 + col) * scale,
                            y + row * scale,
                            scale,
                            scale,
                            [20, 20, 20],
                        );
                    }
                }
            }
        }
    }

    fn save(&self, path: &Path) -> anyhow::Result<()> {
        write_png(
            path,
            self.width as u32,
            self.height as u32,
            png::ColorType::Rgb,
            png::BitDepth::Eight,
            &self.rgb,
        )
    }
}

/// A depth-frame-sized greyscale image.
fn write_grey(
    path: &Path,
    frame: &DepthFrame,
    depth: png::BitDepth,
    data: &[u8],
) -> anyhow::Result<()> {
    write_png(
        path,
        frame.width_px,
        frame.height_px,
        png::ColorType::Grayscale,
        depth,
        data,
    )
}

/// A height-map, `scale` pixels per cell, y up (as seen from above), with a colour bar and
/// labels in mm on the right.
pub fn save_height_map(
    map: &HeightMap,
    max_mm: f32,
    scale: usize,
    path: &Path,
) -> anyhow::Result<()> {
    let (w, h) = (map.width() * scale, map.height() * scale);
    let mut canvas = Canvas::new(w + LEGEND_W, h.max(120));
    canvas.height_map(map, 0, 0, scale, max_mm);
    canvas.colour_bar(w + 12, 10, h.saturating_sub(20).max(100), max_mm);
    canvas.save(path)
}

/// The width a colour bar and its labels take.
const LEGEND_W: usize = 90;

/// Height-maps side by side on one colour scale, each under its label (e.g. a task's goal,
/// then each model's final state), with one colour bar.
pub fn save_strip(
    panels: &[(String, &HeightMap)],
    max_mm: f32,
    scale: usize,
    path: &Path,
) -> anyhow::Result<()> {
    let (w, h) = panels
        .first()
        .map_or((0, 0), |(_, m)| (m.width() * scale, m.height() * scale));
    let (gap, label_h) = (12, 24);
    let width = panels.len() * (w + gap) + LEGEND_W;
    let mut canvas = Canvas::new(width, label_h + h.max(120));
    for (k, (label, map)) in panels.iter().enumerate() {
        let x = k * (w + gap);
        canvas.text(x, 4, 3, &label.to_uppercase());
        canvas.height_map(map, x, label_h, scale, max_mm);
    }
    let bar_x = panels.len() * (w + gap) + 4;
    canvas.colour_bar(bar_x, label_h + 10, h.saturating_sub(20).max(100), max_mm);
    canvas.save(path)
}

impl Canvas {
    /// `map` in viridis from 0 to `max_mm`, `scale` pixels per cell, its top-left at (x0, y0)
    /// (y up in the tray, so its last row is drawn first).
    fn height_map(&mut self, map: &HeightMap, x0: usize, y0: usize, scale: usize, max_mm: f32) {
        for j in 0..map.height() {
            for i in 0..map.width() {
                let colour = viridis(map.get(i, j) / max_mm);
                let y = y0 + (map.height() - 1 - j) * scale;
                self.fill(x0 + i * scale, y, scale, scale, colour);
            }
        }
    }

    /// A vertical viridis bar, 0 mm at the bottom, with five labelled ticks.
    fn colour_bar(&mut self, x: usize, top: usize, height: usize, max_mm: f32) {
        let width = 18;
        for y in 0..height {
            let t = 1.0 - y as f32 / (height - 1) as f32;
            self.fill(x, top + y, width, 1, viridis(t));
        }
        for tick in 0..=4 {
            let value = max_mm * tick as f32 / 4.0;
            let y = top + ((1.0 - tick as f32 / 4.0) * (height - 1) as f32) as usize;
            self.fill(x + width, y, 4, 1, [20, 20, 20]);
            self.text(
                x + width + 6,
                y.saturating_sub(5),
                2,
                &format!("{value:.0}mm"),
            );
        }
    }
}

/// A depth image as 8-bit grey (near bright, far dark, no return black).
pub fn save_depth_preview(frame: &DepthFrame, path: &Path) -> anyhow::Result<()> {
    let valid = frame.depth_mm.iter().copied().filter(|&d| d > 0);
    let (lo, hi) = valid.fold((u16::MAX, 0), |(lo, hi), d| (lo.min(d), hi.max(d)));
    let span = f32::from(hi.saturating_sub(lo).max(1));
    let grey: Vec<u8> = frame
        .depth_mm
        .iter()
        .map(|&d| {
            if d == 0 {
                0
            } else {
                (255.0 - 215.0 * f32::from(d - lo) / span) as u8
            }
        })
        .collect();
    write_grey(path, frame, png::BitDepth::Eight, &grey)
}

/// A depth image as 16-bit grey PNG, values in mm (what depth tools expect).
pub fn save_depth_mm(frame: &DepthFrame, path: &Path) -> anyhow::Result<()> {
    let bytes: Vec<u8> = frame
        .depth_mm
        .iter()
        .flat_map(|d| d.to_be_bytes())
        .collect();
    write_grey(path, frame, png::BitDepth::Sixteen, &bytes)
}

/// An action map's line and dump dot as RGB (channels 0–2), `scale` pixels per cell, y up,
/// with the three tiled angle channels as grey bars underneath.
pub fn save_action_map(map: &ActionMap, scale: usize, path: &Path) -> anyhow::Result<()> {
    let (w, h) = (map.width * scale, map.height * scale);
    let bar_h = 3 * scale;
    let mut canvas = Canvas::new(w, h + 3 * (bar_h + scale));
    canvas.fill(0, 0, w, h, [0, 0, 0]);
    for j in 0..map.height {
        for i in 0..map.width {
            let colour =
                [0, 1, 2].map(|c| (map.get(c, i, j).clamp(0.0, 1.0) * 255.0).round() as u8);
            if colour != [0, 0, 0] {
                canvas.fill(
                    i * scale,
                    (map.height - 1 - j) * scale,
                    scale,
                    scale,
                    colour,
                );
            }
        }
    }
    for (n, c) in (3..6).enumerate() {
        // Angles are in [-1, 1] (roll in [0, 1]): mid-grey is 0.
        let grey = ((map.get(c, 0, 0) * 0.5 + 0.5).clamp(0.0, 1.0) * 255.0).round() as u8;
        canvas.fill(0, h + scale + n * (bar_h + scale), w, bar_h, [grey; 3]);
    }
    canvas.save(path)
}
