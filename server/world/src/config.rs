//! Construction settings of a simulated cell, with documented defaults, TOML loading and
//! validation that names the offending field.
//!
//! Frames and units: the *tray frame* has its origin at the interior floor corner, x along the
//! 64 cm side, y along the 48 cm side, z up from the floor; lengths are centimetres unless a name
//! says otherwise (`_mm`), angles degrees (`_deg`).

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::geometry::{Pose, Vec3};

/// A configuration that cannot be used, naming the field and the problem.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    #[error("{field}: {reason}")]
    Invalid { field: &'static str, reason: String },
    #[error("reading {path}: {message}")]
    Read { path: String, message: String },
    #[error("parsing {path}: {message}")]
    Parse { path: String, message: String },
}

fn invalid(field: &'static str, reason: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        field,
        reason: reason.into(),
    }
}

fn positive(field: &'static str, value: f64) -> Result<(), ConfigError> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(invalid(
            field,
            format!("must be a positive number, got {value}"),
        ))
    }
}

fn within(field: &'static str, value: f64, lo: f64, hi: f64) -> Result<(), ConfigError> {
    if value.is_finite() && (lo..=hi).contains(&value) {
        Ok(())
    } else {
        Err(invalid(
            field,
            format!("must be in [{lo}, {hi}], got {value}"),
        ))
    }
}

/// Everything that defines a simulated cell. Load with [`SimConfig::from_toml_file`]; every
/// table and field is optional and defaults to the values documented on each field.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SimConfig {
    pub tray: TrayConfig,
    pub media: MediaConfig,
    pub spoon: SpoonConfig,
    pub camera: CameraConfig,
}

impl SimConfig {
    /// Parses TOML and validates the result.
    pub fn from_toml(text: &str) -> Result<Self, ConfigError> {
        let config: Self = toml::from_str(text).map_err(|e| ConfigError::Parse {
            path: "<toml>".into(),
            message: e.to_string(),
        })?;
        config.validate()?;
        Ok(config)
    }

    /// Reads, parses and validates a TOML file.
    pub fn from_toml_file(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|e| ConfigError::Read {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
        let config: Self = toml::from_str(&text).map_err(|e| ConfigError::Parse {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
        config.validate()?;
        Ok(config)
    }

    /// The defaults as TOML (what `scoopnet sim config` prints).
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("SimConfig serialises to TOML")
    }

    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.tray.validate()?;
        self.media.validate(&self.tray)?;
        self.spoon.validate()?;
        self.camera.validate(&self.tray)?;
        Ok(())
    }
}

/// The tray: interior size, walls and the divider.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrayConfig {
    /// Interior length along x. Default 64 cm.
    pub length_x_cm: f64,
    /// Interior width along y. Default 48 cm.
    pub width_y_cm: f64,
    /// Height-map cell size. Default 1 cm (a 64 × 48 height-map).
    pub cell_cm: f64,
    /// Height of the outer walls. Default 10 cm.
    pub wall_height_cm: f64,
    /// Thickness of the outer walls (only rendered). Default 1 cm.
    pub wall_thickness_cm: f64,
    /// x of the divider's left face; it runs across the whole width. Default 32 cm.
    pub divider_x_cm: f64,
    /// Default 1 cm.
    pub divider_thickness_cm: f64,
    /// Default 6 cm.
    pub divider_height_cm: f64,
    /// Whether a dump may pour over the rim. Default false: the dump point keeps
    /// `ActionBounds::dump_margin_cm` from the walls, so that a full spoon's pour cone lands
    /// inside the tray (beans that leave the tray are error, never progress).
    pub allow_rim_dumps: bool,
}

impl Default for TrayConfig {
    fn default() -> Self {
        Self {
            length_x_cm: 64.0,
            width_y_cm: 48.0,
            cell_cm: 1.0,
            wall_height_cm: 10.0,
            wall_thickness_cm: 1.0,
            divider_x_cm: 32.0,
            divider_thickness_cm: 1.0,
            divider_height_cm: 6.0,
            allow_rim_dumps: false,
        }
    }
}

impl TrayConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        positive("tray.length_x_cm", self.length_x_cm)?;
        positive("tray.width_y_cm", self.width_y_cm)?;
        positive("tray.cell_cm", self.cell_cm)?;
        positive("tray.wall_height_cm", self.wall_height_cm)?;
        positive("tray.wall_thickness_cm", self.wall_thickness_cm)?;
        positive("tray.divider_thickness_cm", self.divider_thickness_cm)?;
        positive("tray.divider_height_cm", self.divider_height_cm)?;
        if self.cell_cm > self.length_x_cm.min(self.width_y_cm) / 4.0 {
            return Err(invalid(
                "tray.cell_cm",
                format!("{} cm is too coarse for the tray", self.cell_cm),
            ));
        }
        let cells =
            (self.length_x_cm / self.cell_cm).round() * (self.width_y_cm / self.cell_cm).round();
        if cells > 1.0e6 {
            return Err(invalid(
                "tray.cell_cm",
                format!("gives {cells} cells; at most 1e6"),
            ));
        }
        if self.divider_height_cm > self.wall_height_cm {
            return Err(invalid(
                "tray.divider_height_cm",
                "must not exceed tray.wall_height_cm",
            ));
        }
        let min_side = 4.0 * self.cell_cm;
        if !(self.divider_x_cm >= min_side
            && self.divider_x_cm + self.divider_thickness_cm <= self.length_x_cm - min_side)
        {
            return Err(invalid(
                "tray.divider_x_cm",
                format!(
                    "{} leaves less than {min_side} cm on one side",
                    self.divider_x_cm
                ),
            ));
        }
        Ok(())
    }
}

/// Which half of the tray (left: x below the divider; right: above it).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Half {
    Left,
    Right,
}

impl Half {
    pub fn other(self) -> Self {
        match self {
            Half::Left => Half::Right,
            Half::Right => Half::Left,
        }
    }
}

/// The granular media (pinto beans by default) and its randomness.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MediaConfig {
    /// Bulk density. Default 0.77 g/cm³ (pinto beans).
    pub bulk_density_g_cm3: f64,
    /// Angle of repose, 20° to 45°. Default 32°.
    pub repose_deg: f64,
    /// Media at the start of an episode, levelled in `initial_half`. Default 3750 g.
    pub initial_mass_g: f64,
    /// Default: the left half.
    pub initial_half: Half,
    /// The spoon's tip rides on the floor but leaves this much media behind. Default 1.5 mm.
    pub residual_layer_mm: f64,
    /// Mean fraction of the bowl's (heaped) capacity a scoop fills. Default 0.75.
    pub fill_mean: f64,
    /// Standard deviation of that fraction. Default 0.12.
    pub fill_sigma: f64,
    /// Standard deviation of where a pour lands around the dump point. Default 0.8 cm.
    pub pour_spread_cm: f64,
    /// Random variation of each avalanche step's transfer, 0 to 0.9. Default 0.3.
    pub avalanche_jitter: f64,
    /// How much a step between cells at rest may exceed the angle of repose before it slides,
    /// 0 to 20 mm: grains interlock, so a rough surface holds grain-sized steps until
    /// something disturbs it, then slides down to the angle of repose. Default 0 mm (every
    /// step above the angle slides).
    pub interlock_mm: f64,
}

impl Default for MediaConfig {
    fn default() -> Self {
        Self {
            bulk_density_g_cm3: 0.77,
            repose_deg: 32.0,
            initial_mass_g: 3750.0,
            initial_half: Half::Left,
            residual_layer_mm: 1.5,
            fill_mean: 0.75,
            fill_sigma: 0.12,
            pour_spread_cm: 0.8,
            avalanche_jitter: 0.3,
            interlock_mm: 0.0,
        }
    }
}

impl MediaConfig {
    fn validate(&self, tray: &TrayConfig) -> Result<(), ConfigError> {
        positive("media.bulk_density_g_cm3", self.bulk_density_g_cm3)?;
        within("media.repose_deg", self.repose_deg, 20.0, 45.0)?;
        within("media.initial_mass_g", self.initial_mass_g, 0.0, 1.0e6)?;
        within("media.residual_layer_mm", self.residual_layer_mm, 0.0, 30.0)?;
        within("media.fill_mean", self.fill_mean, 0.1, 1.0)?;
        within("media.fill_sigma", self.fill_sigma, 0.0, 1.0)?;
        within("media.pour_spread_cm", self.pour_spread_cm, 0.0, 10.0)?;
        within("media.avalanche_jitter", self.avalanche_jitter, 0.0, 0.9)?;
        within("media.interlock_mm", self.interlock_mm, 0.0, 20.0)?;
        let half_area = tray.width_y_cm
            * match self.initial_half {
                Half::Left => tray.divider_x_cm,
                Half::Right => tray.length_x_cm - tray.divider_x_cm - tray.divider_thickness_cm,
            };
        let depth_cm = self.initial_mass_g / self.bulk_density_g_cm3 / half_area;
        if depth_cm > tray.divider_height_cm {
            return Err(invalid(
                "media.initial_mass_g",
                format!("levels {depth_cm:.1} cm deep, above the divider"),
            ));
        }
        Ok(())
    }

    /// Volume of the initial media.
    pub fn initial_volume_cm3(&self) -> f64 {
        self.initial_mass_g / self.bulk_density_g_cm3
    }
}

/// A large cooking spoon.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SpoonConfig {
    /// Bowl length (tip to handle). Default 8 cm.
    pub bowl_length_cm: f64,
    /// Bowl width. Default 6 cm.
    pub bowl_width_cm: f64,
    /// Level capacity. Default 50 cm³.
    pub capacity_cm3: f64,
    /// Depth of the bowl: media piles ahead of the spoon up to about this height before it
    /// flows around the sides into berms. Default 3.5 cm.
    pub bowl_depth_cm: f64,
    /// How much a load may heap above level capacity, as a fraction of it. Default 0.2.
    pub heap_fraction: f64,
    /// Scoop angle at which the open face collects everything it meets. Default 20°.
    pub full_collection_deg: f64,
    /// Fraction of the bulldozed load shed sideways into berms per cm travelled. Default 0.06.
    pub shed_per_cm: f64,
    /// Fraction of a load that stays stuck in the bowl after a dump. Default 0.02.
    pub sticky_fraction: f64,
    /// Travelling back first, the fraction of what the bowl's back meets that rides up over
    /// it into the open bowl instead of being pushed, 0 to 1. Default 0 (a back-first sweep
    /// only pushes).
    pub back_fill_fraction: f64,
}

impl Default for SpoonConfig {
    fn default() -> Self {
        Self {
            bowl_length_cm: 8.0,
            bowl_width_cm: 6.0,
            capacity_cm3: 50.0,
            bowl_depth_cm: 3.5,
            heap_fraction: 0.2,
            full_collection_deg: 20.0,
            shed_per_cm: 0.06,
            sticky_fraction: 0.02,
            back_fill_fraction: 0.0,
        }
    }
}

impl SpoonConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        within("spoon.bowl_length_cm", self.bowl_length_cm, 1.0, 30.0)?;
        within("spoon.bowl_width_cm", self.bowl_width_cm, 1.0, 30.0)?;
        within("spoon.capacity_cm3", self.capacity_cm3, 1.0, 2000.0)?;
        within("spoon.bowl_depth_cm", self.bowl_depth_cm, 0.5, 20.0)?;
        within("spoon.heap_fraction", self.heap_fraction, 0.0, 2.0)?;
        within(
            "spoon.full_collection_deg",
            self.full_collection_deg,
            1.0,
            45.0,
        )?;
        within("spoon.shed_per_cm", self.shed_per_cm, 0.0, 1.0)?;
        within("spoon.sticky_fraction", self.sticky_fraction, 0.0, 0.5)?;
        within(
            "spoon.back_fill_fraction",
            self.back_fill_fraction,
            0.0,
            1.0,
        )?;
        Ok(())
    }
}

/// The depth camera: a 640 × 480 structured-light sensor above and in front of the tray.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CameraConfig {
    pub width_px: u32,
    pub height_px: u32,
    /// Focal lengths in pixels. Default 575 (about 58° horizontal field of view).
    pub fx_px: f64,
    pub fy_px: f64,
    /// Principal point in pixels. Default the image centre.
    pub cx_px: f64,
    pub cy_px: f64,
    /// Frame rate. Default 30 Hz.
    pub fps: f64,
    /// Camera pose: `point_in_tray = tray_from_camera * point_in_camera`, camera axes as in
    /// OpenCV (x right, y down, z forward). Default: above and in front of the tray, looking
    /// down at its centre from one side, so the near wall and the divider occlude some cells.
    pub tray_from_camera: Pose,
    pub noise: DepthNoiseConfig,
}

impl Default for CameraConfig {
    fn default() -> Self {
        Self {
            width_px: 640,
            height_px: 480,
            fx_px: 575.0,
            fy_px: 575.0,
            cx_px: 319.5,
            cy_px: 239.5,
            fps: 30.0,
            tray_from_camera: Pose::look_at(
                Vec3::new(20.0, -36.0, 80.0),
                Vec3::new(32.0, 24.0, 0.0),
                Vec3::new(0.0, 0.0, 1.0),
            ),
            noise: DepthNoiseConfig::default(),
        }
    }
}

impl CameraConfig {
    fn validate(&self, tray: &TrayConfig) -> Result<(), ConfigError> {
        within("camera.width_px", f64::from(self.width_px), 16.0, 4096.0)?;
        within("camera.height_px", f64::from(self.height_px), 16.0, 4096.0)?;
        positive("camera.fx_px", self.fx_px)?;
        positive("camera.fy_px", self.fy_px)?;
        within("camera.cx_px", self.cx_px, 0.0, f64::from(self.width_px))?;
        within("camera.cy_px", self.cy_px, 0.0, f64::from(self.height_px))?;
        within("camera.fps", self.fps, 0.1, 240.0)?;
        self.tray_from_camera
            .validate()
            .map_err(|reason| invalid("camera.tray_from_camera", reason))?;
        self.noise.validate()?;
        let camera_from_tray = self.tray_from_camera.inverse();
        let corners = [
            (0.0, 0.0),
            (tray.length_x_cm, 0.0),
            (0.0, tray.width_y_cm),
            (tray.length_x_cm, tray.width_y_cm),
        ];
        for (x, y) in corners {
            let p = camera_from_tray.transform(Vec3::new(x, y, 0.0));
            let inside = p.z > 1.0 && {
                let u = self.fx_px * p.x / p.z + self.cx_px;
                let v = self.fy_px * p.y / p.z + self.cy_px;
                (0.0..f64::from(self.width_px)).contains(&u)
                    && (0.0..f64::from(self.height_px)).contains(&v)
            };
            if !inside {
                return Err(invalid(
                    "camera.tray_from_camera",
                    format!("the camera does not see the tray's floor corner ({x}, {y}) cm"),
                ));
            }
        }
        Ok(())
    }
}

/// Noise of a structured-light depth sensor.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DepthNoiseConfig {
    /// Turn all noise off for a perfect sensor. Default on.
    pub enabled: bool,
    /// Depth noise σ at 1 m; it grows with the square of depth. Default 1.4 mm.
    pub sigma_mm_at_1m: f64,
    /// Depth quantisation step at 1 m; it grows with the square of depth. Default 1.0 mm.
    pub quantisation_mm_at_1m: f64,
    /// Incidence angle (from the surface normal) above which returns start to drop out.
    /// Default 70°; at 85° all are lost.
    pub grazing_dropout_deg: f64,
    /// Probability that any pixel returns nothing. Default 0.002.
    pub random_dropout: f64,
}

impl Default for DepthNoiseConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            sigma_mm_at_1m: 1.4,
            quantisation_mm_at_1m: 1.0,
            grazing_dropout_deg: 70.0,
            random_dropout: 0.002,
        }
    }
}

impl DepthNoiseConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        within(
            "camera.noise.sigma_mm_at_1m",
            self.sigma_mm_at_1m,
            0.0,
            50.0,
        )?;
        within(
            "camera.noise.quantisation_mm_at_1m",
            self.quantisation_mm_at_1m,
            0.0,
            50.0,
        )?;
        within(
            "camera.noise.grazing_dropout_deg",
            self.grazing_dropout_deg,
            0.0,
            85.0,
        )?;
        within("camera.noise.random_dropout", self.random_dropout, 0.0, 0.5)?;
        Ok(())
    }

    /// A noiseless sensor.
    pub fn clean() -> Self {
        Self {
            enabled: false,
            ..Self::default()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn error_field(result: Result<SimConfig, ConfigError>) -> &'static str {
        match result {
            Err(ConfigError::Invalid { field, .. }) => field,
            other => panic!("expected an invalid field, got {other:?}"),
        }
    }

    #[test]
    fn defaults_are_valid_and_round_trip_through_toml() {
        let config = SimConfig::default();
        config.validate().unwrap();
        let text = config.to_toml();
        assert_eq!(SimConfig::from_toml(&text).unwrap(), config);
        assert!(text.contains("repose_deg = 32.0"), "{text}");
    }

    #[test]
    fn negative_size_is_rejected_by_name() {
        let result = SimConfig::from_toml("[tray]\nlength_x_cm = -64.0\n");
        assert_eq!(error_field(result), "tray.length_x_cm");
    }

    #[test]
    fn repose_angle_out_of_range_is_rejected_by_name() {
        let result = SimConfig::from_toml("[media]\nrepose_deg = 50.0\n");
        assert_eq!(error_field(result), "media.repose_deg");
        let message = SimConfig::from_toml("[media]\nrepose_deg = 19.0\n")
            .unwrap_err()
            .to_string();
        assert!(
            message.contains("[20, 45]") && message.contains("19"),
            "{message}"
        );
    }

    #[test]
    fn camera_that_misses_the_tray_is_rejected_by_name() {
        let mut config = SimConfig::default();
        config.camera.tray_from_camera = Pose::look_at(
            Vec3::new(32.0, 24.0, 80.0),
            Vec3::new(32.0, 200.0, 80.0),
            Vec3::new(0.0, 0.0, 1.0),
        );
        assert_eq!(
            error_field(config.validate().map(|_| config.clone())),
            "camera.tray_from_camera"
        );
    }

    #[test]
    fn unknown_fields_and_bad_types_are_parse_errors_naming_them() {
        let message = SimConfig::from_toml("[media]\nrepose = 30.0\n")
            .unwrap_err()
            .to_string();
        assert!(message.contains("repose"), "{message}");
        let message = SimConfig::from_toml("[spoon]\ncapacity_cm3 = \"big\"\n")
            .unwrap_err()
            .to_string();
        assert!(message.contains("capacity_cm3"), "{message}");
    }

    #[test]
    fn too_much_media_for_the_half_is_rejected() {
        let result = SimConfig::from_toml("[media]\ninitial_mass_g = 20000.0\n");
        assert_eq!(error_field(result), "media.initial_mass_g");
    }
}
