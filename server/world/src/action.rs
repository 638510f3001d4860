//! The scoop & dump action (paper §3.1): 9 parameters, their bounds and validation.

use serde::{Deserialize, Serialize};

use crate::config::{SimConfig, TrayConfig};
use crate::rng::SimRng;

/// One scoop & dump. Locations are in the tray frame (cm, origin at the interior floor corner),
/// angles in degrees.
///
/// The spoon's tip moves along the floor from `start` to `end` while the scoop angle goes
/// linearly from `start_angle_deg` to `end_angle_deg` (positive: the open face leads and
/// collects; negative: the underside leads and pushes). `roll_deg` chooses which side of the
/// bowl leads: 0° the front, 90° the side. The spoon is then lifted and poured out above `dump`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ScoopDump {
    pub start_x_cm: f64,
    pub start_y_cm: f64,
    pub start_angle_deg: f64,
    pub end_x_cm: f64,
    pub end_y_cm: f64,
    pub end_angle_deg: f64,
    pub roll_deg: f64,
    pub dump_x_cm: f64,
    pub dump_y_cm: f64,
}

/// Names of the 9 parameters, in [`ScoopDump::to_array`] order.
pub const PARAMETER_NAMES: [&str; 9] = [
    "start_x_cm",
    "start_y_cm",
    "start_angle_deg",
    "end_x_cm",
    "end_y_cm",
    "end_angle_deg",
    "roll_deg",
    "dump_x_cm",
    "dump_y_cm",
];

/// Smallest and largest scoop angle.
pub const ANGLE_RANGE_DEG: (f64, f64) = (-45.0, 45.0);
/// Smallest and largest roll.
pub const ROLL_RANGE_DEG: (f64, f64) = (0.0, 90.0);

/// An action parameter outside its bounds.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("action parameter {field} = {value} is outside [{lo}, {hi}]")]
pub struct ActionError {
    pub field: &'static str,
    pub value: f64,
    pub lo: f64,
    pub hi: f64,
}

/// Per-parameter bounds of a tray's actions: locations inside the tray, angles in
/// [-45°, 45°], roll in [0°, 90°].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ActionBounds {
    pub lo: [f64; 9],
    pub hi: [f64; 9],
}

impl ActionBounds {
    /// The bounds planners, cells and the simulator use: the scoop anywhere in the tray; the
    /// dump point [`ActionBounds::dump_margin_cm`] in from the walls, so that its pour cone
    /// stays inside the rim, unless `tray.allow_rim_dumps`.
    pub fn for_config(config: &SimConfig) -> Self {
        let mut bounds = Self::for_tray(&config.tray);
        if !config.tray.allow_rim_dumps {
            let (x, y) = (config.tray.length_x_cm, config.tray.width_y_cm);
            // Never past the middle (a tiny tray keeps a one-point dump range).
            let margin = Self::dump_margin_cm(config).min(x / 2.0).min(y / 2.0);
            bounds.lo[7] = margin;
            bounds.lo[8] = margin;
            bounds.hi[7] = x - margin;
            bounds.hi[8] = y - margin;
        }
        bounds
    }

    /// How far a dump point keeps from the walls: the radius of the cone a full heaped spoon
    /// pours at the angle of repose, plus two standard deviations of where a pour lands
    /// (6.1 cm for the default media and spoon: 4.5 + 2 × 0.8).
    pub fn dump_margin_cm(config: &SimConfig) -> f64 {
        let volume = config.spoon.capacity_cm3 * (1.0 + config.spoon.heap_fraction);
        let slope = config.media.repose_deg.to_radians().tan();
        (3.0 * volume / (std::f64::consts::PI * slope)).cbrt() + 2.0 * config.media.pour_spread_cm
    }

    /// Every parameter over its whole range: the tray's extent and the angle ranges (a dump
    /// may then pour over the rim; see [`ActionBounds::for_config`]).
    pub fn for_tray(tray: &TrayConfig) -> Self {
        let (x, y) = (tray.length_x_cm, tray.width_y_cm);
        let (a0, a1) = ANGLE_RANGE_DEG;
        let (r0, r1) = ROLL_RANGE_DEG;
        Self {
            lo: [0.0, 0.0, a0, 0.0, 0.0, a0, r0, 0.0, 0.0],
            hi: [x, y, a1, x, y, a1, r1, x, y],
        }
    }

    /// Clamps every parameter into bounds.
    pub fn clamp(&self, action: &ScoopDump) -> ScoopDump {
        let mut values = action.to_array();
        for (k, v) in values.iter_mut().enumerate() {
            *v = v.clamp(self.lo[k], self.hi[k]);
        }
        ScoopDump::from_array(values)
    }

    /// Uniformly random within bounds.
    pub fn sample(&self, rng: &mut SimRng) -> ScoopDump {
        let mut values = [0.0; 9];
        for (k, v) in values.iter_mut().enumerate() {
            *v = rng.range(self.lo[k], self.hi[k]);
        }
        ScoopDump::from_array(values)
    }
}

impl ScoopDump {
    pub fn to_array(&self) -> [f64; 9] {
        [
            self.start_x_cm,
            self.start_y_cm,
            self.start_angle_deg,
            self.end_x_cm,
            self.end_y_cm,
            self.end_angle_deg,
            self.roll_deg,
            self.dump_x_cm,
            self.dump_y_cm,
        ]
    }

    pub fn from_array(v: [f64; 9]) -> Self {
        Self {
            start_x_cm: v[0],
            start_y_cm: v[1],
            start_angle_deg: v[2],
            end_x_cm: v[3],
            end_y_cm: v[4],
            end_angle_deg: v[5],
            roll_deg: v[6],
            dump_x_cm: v[7],
            dump_y_cm: v[8],
        }
    }

    /// Checks every parameter against `bounds`; the error names the first offender.
    pub fn validate(&self, bounds: &ActionBounds) -> Result<(), ActionError> {
        for (k, value) in self.to_array().into_iter().enumerate() {
            if !(value.is_finite() && value >= bounds.lo[k] && value <= bounds.hi[k]) {
                return Err(ActionError {
                    field: PARAMETER_NAMES[k],
                    value,
                    lo: bounds.lo[k],
                    hi: bounds.hi[k],
                });
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn validation_names_the_offending_field() {
        let bounds = ActionBounds::for_tray(&TrayConfig::default());
        let mut action = bounds.sample(&mut SimRng::seed_from_u64(1));
        action.validate(&bounds).unwrap();
        action.roll_deg = 120.0;
        let error = action.validate(&bounds).unwrap_err();
        assert_eq!(error.field, "roll_deg");
        assert!(error.to_string().contains("[0, 90]"), "{error}");
        action.roll_deg = 10.0;
        action.dump_y_cm = f64::NAN;
        assert_eq!(action.validate(&bounds).unwrap_err().field, "dump_y_cm");
    }

    #[test]
    fn array_round_trip_and_clamp() {
        let bounds = ActionBounds::for_tray(&TrayConfig::default());
        let action = bounds.sample(&mut SimRng::seed_from_u64(3));
        assert_eq!(ScoopDump::from_array(action.to_array()), action);
        let wild = ScoopDump::from_array([-5.0, 100.0, 90.0, 10.0, 10.0, -90.0, -1.0, 70.0, 0.0]);
        bounds.clamp(&wild).validate(&bounds).unwrap();
    }
}
