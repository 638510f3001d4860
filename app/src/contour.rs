//! Contour lines of a grid (marching squares), for drawing a goal over the live height-map.

/// A line segment in grid coordinates (cell centres at i + 0.5, j + 0.5; y up).
pub type Segment = ((f32, f32), (f32, f32));

/// The segments where the grid crosses `level`. Cell values sit at cell centres; each square of
/// four neighbouring centres contributes 0, 1 or 2 segments, interpolated along its edges.
pub fn contour(values: &[f32], width: usize, height: usize, level: f32) -> Vec<Segment> {
    let mut out = Vec::new();
    if width < 2 || height < 2 || values.len() != width * height {
        return out;
    }
    let at = |i: usize, j: usize| values[j * width + i];
    for j in 0..height - 1 {
        for i in 0..width - 1 {
            // Corners counter-clockwise from bottom-left.
            let corners = [
                (i as f32 + 0.5, j as f32 + 0.5, at(i, j)),
                (i as f32 + 1.5, j as f32 + 0.5, at(i + 1, j)),
                (i as f32 + 1.5, j as f32 + 1.5, at(i + 1, j + 1)),
                (i as f32 + 0.5, j as f32 + 1.5, at(i, j + 1)),
            ];
            let mut crossings = Vec::with_capacity(4);
            for e in 0..4 {
                let (x0, y0, v0) = corners[e];
                let (x1, y1, v1) = corners[(e + 1) % 4];
                if (v0 >= level) != (v1 >= level) {
                    let t = (level - v0) / (v1 - v0);
                    crossings.push((x0 + t * (x1 - x0), y0 + t * (y1 - y0)));
                }
            }
            match crossings.len() {
                2 => out.push((crossings[0], crossings[1])),
                // A saddle: pair the crossings by the square's mean.
                4 => {
                    let mean = corners.iter().map(|c| c.2).sum::<f32>() / 4.0;
                    let above_first = corners[0].2 >= level;
                    if (mean >= level) == above_first {
                        out.push((crossings[0], crossings[3]));
                        out.push((crossings[1], crossings[2]));
                    } else {
                        out.push((crossings[0], crossings[1]));
                        out.push((crossings[2], crossings[3]));
                    }
                }
                _ => {}
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_bump_gives_a_closed_ring_around_its_centre() {
        let (w, h) = (9, 9);
        let values: Vec<f32> = (0..w * h)
            .map(|k| {
                let (i, j) = ((k % w) as f32 - 4.0, (k / w) as f32 - 4.0);
                10.0 * (-(i * i + j * j) / 8.0).exp()
            })
            .collect();
        let segments = contour(&values, w, h, 5.0);
        assert!(segments.len() >= 8, "{} segments", segments.len());
        // Every point lies near the circle where the bump is 5 mm: r = sqrt(8 ln 2) ≈ 2.35.
        for &(a, b) in &segments {
            for (x, y) in [a, b] {
                let r = ((x - 4.5).powi(2) + (y - 4.5).powi(2)).sqrt();
                assert!((r - 2.35).abs() < 0.35, "point at r = {r}");
            }
        }
        assert!(
            contour(&values, w, h, 50.0).is_empty(),
            "no contour above the peak"
        );
        assert!(
            contour(&values[..5], w, h, 5.0).is_empty(),
            "a wrong size draws nothing"
        );
    }
}
