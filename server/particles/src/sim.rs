//! [`ParticleSim`]: the grains, the spoon and the depth camera behind [`Cell`].

use std::collections::HashSet;

use rapier3d::prelude::{RigidBodyHandle, Vector};
use scoopnet_world::{
    ActionBounds, ActionError, ActionOutcome, CameraCalibration, Cell, CellError, DepthFrame,
    DepthRenderer, Executed, HeightMap, ScoopDump, SimConfig, SimRng, Tray, TrayConfig, TrayGrid,
};

use crate::{GrainWorld, ParticleConfig, grains, spoon};

/// A grain moved this far along the floor without being scooped was pushed.
const PUSHED_CM: f32 = 1.0;

/// A tray of rigid grains, a spoon and a depth camera. Same seed, same result.
pub struct ParticleSim {
    config: SimConfig,
    particles: ParticleConfig,
    grains: GrainWorld,
    grid: TrayGrid,
    bounds: ActionBounds,
    renderer: DepthRenderer,
    camera_rng: SimRng,
    /// The media's surface now (it changes only when the spoon acts).
    surface: HeightMap,
    frames: u64,
    seed: u64,
    episodes: u64,
    /// Grains wiped from the bowl after a pour (stuck in it), for the mass balance.
    in_spoon: usize,
    initial_grains: usize,
}

impl std::fmt::Debug for ParticleSim {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ParticleSim")
            .field("grains", &self.grains.grain_count())
            .field("seed", &self.seed)
            .finish()
    }
}

impl ParticleSim {
    /// A fresh episode: the initial media dropped into its half and settled. Both configs
    /// must be valid.
    pub fn new(config: SimConfig, particles: ParticleConfig, seed: u64) -> Self {
        let grains = GrainWorld::new(&config, &particles, seed);
        let grid = TrayGrid::new(&config.tray);
        let bounds = ActionBounds::for_tray(&config.tray);
        let renderer = DepthRenderer::new(&config.camera, &config.tray);
        let camera_rng = SimRng::seed_from_u64(seed).fork();
        let surface = grains.height_map(config.tray.wall_height_cm as f32);
        let initial_grains = grains.grain_count();
        Self {
            config,
            particles,
            grains,
            grid,
            bounds,
            renderer,
            camera_rng,
            surface,
            frames: 0,
            seed,
            episodes: 0,
            in_spoon: 0,
            initial_grains,
        }
    }

    pub fn config(&self) -> &SimConfig {
        &self.config
    }

    pub fn particles(&self) -> &ParticleConfig {
        &self.particles
    }

    pub fn grains(&self) -> &GrainWorld {
        &self.grains
    }

    /// The true surface, as media thickness (the height-field world's `height_map`).
    pub fn height_map(&self) -> HeightMap {
        self.surface.clone()
    }

    /// Grains in the tray, spilled, and wiped from the spoon: always the initial count.
    pub fn grain_balance(&self) -> (usize, usize, usize, usize) {
        (
            self.grains.grain_count(),
            self.grains.spilled,
            self.in_spoon,
            self.initial_grains,
        )
    }

    /// The media spilled into the catch tray so far.
    pub fn spilled_cm3(&self) -> f64 {
        self.grains.volume_of(self.grains.spilled)
    }

    /// Validates and runs one scoop & dump, with the settling after it.
    pub fn step(&mut self, action: &ScoopDump) -> Result<ActionOutcome, ActionError> {
        action.validate(&self.bounds)?;
        let (keys, phases, sweep) = spoon::trajectory(
            action,
            &self.config,
            &self.particles,
            &self.grid,
            &self.surface,
        );
        let wall = self.config.tray.wall_height_cm as f32;
        let dt = self.particles.dt_s;
        let spilled_before = self.grains.spilled;
        let start: Vec<(RigidBodyHandle, Vector)> = self.positions();
        // Only the media near the bowl (where it is and where it will be at the next check),
        // or moving, is simulated: per-grain sleeping.
        let margin = self.particles.awake_margin_cm;
        let focus = |t: f32| {
            [t, t + grains::ACTIVITY_CHECK_S]
                .map(|t| {
                    spoon::bowl_focus(
                        &self.config.spoon,
                        &self.particles,
                        &spoon::pose_at(&keys, t),
                        margin,
                    )
                })
                .to_vec()
        };
        self.grains.begin_activity(focus(0.0));
        let mut after_scoop = None;
        let mut scooped: HashSet<RigidBodyHandle> = HashSet::new();
        let mut lifted = 0;
        let above_walls = |sim: &Self| -> HashSet<RigidBodyHandle> {
            sim.positions()
                .into_iter()
                .filter(|(_, p)| p.z > wall)
                .map(|(h, _)| h)
                .collect()
        };
        let mut t = 0.0;
        let steps = (phases.left_s / dt).ceil() as usize;
        for _ in 0..steps {
            t += dt;
            let pose = spoon::pose_at(&keys, t);
            if let Some(spoon) = self.grains.world.bodies.get_mut(self.grains.spoon) {
                spoon.set_next_kinematic_position(pose);
            }
            self.grains.set_focus(focus(t));
            self.grains.step();
            if after_scoop.is_none() && t >= phases.lifted_s {
                after_scoop = Some(self.grains.height_map(wall));
                lifted = above_walls(self).len();
            }
            // What is still in the bowl over the dump point was carried out; what fell off on
            // the way was spilled back while lifting.
            if scooped.is_empty() && t >= phases.over_dump_s {
                scooped = above_walls(self);
            }
        }
        let carried_to_dump = scooped.len();
        // What stays in the bowl after the pour is wiped off (it is not the tray's), and the
        // spoon leaves.
        let poured = spoon::pose_at(&keys, phases.left_s);
        let (spoon_config, particles) = (&self.config.spoon, &self.particles);
        let stuck = self.grains.remove_where(|p| {
            p.z > wall + 5.0 || spoon::in_bowl(spoon_config, particles, &poured, p)
        });
        if let Some(spoon) = self.grains.world.bodies.get_mut(self.grains.spoon) {
            spoon.set_position(grains::parked_pose(&self.config), true);
        }
        self.in_spoon += stuck;
        self.grains.set_focus(Vec::new());
        self.grains.settle(self.particles.settle_max_s);
        self.grains.release();
        self.surface = self.grains.height_map(wall);
        let end: std::collections::HashMap<RigidBodyHandle, Vector> =
            self.positions().into_iter().collect();
        let pushed = start
            .iter()
            .filter(|(h, p)| {
                !scooped.contains(h)
                    && end.get(h).is_some_and(|q| {
                        ((q.x - p.x).powi(2) + (q.y - p.y).powi(2)).sqrt() > PUSHED_CM
                    })
            })
            .count();
        let spilled = self.grains.spilled - spilled_before;
        let volume = |n: usize| self.grains.volume_of(n);
        Ok(ActionOutcome {
            after_scoop: after_scoop.unwrap_or_else(|| self.surface.clone()),
            after: self.surface.clone(),
            scooped_cm3: volume(carried_to_dump),
            pushed_cm3: volume(pushed),
            dumped_cm3: volume(carried_to_dump.saturating_sub(stuck)),
            lift_spill_cm3: volume(lifted.saturating_sub(carried_to_dump)),
            spilled_cm3: volume(spilled),
            swept_length_cm: f64::from(sweep.length_cm),
        })
    }

    fn positions(&self) -> Vec<(RigidBodyHandle, Vector)> {
        self.grains
            .grains
            .iter()
            .filter_map(|&g| {
                self.grains
                    .world
                    .bodies
                    .get(g)
                    .map(|b| (g, b.translation()))
            })
            .collect()
    }

    fn render_map(&mut self, map: &HeightMap) -> DepthFrame {
        let period_ns = (1.0e9 / self.config.camera.fps) as u64;
        let timestamp_ns = self.frames * period_ns;
        self.frames += 1;
        let tray =
            Tray::from_height_map(&self.config.tray, map).expect("the surface has the tray's grid");
        self.renderer
            .render(&tray, timestamp_ns, Some(&mut self.camera_rng))
    }

    /// A frame with the configured sensor noise.
    pub fn render(&mut self) -> DepthFrame {
        let surface = self.surface.clone();
        self.render_map(&surface)
    }
}

impl Cell for ParticleSim {
    fn calibration(&self) -> CameraCalibration {
        self.renderer.calibration.clone()
    }

    fn tray_config(&self) -> TrayConfig {
        self.config.tray.clone()
    }

    fn execute(&mut self, action: &ScoopDump) -> Result<Executed, CellError> {
        let outcome = self.step(action)?;
        let after_scoop_frame = Some(self.render_map(&outcome.after_scoop));
        Ok(Executed {
            action: *action,
            truth: Some(outcome),
            after_scoop_frame,
        })
    }

    fn depth_frame(&mut self) -> Result<DepthFrame, CellError> {
        Ok(self.render())
    }

    fn reset_episode(&mut self) -> Result<(), CellError> {
        self.episodes += 1;
        let seed = self.seed.wrapping_add(self.episodes.wrapping_mul(7919));
        self.grains = GrainWorld::new(&self.config, &self.particles, seed);
        self.surface = self
            .grains
            .height_map(self.config.tray.wall_height_cm as f32);
        self.in_spoon = 0;
        self.initial_grains = self.grains.grain_count();
        Ok(())
    }
}
