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
pub use colormap::viridis;

/// 3 × 5 pixel glyphs for the legend's labels.
fn glyph(ch: char) -> [u8; 5] {
    match ch {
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
    let legend_w = 90;
    let mut canvas = Canvas::new(w + legend_w, h.max(120));
    for j in 0..map.height() {
        for i in 0..map.width() {
            let colour = viridis(map.get(i, j) / max_mm);
            canvas.fill(
                i * scale,
                (map.height() - 1 - j) * scale,
                scale,
                scale,
                colour,
            );
        }
    }
    let (bar_x, bar_w, bar_top, bar_h) = (w + 12, 18, 10, h.saturating_sub(20).max(100));
    for y in 0..bar_h {
        let t = 1.0 - y as f32 / (bar_h - 1) as f32;
        canvas.fill(bar_x, bar_top + y, bar_w, 1, viridis(t));
    }
    for tick in 0..=4 {
        let value = max_mm * tick as f32 / 4.0;
        let y = bar_top + ((1.0 - tick as f32 / 4.0) * (bar_h - 1) as f32) as usize;
        canvas.fill(bar_x + bar_w, y, 4, 1, [20, 20, 20]);
        canvas.text(
            bar_x + bar_w + 6,
            y.saturating_sub(5),
            2,
            &format!("{value:.0}mm"),
        );
    }
    canvas.save(path)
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
