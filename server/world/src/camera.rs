//! The depth camera: a pinhole model and a renderer of 16-bit depth images of the tray.
//!
//! Each pixel's depth is the first intersection of its ray with the scene (media surface,
//! floor, divider, walls), computed primitive by primitive: every face is an axis-aligned
//! rectangle in the tray frame, projected into the image, and each covered pixel intersects its
//! own ray with the face's plane, keeping the nearest hit (a z-buffer). That gives the same
//! image as marching each ray through the height field, at a fraction of the cost. The black
//! catch tray around the tray returns nothing (depth 0), like real black surfaces under
//! structured light.

use serde::{Deserialize, Serialize};

use crate::config::{CameraConfig, DepthNoiseConfig, TrayConfig};
use crate::geometry::{Pose, Vec3};
use crate::rng::SimRng;
use crate::tray::Tray;

/// What perception needs to know about the camera.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraCalibration {
    pub width_px: u32,
    pub height_px: u32,
    pub fx_px: f64,
    pub fy_px: f64,
    pub cx_px: f64,
    pub cy_px: f64,
    /// `point_in_tray = tray_from_camera * point_in_camera` (cm; OpenCV camera axes).
    pub tray_from_camera: Pose,
}

impl CameraCalibration {
    pub fn from_config(camera: &CameraConfig) -> Self {
        Self {
            width_px: camera.width_px,
            height_px: camera.height_px,
            fx_px: camera.fx_px,
            fy_px: camera.fy_px,
            cx_px: camera.cx_px,
            cy_px: camera.cy_px,
            tray_from_camera: camera.tray_from_camera,
        }
    }

    /// Ray direction (z = 1) through the centre of pixel column `u`: its x component.
    pub fn ray_x(&self, u: u32) -> f64 {
        (f64::from(u) - self.cx_px) / self.fx_px
    }

    /// Ray direction (z = 1) through the centre of pixel row `v`: its y component.
    pub fn ray_y(&self, v: u32) -> f64 {
        (f64::from(v) - self.cy_px) / self.fy_px
    }

    /// Projects a point in the camera frame to pixel coordinates (pixel centres are integers).
    pub fn project(&self, p: Vec3) -> (f64, f64) {
        (
            self.fx_px * p.x / p.z + self.cx_px,
            self.fy_px * p.y / p.z + self.cy_px,
        )
    }
}

/// One depth image: millimetres along the optical axis, 0 where there is no return.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DepthFrame {
    /// Capture time, nanoseconds since the cell started.
    pub timestamp_ns: u64,
    pub width_px: u32,
    pub height_px: u32,
    /// Row-major, `height_px * width_px` values.
    pub depth_mm: Vec<u16>,
}

impl DepthFrame {
    pub fn get(&self, u: u32, v: u32) -> u16 {
        self.depth_mm[(v * self.width_px + u) as usize]
    }
}

/// Renders depth frames of a tray. Holds scratch buffers; reuse one per cell.
#[derive(Debug, Clone)]
pub struct DepthRenderer {
    pub calibration: CameraCalibration,
    pub noise: DepthNoiseConfig,
    tray: TrayConfig,
    camera_from_tray: Pose,
    ray_x: Vec<f32>,
    ray_y: Vec<f32>,
    depth_cm: Vec<f32>,
    incidence: Vec<f32>,
}

/// An axis-aligned rectangle in the tray frame: `axis` is the constant coordinate (0 = x,
/// 1 = y, 2 = z) at `value`; the other two span `[a0, a1] × [b0, b1]` in (x, y, z) order with
/// the constant axis removed; `facing` is +1 or −1 along `axis`.
#[derive(Debug, Clone, Copy)]
struct Face {
    axis: usize,
    value: f64,
    a0: f64,
    a1: f64,
    b0: f64,
    b1: f64,
    facing: f64,
}

impl Face {
    fn corners(&self) -> [Vec3; 4] {
        let make = |a: f64, b: f64| match self.axis {
            0 => Vec3::new(self.value, a, b),
            1 => Vec3::new(a, self.value, b),
            _ => Vec3::new(a, b, self.value),
        };
        [
            make(self.a0, self.b0),
            make(self.a1, self.b0),
            make(self.a1, self.b1),
            make(self.a0, self.b1),
        ]
    }

    fn normal(&self) -> Vec3 {
        match self.axis {
            0 => Vec3::new(self.facing, 0.0, 0.0),
            1 => Vec3::new(0.0, self.facing, 0.0),
            _ => Vec3::new(0.0, 0.0, self.facing),
        }
    }
}

/// 4096 standard normal draws, standardised: per-pixel noise picks one with 12
/// random bits, four pixels per random draw.
static NORMAL_TABLE: NormalTable = NormalTable(std::sync::OnceLock::new());

struct NormalTable(std::sync::OnceLock<Vec<f32>>);

impl NormalTable {
    fn get(&self) -> &[f32] {
        self.0.get_or_init(|| {
            let mut rng = SimRng::seed_from_u64(0x6e6f_726d);
            let mut values: Vec<f32> = (0..4096).map(|_| rng.normal() as f32).collect();
            // Standardise exactly, so the table's mean is 0 and its variance 1.
            let n = values.len() as f32;
            let mean = values.iter().sum::<f32>() / n;
            let std = (values.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / n).sqrt();
            values.iter_mut().for_each(|v| *v = (*v - mean) / std);
            values
        })
    }
}

/// Rounds a non-negative number below 2³¹ to the nearest integer with a truncating cast,
/// which (unlike `f32::round` on baseline x86-64) compiles to one instruction.
#[inline]
fn round_positive(x: f32) -> f32 {
    (x + 0.5) as i32 as f32
}

impl DepthRenderer {
    pub fn new(camera: &CameraConfig, tray: &TrayConfig) -> Self {
        let calibration = CameraCalibration::from_config(camera);
        let camera_from_tray = calibration.tray_from_camera.inverse();
        let ray_x = (0..calibration.width_px)
            .map(|u| calibration.ray_x(u) as f32)
            .collect();
        let ray_y = (0..calibration.height_px)
            .map(|v| calibration.ray_y(v) as f32)
            .collect();
        let pixels = (calibration.width_px * calibration.height_px) as usize;
        Self {
            calibration,
            noise: camera.noise.clone(),
            tray: tray.clone(),
            camera_from_tray,
            ray_x,
            ray_y,
            depth_cm: vec![f32::INFINITY; pixels],
            incidence: vec![0.0; pixels],
        }
    }

    /// Renders the tray. With `noise_rng`, applies the sensor noise model; without, the image
    /// is exact (up to rounding to whole millimetres).
    pub fn render(
        &mut self,
        tray: &Tray,
        timestamp_ns: u64,
        noise_rng: Option<&mut SimRng>,
    ) -> DepthFrame {
        self.depth_cm.fill(f32::INFINITY);
        for face in self.faces(tray) {
            self.draw(&face);
        }
        let (w, h) = (self.calibration.width_px, self.calibration.height_px);
        let mut depth_mm = vec![0u16; (w * h) as usize];
        match noise_rng.filter(|_| self.noise.enabled) {
            None => {
                for (out, &z) in depth_mm.iter_mut().zip(&self.depth_cm) {
                    if z.is_finite() {
                        *out = ((z * 10.0).clamp(0.0, 65_535.0) + 0.5) as u16;
                    }
                }
            }
            Some(rng) => self.apply_noise(&mut depth_mm, rng),
        }
        DepthFrame {
            timestamp_ns,
            width_px: w,
            height_px: h,
            depth_mm,
        }
    }

    /// The sensor noise model: depth-dependent Gaussian noise, quantisation, grazing-angle
    /// and random dropouts, all drawn from `rng`.
    fn apply_noise(&self, depth_mm: &mut [u16], rng: &mut SimRng) {
        let noise = &self.noise;
        let cos_start = noise.grazing_dropout_deg.to_radians().cos() as f32;
        let cos_end = 85f64.to_radians().cos() as f32;
        let cos_start_sq = cos_start * cos_start;
        let sigma = noise.sigma_mm_at_1m as f32;
        let inv_quant = if noise.quantisation_mm_at_1m > 0.0 {
            1.0 / noise.quantisation_mm_at_1m as f32
        } else {
            0.0
        };
        let quant = noise.quantisation_mm_at_1m as f32;
        let w = self.calibration.width_px as usize;
        let rx_sq: Vec<f32> = self.ray_x.iter().map(|rx| rx * rx).collect();
        for (v, (row_out, row_z)) in depth_mm
            .chunks_exact_mut(w)
            .zip(self.depth_cm.chunks_exact(w))
            .enumerate()
        {
            let ry_sq_1 = self.ray_y[v] * self.ray_y[v] + 1.0;
            let row_start = v * w;
            let row_incidence = &self.incidence[row_start..row_start + w];
            let mut bits = 0u64;
            for u in 0..w {
                let z_cm = row_z[u];
                if !z_cm.is_finite() {
                    continue;
                }
                // One 64-bit draw (with a sentinel top bit) gives four 16-bit indices into the
                // table of normal values.
                if bits == 0 {
                    bits = rng.next_u64() | 1 << 63;
                }
                let normal = NORMAL_TABLE.get()[(bits & 0xFFF) as usize];
                bits >>= 16;
                let z_m = z_cm * 0.01;
                let z_m_sq = z_m * z_m;
                let mut z_mm = z_cm * 10.0 + sigma * z_m_sq * normal;
                if quant > 0.0 {
                    z_mm = round_positive(z_mm * inv_quant / z_m_sq) * (quant * z_m_sq);
                }
                // Returns fade out between the grazing angle and 85° (rare: steps and walls).
                let ray_sq = rx_sq[u] + ry_sq_1;
                let incidence = row_incidence[u];
                if incidence * incidence < cos_start_sq * ray_sq {
                    let cos = incidence / ray_sq.sqrt();
                    let lost = ((cos_start - cos) / (cos_start - cos_end)).clamp(0.0, 1.0);
                    if (rng.uniform() as f32) < lost {
                        continue;
                    }
                }
                row_out[u] = (z_mm.clamp(1.0, 65_535.0) + 0.5) as u16;
            }
        }
        // Random dropouts: jump straight to each dropped pixel (geometric gaps).
        let log_keep = (1.0 - noise.random_dropout).ln();
        if log_keep < 0.0 {
            let mut p = 0usize;
            loop {
                p = p.saturating_add(((1.0 - rng.uniform()).ln() / log_keep) as usize);
                if p >= depth_mm.len() {
                    break;
                }
                depth_mm[p] = 0;
                p += 1;
            }
        }
    }

    /// Every visible-side face of the scene: cell tops (runs of equal height merged), the
    /// steps between cells, and the walls.
    fn faces(&self, tray: &Tray) -> Vec<Face> {
        let grid = &tray.grid;
        let c = grid.cell_cm;
        let surface_cm = |i: usize, j: usize| tray.surface_mm(tray.index(i, j)) * 0.1;
        let mut faces = Vec::with_capacity(grid.len());
        for j in 0..grid.ny {
            let (y0, y1) = (j as f64 * c, (j + 1) as f64 * c);
            let mut i = 0;
            while i < grid.nx {
                let h = surface_cm(i, j);
                let mut run_end = i + 1;
                while run_end < grid.nx && surface_cm(run_end, j) == h {
                    run_end += 1;
                }
                faces.push(Face {
                    axis: 2,
                    value: h,
                    a0: i as f64 * c,
                    a1: run_end as f64 * c,
                    b0: y0,
                    b1: y1,
                    facing: 1.0,
                });
                i = run_end;
            }
        }
        // Steps between cells, only those facing the camera and at least `MIN_STEP_CM` high
        // (lower ones span less than a pixel row at this range).
        const MIN_STEP_CM: f64 = 0.02;
        let eye = self.calibration.tray_from_camera.translation_cm;
        for j in 0..grid.ny {
            for i in 0..grid.nx {
                let h = surface_cm(i, j);
                if i + 1 < grid.nx {
                    let hn = surface_cm(i + 1, j);
                    let x = (i + 1) as f64 * c;
                    let facing = if h > hn { 1.0 } else { -1.0 };
                    if (h - hn).abs() >= MIN_STEP_CM && (eye.x - x) * facing > 0.0 {
                        faces.push(Face {
                            axis: 0,
                            value: x,
                            a0: j as f64 * c,
                            a1: (j + 1) as f64 * c,
                            b0: h.min(hn),
                            b1: h.max(hn),
                            facing,
                        });
                    }
                }
                if j + 1 < grid.ny {
                    let hn = surface_cm(i, j + 1);
                    let y = (j + 1) as f64 * c;
                    let facing = if h > hn { 1.0 } else { -1.0 };
                    if (h - hn).abs() >= MIN_STEP_CM && (eye.y - y) * facing > 0.0 {
                        faces.push(Face {
                            axis: 1,
                            value: y,
                            a0: i as f64 * c,
                            a1: (i + 1) as f64 * c,
                            b0: h.min(hn),
                            b1: h.max(hn),
                            facing,
                        });
                    }
                }
            }
        }
        let (x, y) = (grid.nx as f64 * c, grid.ny as f64 * c);
        let (wall, t) = (self.tray.wall_height_cm, self.tray.wall_thickness_cm);
        faces.extend([
            // Inner faces.
            Face {
                axis: 0,
                value: 0.0,
                a0: 0.0,
                a1: y,
                b0: 0.0,
                b1: wall,
                facing: 1.0,
            },
            Face {
                axis: 0,
                value: x,
                a0: 0.0,
                a1: y,
                b0: 0.0,
                b1: wall,
                facing: -1.0,
            },
            Face {
                axis: 1,
                value: 0.0,
                a0: 0.0,
                a1: x,
                b0: 0.0,
                b1: wall,
                facing: 1.0,
            },
            Face {
                axis: 1,
                value: y,
                a0: 0.0,
                a1: x,
                b0: 0.0,
                b1: wall,
                facing: -1.0,
            },
            // Tops.
            Face {
                axis: 2,
                value: wall,
                a0: -t,
                a1: x + t,
                b0: -t,
                b1: 0.0,
                facing: 1.0,
            },
            Face {
                axis: 2,
                value: wall,
                a0: -t,
                a1: x + t,
                b0: y,
                b1: y + t,
                facing: 1.0,
            },
            Face {
                axis: 2,
                value: wall,
                a0: -t,
                a1: 0.0,
                b0: 0.0,
                b1: y,
                facing: 1.0,
            },
            Face {
                axis: 2,
                value: wall,
                a0: x,
                a1: x + t,
                b0: 0.0,
                b1: y,
                facing: 1.0,
            },
            // Outer faces (down to the catch tray's floor, 2 cm below the tray's).
            Face {
                axis: 0,
                value: -t,
                a0: -t,
                a1: y + t,
                b0: -2.0,
                b1: wall,
                facing: -1.0,
            },
            Face {
                axis: 0,
                value: x + t,
                a0: -t,
                a1: y + t,
                b0: -2.0,
                b1: wall,
                facing: 1.0,
            },
            Face {
                axis: 1,
                value: -t,
                a0: -t,
                a1: x + t,
                b0: -2.0,
                b1: wall,
                facing: -1.0,
            },
            Face {
                axis: 1,
                value: y + t,
                a0: -t,
                a1: x + t,
                b0: -2.0,
                b1: wall,
                facing: 1.0,
            },
        ]);
        faces
    }

    fn draw(&mut self, face: &Face) {
        let cam = &self.camera_from_tray;
        let corners = face.corners().map(|p| cam.transform(p));
        if corners.iter().any(|p| p.z < 1.0) {
            return;
        }
        let n = cam.rotate(face.normal());
        let plane = n.dot(corners[0]);
        if plane >= 0.0 {
            return; // back face: the camera is behind it
        }
        let projected = corners.map(|p| self.calibration.project(p));
        let (w, h) = (
            self.calibration.width_px as i64,
            self.calibration.height_px as i64,
        );
        // The pixel centres inside the projected corners' bounding box, clipped to the image.
        let span = |coord: fn(&(f64, f64)) -> f64, size: i64| {
            let lo = projected.iter().map(coord).fold(f64::INFINITY, f64::min);
            let hi = projected
                .iter()
                .map(coord)
                .fold(f64::NEG_INFINITY, f64::max);
            (
                lo.ceil().max(0.0) as i64,
                hi.floor().min((size - 1) as f64) as i64,
            )
        };
        let (u_min, u_max) = span(|p| p.0, w);
        let (v_min, v_max) = span(|p| p.1, h);
        if u_min > u_max || v_min > v_max {
            return;
        }
        // Edge functions e(u, v) = A·u + B·v + C, non-negative inside for either winding.
        let area: f64 = (0..4)
            .map(|k| {
                let (a, b) = (projected[k], projected[(k + 1) % 4]);
                a.0 * b.1 - b.0 * a.1
            })
            .sum();
        let sign = if area >= 0.0 { 1.0 } else { -1.0 };
        let edges: [(f32, f32, f32); 4] = std::array::from_fn(|k| {
            let (a, b) = (projected[k], projected[(k + 1) % 4]);
            let ea = -(b.1 - a.1) * sign;
            let eb = (b.0 - a.0) * sign;
            let ec = -(ea * a.0 + eb * a.1);
            (ea as f32, eb as f32, ec as f32)
        });
        let (nx, ny, nz, k) = (n.x as f32, n.y as f32, n.z as f32, plane as f32);
        let width = w as usize;
        for v in v_min..=v_max {
            // The covered pixels of a convex polygon's row form one span: intersect the
            // edges' half-planes A·u ≥ −(B·v + C).
            let vf = v as f32;
            let (mut lo, mut hi) = (u_min as f32, u_max as f32);
            for &(ea, eb, ec) in &edges {
                let rest = eb * vf + ec + 1e-3;
                if ea.abs() < 1e-9 {
                    if rest < 0.0 {
                        hi = lo - 1.0;
                    }
                } else if ea > 0.0 {
                    lo = lo.max((-rest / ea).ceil());
                } else {
                    hi = hi.min((-rest / ea).floor());
                }
            }
            if lo > hi {
                continue;
            }
            let ny_ry_nz = ny * self.ray_y[v as usize] + nz;
            let row = v as usize * width;
            for u in lo as usize..=hi as usize {
                let denom = nx * self.ray_x[u] + ny_ry_nz;
                if denom >= 0.0 {
                    continue;
                }
                let z = k / denom;
                let p = row + u;
                if z < self.depth_cm[p] {
                    self.depth_cm[p] = z;
                    self.incidence[p] = -denom;
                }
            }
        }
    }
}
