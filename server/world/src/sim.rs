//! The simulated cell: a tray, its physics and its camera behind the [`Cell`] interface.

use crate::action::{ActionBounds, ActionError, ScoopDump};
use crate::camera::{CameraCalibration, DepthFrame, DepthRenderer};
use crate::cell::{Cell, CellError, Executed};
use crate::config::SimConfig;
use crate::heightmap::HeightMap;
use crate::rng::SimRng;
use crate::scoop::{ActionOutcome, Physics, scoop_dump};
use crate::tray::Tray;

/// A simulated tray of beans with a spoon and a depth camera. Same seed, same result.
#[derive(Debug, Clone)]
pub struct Simulator {
    config: SimConfig,
    tray: Tray,
    physics: Physics,
    bounds: ActionBounds,
    renderer: DepthRenderer,
    rng: SimRng,
    camera_rng: SimRng,
    frames: u64,
    seed: u64,
}

impl Simulator {
    /// A fresh episode: the initial media levelled in one half. `config` must be valid.
    pub fn new(config: SimConfig, seed: u64) -> Self {
        let tray = Tray::levelled(&config.tray, &config.media);
        Self::with_tray(config, tray, seed)
    }

    /// Starts from a given tray state.
    pub fn with_tray(config: SimConfig, tray: Tray, seed: u64) -> Self {
        let physics = Physics::new(&config, &tray);
        let bounds = ActionBounds::for_tray(&config.tray);
        let renderer = DepthRenderer::new(&config.camera, &config.tray);
        let mut rng = SimRng::seed_from_u64(seed);
        let camera_rng = rng.fork();
        Self {
            config,
            tray,
            physics,
            bounds,
            renderer,
            rng,
            camera_rng,
            frames: 0,
            seed,
        }
    }

    pub fn config(&self) -> &SimConfig {
        &self.config
    }

    pub fn seed(&self) -> u64 {
        self.seed
    }

    pub fn tray(&self) -> &Tray {
        &self.tray
    }

    /// What the simulated arm can do: every parameter over its whole range (`for_tray`), a
    /// dump over the rim included. The policy's narrower bounds are `ActionBounds::for_config`.
    pub fn bounds(&self) -> &ActionBounds {
        &self.bounds
    }

    pub fn physics(&self) -> &Physics {
        &self.physics
    }

    /// The true height-map.
    pub fn height_map(&self) -> HeightMap {
        self.tray.height_map()
    }

    /// Validates and runs one scoop & dump.
    pub fn step(&mut self, action: &ScoopDump) -> Result<ActionOutcome, ActionError> {
        action.validate(&self.bounds)?;
        Ok(scoop_dump(
            &mut self.tray,
            action,
            &self.physics,
            &mut self.rng,
        ))
    }

    /// Resets to the start of an episode, keeping the random stream going.
    pub fn reset(&mut self) {
        self.tray = Tray::levelled(&self.config.tray, &self.config.media);
    }

    /// Renders a frame with the configured sensor noise (exact if noise is disabled).
    pub fn render(&mut self) -> DepthFrame {
        let period_ns = (1.0e9 / self.config.camera.fps) as u64;
        let timestamp_ns = self.frames * period_ns;
        self.frames += 1;
        self.renderer
            .render(&self.tray, timestamp_ns, Some(&mut self.camera_rng))
    }

    /// Renders a noiseless frame.
    pub fn render_clean(&mut self) -> DepthFrame {
        self.renderer.render(&self.tray, 0, None)
    }
}

impl Cell for Simulator {
    fn calibration(&self) -> CameraCalibration {
        self.renderer.calibration.clone()
    }

    fn tray_config(&self) -> crate::config::TrayConfig {
        self.config.tray.clone()
    }

    fn execute(&mut self, action: &ScoopDump) -> Result<Executed, CellError> {
        let outcome = self.step(action)?;
        let after_scoop_frame =
            Tray::from_height_map(&self.config.tray, &outcome.after_scoop).map(|tray| {
                let period_ns = (1.0e9 / self.config.camera.fps) as u64;
                let timestamp_ns = self.frames * period_ns;
                self.frames += 1;
                self.renderer
                    .render(&tray, timestamp_ns, Some(&mut self.camera_rng))
            });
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
        self.reset();
        Ok(())
    }
}
