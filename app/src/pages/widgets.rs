//! Pieces several pages share: the live height-map canvas, state badges, number formatting.

use std::cell::Cell;
use std::rc::Rc;

use leptos::html::Canvas;
use leptos::prelude::*;

use crate::colormap::{HEIGHT_SCALE_MM, Scale};
use crate::draw::{Legend, clear_overlay, draw_action, draw_contours, draw_grid, draw_region};
use crate::live::LiveLink;
use crate::wire::{Action, CellState, GridFrame, GridKind, GridValues, Proposals};

/// What a map canvas shows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MapMode {
    /// The live height-map (viridis, 0 to the legend's maximum).
    Height,
    /// Live minus goal (red over the goal, blue under it).
    Difference,
}

/// What every error on these pages is (a tooltip beside each).
pub const ERROR_WITH_SPILL: &str = "region error with spill: the mean |height − goal| over the cells the goal is judged on (outside them veiled on the map), plus the media that left the tray, spread over them (mm)";

/// A labelled number input bound to `value`. What does not parse reads as 0, which the
/// server refuses by name, so a careless entry gets its error rather than a silent default.
#[component]
pub fn NumberField<T>(
    id: &'static str,
    label: &'static str,
    min: u32,
    max: u32,
    value: RwSignal<T>,
) -> impl IntoView
where
    T: std::str::FromStr + Default + ToString + Send + Sync + 'static,
{
    view! {
        <label>
            {label}
            <input id=id type="number" min=min max=max
                prop:value=move || value.with(ToString::to_string)
                on:input=move |ev| value.set(event_target_value(&ev).parse().unwrap_or_default()) />
        </label>
    }
}

/// A Unix time in ms as `YYYY-MM-DD HH:MM UTC` (the same on every operator's screen).
pub fn utc_minute(unix_ms: u64) -> String {
    let minutes = unix_ms / 60_000;
    let (days, minute_of_day) = (minutes / 1440, minutes % 1440);
    // Civil date from days since 1970-01-01 (Howard Hinnant's algorithm).
    let z = days as i64 + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}-{month:02}-{day:02} {:02}:{:02} UTC",
        minute_of_day / 60,
        minute_of_day % 60
    )
}

/// A span for people: "4.7 s", "12 min", "3.2 h".
pub fn span(seconds: f64) -> String {
    if seconds < 60.0 {
        format!("{seconds:.1} s")
    } else if seconds < 3600.0 {
        format!("{:.0} min", seconds / 60.0)
    } else {
        format!("{:.1} h", seconds / 3600.0)
    }
}

/// `n` and the noun, singular for one: "1 action", "3 actions".
pub fn count(n: impl Into<u64>, noun: &str) -> String {
    let n = n.into();
    if n == 1 {
        format!("1 {noun}")
    } else {
        format!("{n} {noun}s")
    }
}

/// Millimetres with two decimals, or a dash.
pub fn mm(value: Option<f64>) -> String {
    value
        .filter(|v| v.is_finite())
        .map_or_else(|| "–".to_owned(), |v| format!("{v:.2} mm"))
}

fn f32_values(frame: &GridFrame) -> Option<&[f32]> {
    match &frame.values {
        GridValues::F32(v) => Some(v),
        GridValues::U16(_) => None,
    }
}

/// The state badge (`idle`, `autonomous 12/100`, `error`...).
#[component]
pub fn StateBadge(#[prop(into)] state: Signal<Option<CellState>>) -> impl IntoView {
    let label = move || match state.get() {
        None => "unknown".to_owned(),
        Some(CellState::Autonomous {
            done,
            total,
            paused,
        }) => {
            format!(
                "{} {done}/{total}",
                if paused { "paused" } else { "autonomous" }
            )
        }
        Some(s) => s.label().to_owned(),
    };
    let kind = move || state.get().map_or("unknown", |s| s.label());
    view! { <span class="badge" data-state=kind>{label}</span> }
}

/// A cell's live height-map with the goal's contours and the last action over it, and the
/// legend. Redraws on the animation frame after a new frame arrives; never re-renders.
#[component]
pub fn LiveMap(
    cell: u8,
    #[prop(into)] mode: Signal<MapMode>,
    /// Also draw this action (a preview candidate) over the map.
    #[prop(optional, into)]
    action: Option<Signal<Option<Action>>>,
    #[prop(optional)] large: bool,
    /// Leave the colour legend out (the dashboard shows one for all its tiles).
    #[prop(optional)]
    no_legend: bool,
) -> impl IntoView {
    let link = expect_context::<LiveLink>();
    let grid = NodeRef::<Canvas>::new();
    let overlay = NodeRef::<Canvas>::new();
    let drawn = Rc::new(Cell::new((u64::MAX, u64::MAX, false)));
    Effect::new(move |_| {
        link.tick.track();
        let mode = mode.get();
        let Some(canvas) = grid.get() else { return };
        // Borrow both frames from the store: nothing is copied unless something is drawn.
        link.frames.with_value(|frames| {
            let frames = frames.borrow();
            let Some(frame) = frames.get(cell, GridKind::HeightMap) else {
                return;
            };
            let goal = frames.get(cell, GridKind::Goal);
            let key = (
                frame.seq,
                goal.map_or(u64::MAX, |g| g.seq),
                mode == MapMode::Difference,
            );
            if drawn.get() == key {
                return;
            }
            drawn.set(key);
            let Some(values) = f32_values(frame) else {
                return;
            };
            let goal_values = goal.and_then(f32_values);
            let (w, h) = (usize::from(frame.width), usize::from(frame.height));
            match (mode, goal_values) {
                (MapMode::Difference, Some(goal)) if goal.len() == values.len() => {
                    let diff: Vec<f32> = values.iter().zip(goal).map(|(v, g)| v - g).collect();
                    draw_grid(&canvas, &diff, w, h, Scale::Diverging { span: 20.0 }, true);
                }
                _ => {
                    draw_grid(
                        &canvas,
                        values,
                        w,
                        h,
                        Scale::Sequential {
                            max: HEIGHT_SCALE_MM,
                        },
                        true,
                    );
                }
            }
        });
    });
    type OverlayKey = (u64, u64, Option<u64>, Option<Action>);
    let overlay_key = Rc::new(Cell::new(None::<OverlayKey>));
    Effect::new(move |_| {
        link.tick.track();
        let last = link
            .infos
            .with(|i| i.get(&cell).and_then(|c| c.last_action.clone()));
        let extra = action.and_then(|a| a.get());
        let Some(canvas) = overlay.get() else { return };
        let goal_seq = link.with_frame(cell, GridKind::Goal, |g| g.seq);
        // The region's frame follows its goal's: redraw when either arrives.
        let region_seq = link.with_frame(cell, GridKind::Region, |g| g.seq);
        let key = (
            goal_seq.unwrap_or(0),
            region_seq.unwrap_or(u64::MAX),
            last.as_ref().map(|a| a.index),
            extra,
        );
        if overlay_key.replace(Some(key)) == Some(key) {
            return;
        }
        let (w, h, cell_cm) = link
            .with_frame(cell, GridKind::HeightMap, |f| {
                (
                    usize::from(f.width),
                    usize::from(f.height),
                    f64::from(f.cell_cm),
                )
            })
            .unwrap_or((64, 48, 1.0));
        let Some(ctx) = clear_overlay(&canvas, w, h) else {
            return;
        };
        let _ = link.with_frame(cell, GridKind::Region, |region| {
            if let Some(values) = f32_values(region) {
                let inside: Vec<bool> = values.iter().map(|&v| v > 0.5).collect();
                draw_region(
                    &ctx,
                    &inside,
                    usize::from(region.width),
                    usize::from(region.height),
                );
            }
        });
        let _ = link.with_frame(cell, GridKind::Goal, |goal| {
            if let Some(values) = f32_values(goal) {
                draw_contours(
                    &ctx,
                    values,
                    usize::from(goal.width),
                    usize::from(goal.height),
                );
            }
        });
        if let Some(last) = &last {
            draw_action(&ctx, &last.action, h, cell_cm, 0.55);
        }
        if let Some(extra) = &extra {
            draw_action(&ctx, extra, h, cell_cm, 1.0);
        }
    });
    let class = if large { "map map-large" } else { "map" };
    let legend = Signal::derive(move || {
        if mode.get() == MapMode::Difference {
            20.0
        } else {
            HEIGHT_SCALE_MM
        }
    });
    view! {
        <div class=class>
            <div class="map-stack">
                <canvas node_ref=grid class="map-grid" aria-label=format!("cell {cell} live height-map")></canvas>
                <canvas node_ref=overlay class="map-overlay" aria-hidden="true"></canvas>
            </div>
            {(!no_legend).then(move || view! {
                <Show
                    when=move || mode.get() == MapMode::Height
                    fallback=move || view! { <p class="legend diff-legend">"blue: under the goal · red: over it · ±" {move || format!("{:.0}", legend.get())} " mm"</p> }
                >
                    <Legend max_mm=Signal::derive(|| HEIGHT_SCALE_MM) />
                </Show>
            }.into_any())}
        </div>
    }
}

/// Where CEM's first candidates come from: guided (scoops through the media's surplus toward
/// the goal's deficit) or uniform (the paper's sampler).
#[component]
pub fn ProposalsSelect(id: &'static str, value: RwSignal<Proposals>) -> impl IntoView {
    view! {
        <label title="guided: most first candidates scoop where the media is in surplus and dump where the goal lacks it; uniform: the paper's sampler">
            "first candidates"
            <select id=id on:change=move |ev| {
                let key = event_target_value(&ev);
                if let Some(p) = Proposals::ALL.into_iter().find(|p| p.key() == key) {
                    value.set(p);
                }
            }>
                {Proposals::ALL.into_iter().map(|p| view! {
                    <option value=p.key() selected=move || value.get() == p>{p.label()}</option>
                }).collect_view()}
            </select>
        </label>
    }
}

/// A static grid (a goal thumbnail, a model's prediction), drawn once per change of `grid`.
#[component]
pub fn GridView(
    #[prop(into)] grid: Signal<Option<crate::wire::Grid>>,
    #[prop(optional, into)] max_mm: Option<Signal<f32>>,
    #[prop(into)] label: String,
) -> impl IntoView {
    let canvas = NodeRef::<Canvas>::new();
    Effect::new(move |_| {
        let grid = grid.get();
        let Some(node) = canvas.get() else { return };
        if let Some(grid) = grid {
            let max = max_mm.map_or(HEIGHT_SCALE_MM, |m| m.get());
            draw_grid(
                &node,
                &grid.heights_mm,
                grid.width,
                grid.height,
                Scale::Sequential { max },
                true,
            );
        }
    });
    view! { <canvas node_ref=canvas class="thumb" aria-label=label></canvas> }
}

/// A cell's goal as a grid, from its latest goal frame (moves with `tick`).
pub fn goal_grid(link: LiveLink, cell: u8) -> Signal<Option<crate::wire::Grid>> {
    let seen = RwSignal::new(None::<(u64, crate::wire::Grid)>);
    Effect::new(move |_| {
        link.tick.track();
        let seen_seq = seen.with_untracked(|s| s.as_ref().map(|(k, _)| *k));
        if link.with_frame(cell, GridKind::Goal, |g| g.seq) == seen_seq {
            return;
        }
        let current = link.with_frame(cell, GridKind::Goal, |g| {
            (
                g.seq,
                f32_values(g).map(<[f32]>::to_vec),
                g.width,
                g.height,
                g.cell_cm,
            )
        });
        if let Some((seq, Some(values), w, h, cell_cm)) = current {
            seen.set(Some((
                seq,
                crate::wire::Grid {
                    width: usize::from(w),
                    height: usize::from(h),
                    cell_cm,
                    heights_mm: values,
                },
            )));
        }
    });
    Signal::derive(move || seen.get().map(|(_, g)| g))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn times_spans_and_counts_read_as_people_write_them() {
        assert_eq!(utc_minute(0), "1970-01-01 00:00 UTC");
        // 2026-12-15 10:43:58 UTC.
        assert_eq!(utc_minute(1_797_331_438_000), "2026-12-15 10:43 UTC");
        assert_eq!(utc_minute(951_782_400_000), "2000-02-29 00:00 UTC");
        assert_eq!(span(4.71), "4.7 s");
        assert_eq!(span(720.0), "12 min");
        assert_eq!(span(11_520.0), "3.2 h");
        assert_eq!(count(1u64, "action"), "1 action");
        assert_eq!(count(3u64, "file"), "3 files");
    }
}
