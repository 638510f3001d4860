//! The goal options of `plan` and `eval`: `--goal FILE` (a 16-bit grey PNG in mm, or a JSON
//! grid), `--glyph TEXT [--font FILE]`, or `--pile x,y,sigma,volume`; none of them means the
//! pile task's pile; `--remainder` says where the media the shape leaves over goes, `--region`
//! where the goal is judged and `--target` whether the planner gets it as drawn or as its
//! holdable shape. What they mean is [`scoopnet_goals::GoalSource`]'s to say.

use std::path::PathBuf;

use scoopnet_goals::{
    GoalOptions, GoalSource, PileSpec, RegionChoice, Remainder, ResolvedGoal, Target,
};
use scoopnet_world::SimConfig;

/// The goal options shared by `plan` and `eval`.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct GoalArgs {
    /// A goal height-map: a 16-bit greyscale PNG (one pixel per 1 cm cell, row 0 at y = 0,
    /// values in mm) or a JSON grid {"width","height","cell_cm","heights_mm":[row-major]},
    /// optionally with the region it is judged on, "region":{"width","height","runs":[[first
    /// cell, cells],...]} (as `plan --json` writes it).
    #[arg(long, value_name = "FILE", group = "goal_source")]
    pub goal: Option<PathBuf>,
    /// Text as the goal, e.g. G: its ink over the empty half, 1000 cm³ of media, in Libre
    /// Baskerville Bold unless --font is given.
    #[arg(long, value_name = "TEXT", group = "goal_source")]
    pub glyph: Option<String>,
    /// A TrueType/OpenType font for --glyph.
    #[arg(long, value_name = "FILE", requires = "glyph")]
    pub font: Option<PathBuf>,
    /// A Gaussian pile: centre x,y (cm, tray frame), sigma (cm), volume (cm³),
    /// e.g. 48,24,6,1000.
    #[arg(long, value_name = "X,Y,SIGMA,VOLUME", group = "goal_source")]
    pub pile: Option<PileSpec>,
    /// Where the media the goal's shape does not hold goes, so that the goal holds the
    /// tray's media and its error can reach 0: source-half (levelled over the half the media
    /// starts in), whole-tray (levelled over both halves) or none (the shape alone, as in the
    /// paper: the error then has a floor, the remainder spread over the tray).
    #[arg(long, value_name = "RULE", default_value_t = Remainder::SourceHalf)]
    pub remainder: Remainder,
    /// Where the goal is judged (the error CEM minimises and every report gives): auto (the
    /// half the shape is drawn in, the other half being its supply; the whole tray for a
    /// shape across both halves, or the region a goal file carries), left-half, right-half
    /// or whole-tray.
    #[arg(long, value_name = "REGION", default_value_t = RegionChoice::Auto)]
    pub region: RegionChoice,
    /// The goal the planner is given: holdable (the nearest shape the beans can hold at the
    /// same volume, no steeper than their angle of repose; a goal within the angle is
    /// itself) or drawn (as given, however steep). Reports give the error to both.
    #[arg(long, value_name = "TARGET", default_value_t = Target::Holdable)]
    pub target: Target,
}

impl GoalArgs {
    /// Whether any goal option was given.
    pub fn is_set(&self) -> bool {
        self.goal.is_some() || self.glyph.is_some() || self.pile.is_some()
    }

    /// Where the goal comes from (the pile task's pile when nothing was given).
    pub fn source(&self) -> GoalSource {
        if let Some(path) = &self.goal {
            GoalSource::File(path.clone())
        } else if let Some(text) = &self.glyph {
            GoalSource::Glyph {
                text: text.clone(),
                font: self.font.clone(),
            }
        } else if let Some(pile) = &self.pile {
            GoalSource::Pile(pile.clone())
        } else {
            GoalSource::PaperPile
        }
    }

    /// The goal: the shape checked against the tray, completed by `--remainder`, judged on
    /// `--region`, and its holdable shape beside it (`--target` says which the planner gets).
    pub fn resolve(&self, config: &SimConfig) -> anyhow::Result<ResolvedGoal> {
        let options = GoalOptions {
            remainder: self.remainder,
            region: self.region.clone(),
            target: self.target,
        };
        self.source().resolve(config, &options)
    }
}
