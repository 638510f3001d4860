//! The grains and how they are simulated: the `[particles]` settings.

use serde::{Deserialize, Serialize};

/// A setting outside its range.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("particles.{field}: {message}")]
pub struct ParticleConfigError {
    pub field: &'static str,
    pub message: String,
}

/// The grains (a documented coarse-graining of pinto beans) and the simulation's time step.
///
/// A pinto bean is about 15 × 10 × 6 mm and 0.45 g. Simulating the tray's ~10,000 beans one by
/// one is too slow on 2 cores, so each grain stands for about four beans: a capsule of radius
/// 0.5 cm and 1.7 cm long (twice a bean's volume; the bed's bulk volume is shared equally among
/// the grains, so volumes and masses come out as the height-field world's). Capsules, unlike
/// spheres, interlock, so a pile stands at an angle of repose set by friction (measured by
/// [`crate::repose`], not configured).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ParticleConfig {
    /// Capsule radius. Default 0.5 cm.
    pub grain_radius_cm: f32,
    /// Half the length of the capsule's axis (the grain is this × 2 + 2 × radius long).
    /// Default 0.35 cm.
    pub grain_half_length_cm: f32,
    /// Coulomb friction of grains with grains, walls and the spoon. Default 0.8.
    pub friction: f32,
    /// Default 0.05.
    pub restitution: f32,
    /// Angular damping (1/s). A capsule is round across and would roll over a floor for ever;
    /// a bean is flat (10 × 6 mm) and does not: this stands for that rolling resistance.
    /// Default 4.
    pub rolling_damping: f32,
    /// Grain density (their mass only sets how they push each other). Default 1.2 g/cm³.
    pub density_g_cm3: f32,
    /// Physics time step. Default 1/150 s.
    pub dt_s: f32,
    /// The spoon's speed along the sweep and in transit. Default 20 cm/s.
    pub spoon_speed_cm_s: f32,
    /// How long the grains may take to settle after the spoon leaves. Default 2 s.
    pub settle_max_s: f32,
    /// During an action, grains within this of the bowl are always simulated; farther ones
    /// only while they move or a moving grain may reach them (per-grain sleeping, see
    /// [`crate::grains::GrainWorld::begin_activity`]). Default 4.5 cm.
    pub awake_margin_cm: f32,
    /// Solver iterations per step. Default 4.
    pub solver_iterations: usize,
}

impl Default for ParticleConfig {
    fn default() -> Self {
        Self {
            grain_radius_cm: 0.5,
            grain_half_length_cm: 0.35,
            friction: 0.8,
            restitution: 0.05,
            rolling_damping: 4.0,
            density_g_cm3: 1.2,
            dt_s: 1.0 / 150.0,
            spoon_speed_cm_s: 20.0,
            settle_max_s: 2.0,
            awake_margin_cm: 4.5,
            solver_iterations: 4,
        }
    }
}

impl ParticleConfig {
    pub fn validate(&self) -> Result<(), ParticleConfigError> {
        let within = |field: &'static str, value: f32, lo: f32, hi: f32| {
            if value.is_finite() && (lo..=hi).contains(&value) {
                Ok(())
            } else {
                Err(ParticleConfigError {
                    field,
                    message: format!("must be in [{lo}, {hi}], got {value}"),
                })
            }
        };
        within("grain_radius_cm", self.grain_radius_cm, 0.2, 2.0)?;
        within("grain_half_length_cm", self.grain_half_length_cm, 0.0, 2.0)?;
        within("friction", self.friction, 0.0, 2.0)?;
        within("restitution", self.restitution, 0.0, 1.0)?;
        within("rolling_damping", self.rolling_damping, 0.0, 100.0)?;
        within("density_g_cm3", self.density_g_cm3, 0.1, 20.0)?;
        within("dt_s", self.dt_s, 1.0 / 2000.0, 1.0 / 30.0)?;
        within("spoon_speed_cm_s", self.spoon_speed_cm_s, 1.0, 100.0)?;
        within("settle_max_s", self.settle_max_s, 0.0, 30.0)?;
        within("awake_margin_cm", self.awake_margin_cm, 0.0, 1000.0)?;
        if !(1..=50).contains(&self.solver_iterations) {
            return Err(ParticleConfigError {
                field: "solver_iterations",
                message: format!("must be in [1, 50], got {}", self.solver_iterations),
            });
        }
        Ok(())
    }

    /// One grain's solid volume.
    pub fn grain_volume_cm3(&self) -> f64 {
        let (r, h) = (
            f64::from(self.grain_radius_cm),
            f64::from(self.grain_half_length_cm),
        );
        std::f64::consts::PI * r * r * (2.0 * h) + 4.0 / 3.0 * std::f64::consts::PI * r * r * r
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_settings_are_refused_by_name_and_toml_round_trips() {
        let config = ParticleConfig {
            friction: 3.0,
            ..ParticleConfig::default()
        };
        let error = config.validate().unwrap_err();
        assert_eq!(error.field, "friction");
        assert!(error.to_string().contains("particles.friction"), "{error}");
        let text = toml::to_string(&ParticleConfig::default()).unwrap();
        let back: ParticleConfig = toml::from_str(&text).unwrap();
        assert_eq!(back, ParticleConfig::default());
        assert!(toml::from_str::<ParticleConfig>("spin = 1").is_err());
    }
}
