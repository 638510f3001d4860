//! `scoopnet-perception`: what a cell runs on its depth images to estimate the state.
//!
//! Depth image → point cloud (intrinsics) → tray frame (extrinsics) → a height-map of media
//! above the tray floor on the tray's grid. Several frames are fused against noise, cells the
//! camera cannot see (behind the near wall or the divider) are filled from their neighbours,
//! and the divider is masked. Pure functions of the frames and the calibration, so they run
//! the same on live and recorded images.
//!
//! ```
//! use scoopnet_perception::Perceiver;
//! use scoopnet_world::{Cell, SimConfig, Simulator};
//!
//! let mut sim = Simulator::new(SimConfig::default(), 1);
//! let frame = sim.render_clean();
//! let mut perceiver = Perceiver::new(&sim.calibration(), &sim.tray_config());
//! let perceived = perceiver.perceive(&[frame]).unwrap();
//! let truth = sim.height_map();
//! assert!(perceived.mean_abs_error_mm(&truth) < 1.5);
//! ```

use scoopnet_world::{CameraCalibration, DepthFrame, HeightMap, TrayConfig, TrayGrid, Vec3};

/// A frame that does not fit the calibration.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PerceptionError {
    #[error("depth image is {got:?} px, the camera calibration expects {expected:?}")]
    ShapeMismatch {
        got: (u32, u32),
        expected: (u32, u32),
    },
    #[error("depth image holds {got} values, {width} × {height} needs {expected}")]
    BadLength {
        got: usize,
        width: u32,
        height: u32,
        expected: usize,
    },
    #[error("no depth frames to perceive")]
    NoFrames,
}

/// The estimated state.
#[derive(Debug, Clone, PartialEq)]
pub struct Perceived {
    /// Media height above the floor, mm; divider cells are 0.
    pub height_map: HeightMap,
    /// Cells that had depth returns (the rest were filled from neighbours or are the divider).
    pub observed: Vec<bool>,
    /// Cells covered by the divider (masked).
    pub divider: Vec<bool>,
}

impl Perceived {
    /// Mean absolute error against a true height-map over observed cells, mm.
    pub fn mean_abs_error_mm(&self, truth: &HeightMap) -> f64 {
        let (sum, n) = self
            .height_map
            .heights_mm()
            .iter()
            .zip(truth.heights_mm())
            .zip(&self.observed)
            .filter(|(_, observed)| **observed)
            .fold((0.0, 0usize), |(sum, n), ((a, b), _)| {
                (sum + f64::from((a - b).abs()), n + 1)
            });
        if n == 0 { f64::NAN } else { sum / n as f64 }
    }

    /// Fraction of non-divider cells that were observed.
    pub fn observed_fraction(&self) -> f64 {
        let cells = self.divider.iter().filter(|d| !**d).count();
        self.observed.iter().filter(|o| **o).count() as f64 / cells.max(1) as f64
    }
}

/// Points whose position inside a cell is further than this from the centre (as a fraction of
/// the cell size, per axis) are ignored: they are where steps between cells stand. In the
/// cells beside a wall or the divider only the half away from it counts: depth noise moves
/// points along their rays, and the points of a wall's face seen at a slant land a few
/// millimetres inside the tray, at wall heights (without this the far row read 27 to 67 mm
/// over an empty floor).
const INNER_WINDOW: f32 = 0.25;

/// Estimates height-maps from depth frames. Keeps per-pixel ray tables and per-cell
/// accumulators; reuse one per camera.
#[derive(Debug, Clone)]
pub struct Perceiver {
    calibration: CameraCalibration,
    grid: TrayGrid,
    /// Per column: the tray-frame direction components that depend on u.
    col_terms: Vec<[f32; 3]>,
    /// Per row: the components that depend on v (plus the constant term).
    row_terms: Vec<[f32; 3]>,
    origin_cm: [f32; 3],
    sum_z_cm: Vec<f64>,
    count: Vec<u32>,
    /// Per column and per row: the part of the cell (fractions of its size) whose points
    /// count ([`INNER_WINDOW`] about the centre, and only the half away from a wall or the
    /// divider in the cells beside them).
    window_x: Vec<[f32; 2]>,
    window_y: Vec<[f32; 2]>,
}

impl Perceiver {
    pub fn new(calibration: &CameraCalibration, tray: &TrayConfig) -> Self {
        let grid = TrayGrid::new(tray);
        let r = calibration.tray_from_camera.rotation;
        // point_in_tray = z · (R · (rx, ry, 1)) + t, split into the u- and v-dependent parts.
        let col_terms = (0..calibration.width_px)
            .map(|u| {
                let rx = calibration.ray_x(u);
                [
                    (r[0][0] * rx) as f32,
                    (r[1][0] * rx) as f32,
                    (r[2][0] * rx) as f32,
                ]
            })
            .collect();
        let row_terms = (0..calibration.height_px)
            .map(|v| {
                let ry = calibration.ray_y(v);
                [
                    (r[0][1] * ry + r[0][2]) as f32,
                    (r[1][1] * ry + r[1][2]) as f32,
                    (r[2][1] * ry + r[2][2]) as f32,
                ]
            })
            .collect();
        let t = calibration.tray_from_camera.translation_cm;
        let cells = grid.len();
        let (lo, hi) = (0.5 - INNER_WINDOW, 0.5 + INNER_WINDOW);
        let window_x = (0..grid.nx)
            .map(|i| {
                let wall_below = i == 0 || i == grid.divider_hi;
                let wall_above = i + 1 == grid.nx || i + 1 == grid.divider_lo;
                [
                    if wall_below { 0.5 } else { lo },
                    if wall_above { 0.5 } else { hi },
                ]
            })
            .collect();
        let window_y = (0..grid.ny)
            .map(|j| {
                [
                    if j == 0 { 0.5 } else { lo },
                    if j + 1 == grid.ny { 0.5 } else { hi },
                ]
            })
            .collect();
        Self {
            calibration: calibration.clone(),
            grid,
            col_terms,
            row_terms,
            origin_cm: [t.x as f32, t.y as f32, t.z as f32],
            sum_z_cm: vec![0.0; cells],
            count: vec![0; cells],
            window_x,
            window_y,
        }
    }

    /// Forgets accumulated frames.
    pub fn reset(&mut self) {
        self.sum_z_cm.fill(0.0);
        self.count.fill(0);
    }

    fn check(&self, frame: &DepthFrame) -> Result<(), PerceptionError> {
        let expected = (self.calibration.width_px, self.calibration.height_px);
        if (frame.width_px, frame.height_px) != expected {
            return Err(PerceptionError::ShapeMismatch {
                got: (frame.width_px, frame.height_px),
                expected,
            });
        }
        let n = (frame.width_px * frame.height_px) as usize;
        if frame.depth_mm.len() != n {
            return Err(PerceptionError::BadLength {
                got: frame.depth_mm.len(),
                width: frame.width_px,
                height: frame.height_px,
                expected: n,
            });
        }
        Ok(())
    }

    /// Adds one frame's points to the per-cell accumulators.
    pub fn accumulate(&mut self, frame: &DepthFrame) -> Result<(), PerceptionError> {
        self.check(frame)?;
        let inv_cell = 1.0 / self.grid.cell_cm as f32;
        let (nx, ny) = (self.grid.nx, self.grid.ny);
        let width = frame.width_px as usize;
        let [ox, oy, oz] = self.origin_cm;
        for (v, row) in frame.depth_mm.chunks_exact(width).enumerate() {
            let rt = self.row_terms[v];
            for (u, &depth) in row.iter().enumerate() {
                if depth == 0 {
                    continue;
                }
                let z = f32::from(depth) * 0.1;
                let ct = self.col_terms[u];
                let gx = (z * (ct[0] + rt[0]) + ox) * inv_cell;
                let gy = (z * (ct[1] + rt[1]) + oy) * inv_cell;
                if gx < 0.0 || gy < 0.0 {
                    continue;
                }
                let (i, j) = (gx as usize, gy as usize);
                if i >= nx || j >= ny {
                    continue;
                }
                let (fx, fy) = (gx - i as f32, gy - j as f32);
                let [x_lo, x_hi] = self.window_x[i];
                let [y_lo, y_hi] = self.window_y[j];
                if fx < x_lo || fx > x_hi || fy < y_lo || fy > y_hi {
                    continue;
                }
                let height_cm = z * (ct[2] + rt[2]) + oz;
                let k = j * nx + i;
                self.sum_z_cm[k] += f64::from(height_cm);
                self.count[k] += 1;
            }
        }
        Ok(())
    }

    /// The height-map from everything accumulated so far.
    pub fn finish(&self) -> Perceived {
        let (nx, ny) = (self.grid.nx, self.grid.ny);
        let mut heights = vec![0.0f32; nx * ny];
        let mut known = vec![false; nx * ny];
        let mut divider = vec![false; nx * ny];
        for j in 0..ny {
            for i in 0..nx {
                let k = j * nx + i;
                if self.grid.half_of_column(i).is_none() {
                    divider[k] = true;
                    known[k] = true;
                    continue;
                }
                if self.count[k] > 0 {
                    let mean_mm = self.sum_z_cm[k] / f64::from(self.count[k]) * 10.0;
                    heights[k] = mean_mm.max(0.0) as f32;
                    known[k] = true;
                }
            }
        }
        let observed: Vec<bool> = known.iter().zip(&divider).map(|(k, d)| *k && !*d).collect();
        fill_from_neighbours(&mut heights, &mut known, &divider, nx, ny);
        let height_map =
            HeightMap::from_vec(nx, ny, self.grid.cell_cm as f32, heights).expect("grid shape");
        Perceived {
            height_map,
            observed,
            divider,
        }
    }

    /// Fuses `frames` into one height-map.
    pub fn perceive(&mut self, frames: &[DepthFrame]) -> Result<Perceived, PerceptionError> {
        if frames.is_empty() {
            return Err(PerceptionError::NoFrames);
        }
        self.reset();
        for frame in frames {
            self.accumulate(frame)?;
        }
        Ok(self.finish())
    }
}

/// Fills unknown cells with the mean of their known 8-neighbours, layer by layer inward.
/// Divider cells are neither sources nor targets.
fn fill_from_neighbours(
    heights: &mut [f32],
    known: &mut [bool],
    divider: &[bool],
    nx: usize,
    ny: usize,
) {
    let mut frontier: Vec<usize> = Vec::new();
    loop {
        frontier.clear();
        let mut values = Vec::new();
        for j in 0..ny {
            for i in 0..nx {
                let k = j * nx + i;
                if known[k] {
                    continue;
                }
                let (mut sum, mut n) = (0.0f32, 0u32);
                for dj in -1i64..=1 {
                    for di in -1i64..=1 {
                        let (ni, nj) = (i as i64 + di, j as i64 + dj);
                        if (di, dj) == (0, 0)
                            || ni < 0
                            || nj < 0
                            || ni >= nx as i64
                            || nj >= ny as i64
                        {
                            continue;
                        }
                        let kn = nj as usize * nx + ni as usize;
                        if known[kn] && !divider[kn] {
                            sum += heights[kn];
                            n += 1;
                        }
                    }
                }
                if n > 0 {
                    frontier.push(k);
                    values.push(sum / n as f32);
                }
            }
        }
        if frontier.is_empty() {
            return;
        }
        for (&k, &value) in frontier.iter().zip(&values) {
            heights[k] = value;
            known[k] = true;
        }
    }
}

/// The frame's points in the tray frame (cm), for visualisation; pixels without a return are
/// skipped.
pub fn point_cloud(frame: &DepthFrame, calibration: &CameraCalibration) -> Vec<Vec3> {
    let mut points = Vec::new();
    for v in 0..frame.height_px {
        let ry = calibration.ray_y(v);
        for u in 0..frame.width_px {
            let depth = frame.get(u, v);
            if depth == 0 {
                continue;
            }
            let z = f64::from(depth) * 0.1;
            let in_camera = Vec3::new(calibration.ray_x(u) * z, ry * z, z);
            points.push(calibration.tray_from_camera.transform(in_camera));
        }
    }
    points
}
