//! The grains and how they are simulated: the `[particles]` settings.

use serde::{Deserialize, Serialize};

/// A setting outside its range.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("particles.{field}: {message}")]
pub struct ParticleConfigError {
    pub field: &'static str,
    pub message: String,
}

/// The grain's shape. Both are a core swept by a sphere of [`ParticleConfig::grain_radius_cm`]
/// (so contacts stay cheap and the height-map reads the same way).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum GrainShape {
    /// A flattened, rounded slab at a pinto bean's outline: a rectangle of 2 ×
    /// `grain_half_width_cm` by 2 × `grain_half_length_cm` swept by the radius (rapier's round
    /// cuboid), as thick as twice the radius. It lies flat and slides; it does not roll.
    #[default]
    Bean,
    /// A capsule: a segment of 2 × `grain_half_length_cm` swept by the radius
    /// (`grain_half_width_cm` is not used). Round across its axis, it rolls unless damped:
    /// the earlier coarse-graining (four beans to a grain: radius 0.5, half-length 0.35).
    Capsule,
    /// Two capsules side by side (`grain_half_width_cm` either side of the axis): the bean's
    /// outline with a groove along its top, from cheap capsule contacts.
    TwinCapsule,
    /// A box with the bean's outline: 2 × (half width + radius) by 2 × (half length + radius)
    /// by 2 × radius, with sharp edges.
    Cuboid,
}

/// The grains (pinto beans, one grain for about two beans' volume) and the simulation's time
/// step.
///
/// A pinto bean is about 15 × 10 × 6 mm and 0.45 g. The default grain has that outline (a
/// [`GrainShape::Bean`] slab, 1.5 × 1.0 × 0.6 cm; being boxier than a bean it holds 0.70 cm³,
/// about two beans' solid volume), so a spoonful is some sixty grains and lands as a heap of
/// them. The bed's bulk volume is shared equally among the grains, so volumes and masses come
/// out as the height-field world's. Flat grains interlock and stand at an angle of repose set by
/// friction (measured by [`crate::repose`], not configured).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ParticleConfig {
    /// Default `bean`.
    pub grain_shape: GrainShape,
    /// The sweeping sphere's radius: half the grain's thickness. Default 0.3 cm.
    pub grain_radius_cm: f32,
    /// Half the core's length (the grain is this × 2 + 2 × radius long). Default 0.45 cm.
    pub grain_half_length_cm: f32,
    /// Half the core's width, for a bean (it is this × 2 + 2 × radius wide). Default 0.2 cm.
    pub grain_half_width_cm: f32,
    /// Coulomb friction of grains with grains, the tray's floor and walls. Default 0.8.
    pub friction: f32,
    /// Coulomb friction of grains with the spoon (polished steel: beans slide on it).
    /// Default 0.4.
    pub spoon_friction: f32,
    /// Default 0.05.
    pub restitution: f32,
    /// Angular damping (1/s): rolling resistance. A capsule is round across and would roll
    /// over a floor for ever without it (it needed 4); a flat bean does not roll. Default 1.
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
    /// [`crate::grains::GrainWorld::begin_activity`]). Default 3 cm.
    pub awake_margin_cm: f32,
    /// Solver iterations per step. Default 4.
    pub solver_iterations: usize,
    /// The bowl is a box that holds this × the spoon's level capacity (a real bowl is rounded,
    /// and heaps its load: a box as deep as the spoon would hold three times too much). Set
    /// so that a front scoop of a full bed carries what the height-field spoon does (20–55
    /// cm³). Default 1.0.
    pub bowl_box_fill: f32,
    /// The share of the bed's bulk volume the grains fill, which sets how many make the
    /// initial media. Default 0.69 (measured: at 0.6 a settled bed of beans came to 0.875
    /// of the media's volume; capsules pack at 0.6).
    pub solid_fraction: f32,
}

impl Default for ParticleConfig {
    fn default() -> Self {
        Self {
            grain_shape: GrainShape::Bean,
            grain_radius_cm: 0.3,
            grain_half_length_cm: 0.45,
            grain_half_width_cm: 0.2,
            friction: 0.8,
            spoon_friction: 0.4,
            restitution: 0.05,
            rolling_damping: 1.0,
            density_g_cm3: 1.2,
            dt_s: 1.0 / 150.0,
            spoon_speed_cm_s: 20.0,
            settle_max_s: 2.0,
            awake_margin_cm: 3.0,
            solver_iterations: 4,
            bowl_box_fill: 0.6,
            solid_fraction: 0.69,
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
        within("grain_half_width_cm", self.grain_half_width_cm, 0.0, 2.0)?;
        within("friction", self.friction, 0.0, 2.0)?;
        within("spoon_friction", self.spoon_friction, 0.0, 2.0)?;
        within("restitution", self.restitution, 0.0, 1.0)?;
        within("rolling_damping", self.rolling_damping, 0.0, 100.0)?;
        within("density_g_cm3", self.density_g_cm3, 0.1, 20.0)?;
        within("dt_s", self.dt_s, 1.0 / 2000.0, 1.0 / 30.0)?;
        within("spoon_speed_cm_s", self.spoon_speed_cm_s, 1.0, 100.0)?;
        within("settle_max_s", self.settle_max_s, 0.0, 30.0)?;
        within("awake_margin_cm", self.awake_margin_cm, 0.0, 1000.0)?;
        within("bowl_box_fill", self.bowl_box_fill, 0.2, 3.0)?;
        within("solid_fraction", self.solid_fraction, 0.2, 0.9)?;
        if !(1..=50).contains(&self.solver_iterations) {
            return Err(ParticleConfigError {
                field: "solver_iterations",
                message: format!("must be in [1, 50], got {}", self.solver_iterations),
            });
        }
        Ok(())
    }

    /// Half the core's extent along the grain's local x (width) and z (length): the core is
    /// the rectangle (or, for a capsule, the segment) the sphere sweeps.
    pub fn core_half_extents_cm(&self) -> (f32, f32) {
        match self.grain_shape {
            GrainShape::Bean | GrainShape::Cuboid | GrainShape::TwinCapsule => {
                (self.grain_half_width_cm, self.grain_half_length_cm)
            }
            GrainShape::Capsule => (0.0, self.grain_half_length_cm),
        }
    }

    /// The grain's longest extent, end to end.
    pub fn grain_length_cm(&self) -> f32 {
        let (w, h) = self.core_half_extents_cm();
        2.0 * (w.hypot(h) + self.grain_radius_cm)
    }

    /// One grain's solid volume: the core swept by the sphere (Steiner's formula for a box
    /// of sides a × b × 0 and a sphere of radius r: 2abr + πr²(a + b) + 4/3 πr³).
    pub fn grain_volume_cm3(&self) -> f64 {
        let (w, h) = self.core_half_extents_cm();
        let (a, b, r) = (
            2.0 * f64::from(w),
            2.0 * f64::from(h),
            f64::from(self.grain_radius_cm),
        );
        let pi = std::f64::consts::PI;
        match self.grain_shape {
            GrainShape::Cuboid => return (a + 2.0 * r) * (b + 2.0 * r) * 2.0 * r,
            GrainShape::TwinCapsule => {
                // Two capsules, less the lens where they overlap (about a cylinder's).
                let one = pi * r * r * b + 4.0 / 3.0 * pi * r * r * r;
                let overlap = if a < 2.0 * r {
                    let d = a;
                    let lens = 2.0 * r * r * (d / (2.0 * r)).acos()
                        - 0.5 * d * (4.0 * r * r - d * d).sqrt();
                    lens * (b + 4.0 / 3.0 * r)
                } else {
                    0.0
                };
                return 2.0 * one - overlap;
            }
            _ => {}
        }
        2.0 * a * b * r + pi * r * r * (a + b) + 4.0 / 3.0 * pi * r * r * r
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
        // The shapes the README compares the beans with.
        for name in ["capsules", "cuboids"] {
            let path = format!(
                "{}/../../assets/particles/shapes/{name}.toml",
                env!("CARGO_MANIFEST_DIR")
            );
            let text = std::fs::read_to_string(&path).unwrap();
            let config: ParticleConfig = toml::from_str(&text).unwrap();
            config.validate().unwrap();
            assert_ne!(config.grain_shape, GrainShape::Bean, "{path}");
        }
    }
}
