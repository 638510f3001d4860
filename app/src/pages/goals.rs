//! The goal designer: draw on the tray's grid with piles, glyphs and brushes; compare the
//! goal's volume with the media in the tray; see where it will be judged and where it stands
//! steeper than the beans can hold (with the nearest shape they can); save goals by name;
//! assign them to cells.

use leptos::html::Canvas;
use leptos::prelude::*;

use crate::colormap::{HEIGHT_SCALE_MM, Scale};
use crate::draw::{Legend, draw_grid, draw_marked, draw_region};
use crate::goal_edit::{Brush, History, path_segment};
use crate::live::LiveLink;
use crate::wire::{
    GlyphGoal, GoalRequest, GoalTarget, Grid, HoldableGoal, RegionChoice, Remainder, SavedGoal,
    SetGoal, TrayInfo,
};

/// The body of `POST /api/goals/holdable` and `PUT /api/cells/N/goal` without a target.
#[derive(Clone, serde::Serialize)]
struct ShapeCheck {
    #[serde(flatten)]
    goal: GoalRequest,
    remainder: Remainder,
    region: RegionChoice,
}

/// The designer's tools.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Tool {
    Pile,
    Text,
    Raise,
    Lower,
    Smooth,
    Erase,
}

impl Tool {
    const ALL: [Tool; 6] = [
        Tool::Pile,
        Tool::Text,
        Tool::Raise,
        Tool::Lower,
        Tool::Smooth,
        Tool::Erase,
    ];

    fn label(self) -> &'static str {
        match self {
            Tool::Pile => "pile",
            Tool::Text => "text",
            Tool::Raise => "raise",
            Tool::Lower => "lower",
            Tool::Smooth => "smooth",
            Tool::Erase => "erase",
        }
    }

    /// The key that picks the tool (outside text fields).
    fn key(self) -> char {
        match self {
            Tool::Pile => 'p',
            Tool::Text => 't',
            Tool::Raise => 'r',
            Tool::Lower => 'l',
            Tool::Smooth => 's',
            Tool::Erase => 'e',
        }
    }

    fn brush(self) -> Option<Brush> {
        match self {
            Tool::Raise => Some(Brush::Raise),
            Tool::Lower => Some(Brush::Lower),
            Tool::Smooth => Some(Brush::Smooth),
            Tool::Erase => Some(Brush::Erase),
            _ => None,
        }
    }
}

#[component]
pub fn GoalsPage() -> impl IntoView {
    let link = expect_context::<LiveLink>();
    let tray = RwSignal::new(None::<TrayInfo>);
    let goal = RwSignal::new(None::<Grid>);
    let saved = RwSignal::new(Vec::<SavedGoal>::new());
    let message = RwSignal::new(None::<String>);
    let refresh_saved = move || {
        leptos::task::spawn_local(async move {
            if let Ok(list) = crate::api::get::<Vec<SavedGoal>>("/api/goals").await {
                saved.set(list);
            }
        });
    };
    Effect::new(move |_| {
        leptos::task::spawn_local(async move {
            if let Ok(info) = crate::api::get::<TrayInfo>("/api/tray").await {
                goal.set(Some(Grid::zeros(info.width, info.height, info.cell_cm)));
                tray.set(Some(info));
            }
        });
        refresh_saved();
    });
    let tool = RwSignal::new(Tool::Pile);
    let volume = RwSignal::new(1000.0f64);
    let remainder = RwSignal::new(Remainder::default());
    let radius = RwSignal::new(3.0f64);
    let strength = RwSignal::new(2.0f32);
    let text = RwSignal::new("G".to_owned());
    let size = RwSignal::new(20.0f64);
    let name = RwSignal::new(String::new());
    let assign_to = RwSignal::new(Vec::<u8>::new());
    let region = RwSignal::new(RegionChoice::Auto);
    let target = RwSignal::new(GoalTarget::Drawn);
    // The server's reading of the current drawing: its region and how it stands against the
    // angle of repose (or why it cannot be a goal); `None` until checked, cleared by edits.
    let checked = RwSignal::new(None::<Result<HoldableGoal, (Option<String>, String)>>);
    // Rules for the rest of the media under which a drawing refused for its remainder would
    // be a goal (each asked of the server in turn): the fixes the designer offers.
    let fixes = RwSignal::new(Vec::<Remainder>::new());
    // Each check's number: an answer to an older one is dropped, and an older check stops
    // probing fixes, so at most two checks are at the server at once (its limit).
    let generation = StoredValue::new(0u64);
    let check = move || {
        let Some(grid) = goal.get_untracked() else {
            return;
        };
        if grid.volume_cm3() <= 0.0 {
            checked.set(None);
            return;
        }
        let rule = remainder.get_untracked();
        let request = ShapeCheck {
            goal: GoalRequest::Grid(grid),
            remainder: rule,
            region: region.get_untracked(),
        };
        fixes.set(Vec::new());
        generation.update_value(|g| *g += 1);
        let mine = generation.get_value();
        leptos::task::spawn_local(async move {
            let answer = crate::api::call::<HoldableGoal>("POST", "/api/goals/holdable", &request)
                .await
                .map_err(|failure| (failure.error.field.clone(), failure.message()));
            if generation.get_value() != mine {
                return;
            }
            let for_remainder =
                matches!(&answer, Err((Some(field), _)) if field == "goal.remainder");
            checked.set(Some(answer));
            if for_remainder {
                let mut found = Vec::new();
                for other in Remainder::ALL.into_iter().filter(|r| *r != rule) {
                    let mut request = request.clone();
                    request.remainder = other;
                    let works =
                        crate::api::call::<HoldableGoal>("POST", "/api/goals/holdable", &request)
                            .await
                            .is_ok();
                    if generation.get_value() != mine {
                        return;
                    }
                    if works {
                        found.push(other);
                    }
                }
                fixes.set(found);
            }
        });
    };

    // Undo and redo (50 edits back); `edits` moves on every change so the buttons follow.
    let history = StoredValue::new(History::new(50));
    let edits = RwSignal::new(0u64);
    let record = move || {
        if let Some(g) = goal.get_untracked() {
            history.update_value(|h| h.record(&g));
            edits.update(|e| *e += 1);
            checked.set(None);
        }
    };
    // Undo (back) or redo (forward) one edit.
    let travel = move |forward: bool| {
        let Some(current) = goal.get_untracked() else {
            return;
        };
        let moved = history
            .try_update_value(|h| {
                if forward {
                    h.redo(&current)
                } else {
                    h.undo(&current)
                }
            })
            .flatten();
        if let Some(grid) = moved {
            goal.set(Some(grid));
            edits.update(|e| *e += 1);
            check();
        }
    };
    let undo = move || travel(false);
    let redo = move || travel(true);
    let can_undo = move || {
        edits.track();
        history.with_value(History::can_undo)
    };
    let can_redo = move || {
        edits.track();
        history.with_value(History::can_redo)
    };
    // Ctrl+Z undoes, Ctrl+Shift+Z (or Ctrl+Y) redoes; a letter picks a tool. Not while typing
    // in a field.
    let shortcuts = window_event_listener(leptos::ev::keydown, move |ev| {
        let typing = web_sys::window()
            .and_then(|w| w.document())
            .and_then(|d| d.active_element())
            .is_some_and(|el| matches!(el.tag_name().as_str(), "INPUT" | "SELECT" | "TEXTAREA"));
        if typing {
            return;
        }
        let key = ev.key().to_lowercase();
        if ev.ctrl_key() || ev.meta_key() {
            match (key.as_str(), ev.shift_key()) {
                ("z", false) => undo(),
                ("z", true) | ("y", _) => redo(),
                _ => return,
            }
            ev.prevent_default();
        } else if let Some(t) = Tool::ALL.into_iter().find(|t| key.chars().eq([t.key()])) {
            tool.set(t);
        }
    });
    on_cleanup(move || shortcuts.remove());

    let canvas = NodeRef::<Canvas>::new();
    let max_mm = Signal::derive(|| HEIGHT_SCALE_MM);
    Effect::new(move |_| {
        let Some(node) = canvas.get() else { return };
        goal.with(|g| {
            if let Some(g) = g {
                draw_grid(
                    &node,
                    &g.heights_mm,
                    g.width,
                    g.height,
                    Scale::Sequential {
                        max: max_mm.get_untracked(),
                    },
                    true,
                );
            }
        });
    });

    // Pointer position in tray cm (y up).
    let position = move |ev: &leptos::ev::PointerEvent| -> Option<(f64, f64)> {
        let node = canvas.get_untracked()?;
        let rect = node.get_bounding_client_rect();
        let info = tray.get_untracked()?;
        let cell = f64::from(info.cell_cm);
        let x = (f64::from(ev.client_x()) - rect.left()) / rect.width() * info.width as f64 * cell;
        let y = (1.0 - (f64::from(ev.client_y()) - rect.top()) / rect.height())
            * info.height as f64
            * cell;
        Some((x, y))
    };
    let drag = RwSignal::new(None::<(f64, f64)>);
    // Where the pointer is during a pile drag (the preview circle follows it).
    let drag_to = RwSignal::new(None::<(f64, f64)>);
    let wall = move || tray.get_untracked().map_or(100.0, |t| t.wall_mm);
    let dab = move |x: f64, y: f64| {
        if let Some(brush) = tool.get_untracked().brush() {
            goal.update(|g| {
                if let Some(g) = g {
                    g.brush(
                        brush,
                        x,
                        y,
                        radius.get_untracked(),
                        strength.get_untracked(),
                    );
                    g.clamp(wall());
                }
            });
        }
    };
    let place_text = move |x: f64, y: f64| {
        let request = GoalRequest::Glyph(GlyphGoal {
            text: text.get_untracked(),
            x_cm: x,
            y_cm: y,
            size_cm: size.get_untracked(),
            volume_cm3: volume.get_untracked(),
        });
        leptos::task::spawn_local(async move {
            match crate::api::call::<Grid>("POST", "/api/goals/render", &request).await {
                Ok(glyph) => {
                    record();
                    goal.update(|g| {
                        if let Some(g) = g {
                            g.add(&glyph);
                            g.clamp(wall());
                        }
                    });
                    check();
                }
                Err(failure) => message.set(Some(failure.message())),
            }
        });
    };
    let on_down = move |ev: leptos::ev::PointerEvent| {
        let Some((x, y)) = position(&ev) else { return };
        drag.set(Some((x, y)));
        match tool.get_untracked() {
            Tool::Text => place_text(x, y),
            Tool::Pile => {}
            // A whole stroke undoes at once.
            _ => {
                record();
                dab(x, y);
            }
        }
    };
    let on_move = move |ev: leptos::ev::PointerEvent| {
        if drag.get_untracked().is_none() || ev.buttons() == 0 {
            return;
        }
        let Some((x, y)) = position(&ev) else { return };
        if tool.get_untracked().brush().is_some() {
            dab(x, y);
        } else if tool.get_untracked() == Tool::Pile {
            drag_to.set(Some((x, y)));
        }
    };
    let on_up = move |ev: leptos::ev::PointerEvent| {
        let Some((x0, y0)) = drag.get_untracked() else {
            return;
        };
        drag.set(None);
        drag_to.set(None);
        match tool.get_untracked() {
            Tool::Pile => {
                // The drag's length sets the pile's width (a click gives 4 cm).
                let (x1, y1) = position(&ev).unwrap_or((x0, y0));
                let sigma = ((x1 - x0).hypot(y1 - y0) / 2.0).max(4.0);
                record();
                goal.update(|g| {
                    if let Some(g) = g {
                        g.add_pile(x0, y0, sigma, volume.get_untracked());
                        g.clamp(wall());
                    }
                });
                check();
            }
            // A stroke ended; a text is checked once the server rendered it.
            Tool::Text => {}
            _ => check(),
        }
    };
    // Keyboard: arrows move a cursor, Enter applies the tool there.
    let cursor = RwSignal::new((16.0f64, 24.0f64));
    let on_key = move |ev: leptos::ev::KeyboardEvent| {
        let (x, y) = cursor.get_untracked();
        let step = 2.0;
        let next = match ev.key().as_str() {
            "ArrowLeft" => (x - step, y),
            "ArrowRight" => (x + step, y),
            "ArrowUp" => (x, y + step),
            "ArrowDown" => (x, y - step),
            "Enter" | " " => {
                ev.prevent_default();
                match tool.get_untracked() {
                    Tool::Pile => {
                        record();
                        goal.update(|g| {
                            if let Some(g) = g {
                                g.add_pile(x, y, 4.0, volume.get_untracked());
                                g.clamp(wall());
                            }
                        });
                        check();
                    }
                    Tool::Text => place_text(x, y),
                    _ => {
                        record();
                        dab(x, y);
                        check();
                    }
                }
                return;
            }
            _ => return,
        };
        ev.prevent_default();
        cursor.set(next);
    };

    // The overlay: where the goal will be judged, its too-steep cells, the pile being dragged
    // (its 2σ circle) and the keyboard cursor.
    let overlay = NodeRef::<Canvas>::new();
    Effect::new(move |_| {
        let (from, to, (cx, cy)) = (drag.get(), drag_to.get(), cursor.get());
        let (Some(node), Some(info)) = (overlay.get(), tray.get()) else {
            return;
        };
        let Some(ctx) = crate::draw::clear_overlay(&node, info.width, info.height) else {
            return;
        };
        checked.with(|c| {
            if let Some(Ok(answer)) = c {
                let (w, h) = (answer.region.width, answer.region.height);
                draw_region(&ctx, &answer.region.cells(), w, h);
                draw_marked(&ctx, &answer.holdable.too_steep.cells(), w, h);
            }
        });
        let px = crate::draw::OVERLAY_PX / f64::from(info.cell_cm);
        let h = info.height as f64 * crate::draw::OVERLAY_PX;
        // The divider, and which half the media starts in (where the remainder goes).
        let divider = info.divider_x_cm * px;
        ctx.begin_path();
        ctx.move_to(divider, 0.0);
        ctx.line_to(divider, h);
        ctx.set_stroke_style_str("rgba(255,255,255,0.55)");
        ctx.set_line_width(2.0);
        ctx.stroke();
        ctx.set_font("13px sans-serif");
        ctx.set_fill_style_str("rgba(255,255,255,0.75)");
        let (left, right) = if info.source_is_left {
            ("source half", "empty half")
        } else {
            ("empty half", "source half")
        };
        let _ = ctx.fill_text(left, 8.0, 18.0);
        let _ = ctx.fill_text(right, divider + 8.0, 18.0);
        if let (Some((x0, y0)), Some((x1, y1)), Tool::Pile) = (from, to, tool.get()) {
            let sigma = ((x1 - x0).hypot(y1 - y0) / 2.0).max(4.0);
            ctx.begin_path();
            let _ = ctx.arc(
                x0 * px,
                h - y0 * px,
                2.0 * sigma * px,
                0.0,
                std::f64::consts::TAU,
            );
            ctx.set_stroke_style_str("#ffffff");
            ctx.set_line_width(2.0);
            ctx.stroke();
        }
        ctx.begin_path();
        ctx.move_to(cx * px - 8.0, h - cy * px);
        ctx.line_to(cx * px + 8.0, h - cy * px);
        ctx.move_to(cx * px, h - cy * px - 8.0);
        ctx.line_to(cx * px, h - cy * px + 8.0);
        ctx.set_stroke_style_str("rgba(255,255,255,0.8)");
        ctx.set_line_width(1.5);
        ctx.stroke();
    });

    let goal_volume =
        Signal::derive(move || goal.with(|g| g.as_ref().map_or(0.0, Grid::volume_cm3)));
    let media = Signal::derive(move || tray.get().map_or(0.0, |t| t.media_volume_cm3));
    let meter = move || {
        let (g, m) = (goal_volume.get(), media.get());
        if m <= 0.0 {
            0.0
        } else {
            (g / m * 100.0).min(200.0)
        }
    };
    let rest = move || (media.get() - goal_volume.get()).max(0.0);
    let save = move |_| {
        let (Some(grid), label) = (goal.get_untracked(), name.get_untracked().trim().to_owned())
        else {
            return;
        };
        if label.is_empty() {
            message.set(Some("Give the goal a name before saving it.".into()));
            return;
        }
        let exists = saved.with_untracked(|s| s.iter().any(|g| g.name == label));
        if exists && !confirm(&format!("Replace the saved goal \u{201c}{label}\u{201d}?")) {
            return;
        }
        leptos::task::spawn_local(async move {
            let path = format!("/api/goals/{}", path_segment(&label));
            match crate::api::call::<SavedGoal>("PUT", &path, &grid).await {
                Ok(s) => message.set(Some(format!("saved {} ({:.0} cm³)", s.name, s.volume_cm3))),
                Err(failure) => message.set(Some(failure.message())),
            }
            refresh_saved();
        });
    };
    let load = move |label: String| {
        leptos::task::spawn_local(async move {
            match crate::api::get::<Grid>(&format!("/api/goals/{}", path_segment(&label))).await {
                Ok(grid) => {
                    record();
                    goal.set(Some(grid));
                    message.set(None);
                    name.set(label);
                    check();
                }
                Err(failure) => message.set(Some(failure.message())),
            }
        });
    };
    let assign = move |_| {
        let Some(grid) = goal.get_untracked() else {
            return;
        };
        let cells = assign_to.get_untracked();
        if cells.is_empty() {
            message.set(Some("Tick the cells to assign the goal to first.".into()));
            return;
        }
        leptos::task::spawn_local(async move {
            let mut done = Vec::new();
            for cell in cells {
                let request = SetGoal {
                    goal: GoalRequest::Grid(grid.clone()),
                    remainder: remainder.get_untracked(),
                    region: region.get_untracked(),
                    target: target.get_untracked(),
                };
                match crate::api::call_unit("PUT", &format!("/api/cells/{cell}/goal"), &request)
                    .await
                {
                    Ok(()) => done.push(cell.to_string()),
                    Err(failure) => {
                        message.set(Some(format!("cell {cell}: {}", failure.message())));
                        return;
                    }
                }
            }
            message.set(Some(format!("assigned to cell {}", done.join(", "))));
        });
    };

    view! {
        <leptos_meta::Title text="Goals · scoopnet" />
        <section class="page goals" aria-labelledby="page-title">
            <h1 id="page-title">"Goals"</h1>
            <p class="lede">"Goal height-maps: piles, glyphs and free brush strokes."</p>
            <div class="designer">
                <div class="panel">
                    <div class="tools" role="radiogroup" aria-label="tool">
                        {Tool::ALL.into_iter().map(|t| view! {
                            <label class="tool">
                                <input type="radio" name="tool" id=format!("tool-{}", t.label()) title=format!("{} (key {})", t.label(), t.key())
                                    prop:checked=move || tool.get() == t on:change=move |_| tool.set(t) />
                                {t.label()}
                            </label>
                        }).collect_view()}
                        <button id="tool-clear" title="clear the canvas (undoable)" on:click=move |_| { record(); goal.update(|g| if let Some(g) = g { g.clear() }) }>"clear"</button>
                        <button id="undo" title="undo (Ctrl+Z)" disabled=move || !can_undo() on:click=move |_| undo()>"undo"</button>
                        <button id="redo" title="redo (Ctrl+Shift+Z)" disabled=move || !can_redo() on:click=move |_| redo()>"redo"</button>
                    </div>
                    <div class="map map-large">
                        <div class="map-stack">
                            <canvas
                                node_ref=canvas
                                id="designer-canvas"
                                class="map-grid designer-canvas"
                                tabindex="0"
                                aria-label="goal canvas: click or drag to draw; arrow keys move the cursor, Enter applies the tool"
                                on:pointerdown=on_down
                                on:pointermove=on_move
                                on:pointerup=on_up
                                on:keydown=on_key
                            ></canvas>
                            <canvas node_ref=overlay class="map-overlay" aria-hidden="true"></canvas>
                        </div>
                        <Legend max_mm />
                    </div>
                    <p class="muted num">{move || { let (x, y) = cursor.get(); format!("keyboard cursor at ({x:.0}, {y:.0}) cm") }}</p>
                </div>
                <div class="side">
                    <div class="panel settings">
                        <label>"Volume (pile, text), cm³" <input id="goal-volume" type="number" min="10" max="20000" step="10"
                            prop:value=move || volume.get().to_string() on:input=move |ev| volume.set(event_target_value(&ev).parse().unwrap_or(0.0)) /></label>
                        <label>"Text" <input id="goal-text" class="baskerville" maxlength="12"
                            prop:value=text on:input=move |ev| text.set(event_target_value(&ev)) /></label>
                        <label>"Text size, cm" <input id="goal-size" type="number" min="2" max="48"
                            prop:value=move || size.get().to_string() on:input=move |ev| size.set(event_target_value(&ev).parse().unwrap_or(0.0)) /></label>
                        <label>"Brush radius, cm" <input id="brush-radius" type="number" min="1" max="20"
                            prop:value=move || radius.get().to_string() on:input=move |ev| radius.set(event_target_value(&ev).parse().unwrap_or(0.0)) /></label>
                        <label>"Brush strength, mm" <input id="brush-strength" type="number" min="0.5" max="20" step="0.5"
                            prop:value=move || strength.get().to_string() on:input=move |ev| strength.set(event_target_value(&ev).parse().unwrap_or(0.0)) /></label>
                    </div>
                    <div class="panel volume">
                        <h2>"Volume"</h2>
                        <meter id="volume-meter" min="0" max="200" low="80" high="120" optimum="100" value=meter></meter>
                        <p class="num" id="goal-volume-text">
                            {move || format!("goal {:.0} cm³ of {:.0} cm³ in the tray ({:.0} %)", goal_volume.get(), media.get(), meter())}
                        </p>
                        <label>"The rest of the media, when assigned"
                            <select id="goal-remainder" on:change=move |ev| {
                                let key = event_target_value(&ev);
                                if let Some(r) = Remainder::ALL.into_iter().find(|r| r.key() == key) { remainder.set(r); check(); }
                            }>
                                {Remainder::ALL.into_iter().map(|r| view! {
                                    <option value=r.key() prop:selected=move || remainder.get() == r>{r.label()}</option>
                                }).collect_view()}
                            </select>
                        </label>
                        <p class="muted num" id="goal-remainder-text">
                            {move || match remainder.get() {
                                Remainder::None => format!("{:.0} cm³ of media are not in the goal", rest()),
                                r => format!("{:.0} cm³ {}", rest(), r.label()),
                            }}
                        </p>
                    </div>
                    <div class="panel holdable" id="goal-check">
                        <h2>"Where it is judged, and what the beans can hold"</h2>
                        <label>"Judged on"
                            <select id="goal-region" on:change=move |ev| {
                                let key = event_target_value(&ev);
                                if let Some(r) = RegionChoice::NAMED.into_iter().find(|r| r.key() == key) {
                                    region.set(r);
                                    check();
                                }
                            }>
                                {RegionChoice::NAMED.into_iter().map(|r| {
                                    let selected = r == RegionChoice::Auto;
                                    view! { <option value=r.key() selected=selected>{r.label()}</option> }
                                }).collect_view()}
                            </select>
                        </label>
                        {move || match checked.get() {
                            None => view! { <p class="muted" id="goal-check-text">"Draw a shape: it is checked against the beans' angle of repose as you go."</p> }.into_any(),
                            Some(Err((_, reason))) => view! { <p class="error" role="alert" id="goal-check-text">{format!("Not a goal yet: {reason}")}</p> }.into_any(),
                            Some(Ok(answer)) => {
                                let held = answer.holdable.clone();
                                let steep = held.too_steep.len();
                                let holdable_grid = held.holdable.clone();
                                view! {
                                    <p class="num" id="goal-check-text">
                                        {format!("judged on {} ({} cells, veiled outside on the canvas). ", answer.region_description, answer.region.len())}
                                        {if steep == 0 {
                                            format!("Its slopes stand within the beans' {:.0}° (steepest {:.0}°): they can hold it.", held.repose_deg, held.steepest_deg)
                                        } else {
                                            format!("{steep} cells (red) stand steeper than the beans' {:.0}° (steepest {:.0}°). The nearest shape they can hold at the same volume is {:.2} mm from this drawing on average: no robot gets closer to it.", held.repose_deg, held.steepest_deg, held.distance_mm)
                                        }}
                                    </p>
                                    {holdable_grid.map(|grid| view! {
                                        <button id="goal-use-holdable" title="replace the drawing by the nearest holdable shape (undoable)"
                                            on:click=move |_| { record(); goal.set(Some(grid.clone())); check(); }>
                                            "Use the holdable shape"
                                        </button>
                                    })}
                                }.into_any()
                            }
                        }}
                        <label class="check">
                            <input type="checkbox" id="goal-target-holdable"
                                prop:checked=move || target.get() == GoalTarget::Holdable
                                on:change=move |ev| target.set(if event_target_checked(&ev) { GoalTarget::Holdable } else { GoalTarget::Drawn }) />
                            "assign the nearest holdable shape instead of the drawing"
                        </label>
                    </div>
                    <div class="panel">
                        <h2>"Save and assign"</h2>
                        <Show when=move || link.is_operator() fallback=|| view! { <p class="muted">"Operators save goals and assign them to cells."</p> }>
                            <label>"Name" <input id="goal-name" prop:value=name on:input=move |ev| name.set(event_target_value(&ev)) /></label>
                            <button id="goal-save" on:click=save>"Save"</button>
                            <fieldset class="assign" aria-label="assign to cells">
                                {move || link.cells.get().into_iter().map(|n| view! {
                                    <label>
                                        <input type="checkbox" id=format!("assign-{n}")
                                            on:change=move |ev| {
                                                let on = event_target_checked(&ev);
                                                assign_to.update(|a| { a.retain(|c| *c != n); if on { a.push(n) } });
                                            } />
                                        {format!("cell {n}")}
                                    </label>
                                }).collect_view()}
                            </fieldset>
                            {move || match checked.get() {
                                None => view! { <p class="muted" id="goal-assignable" data-assignable="unknown">
                                    {if goal.get().is_some_and(|g| g.volume_cm3() > 0.0) { "Checking whether it can be assigned…" } else { "Draw a shape to assign it." }}
                                </p> }.into_any(),
                                Some(Ok(answer)) => view! { <p class="ok" id="goal-assignable" data-assignable="yes">
                                    {format!("It can be assigned: judged on {}, the rest of the media {}.", answer.region_description, remainder.get().label())}
                                </p> }.into_any(),
                                Some(Err((_, reason))) => {
                                    view! {
                                        <p class="error" role="alert" id="goal-assignable" data-assignable="no">
                                            {format!("It cannot be assigned yet: {reason}")}
                                        </p>
                                        {move || fixes.get().into_iter().map(|r| view! {
                                            <button class="fix" id=format!("goal-fix-{}", r.key())
                                                on:click=move |_| { remainder.set(r); check(); }>
                                                {format!("Fix: the rest of the media {}", r.label())}
                                            </button>
                                        }).collect_view()}
                                    }.into_any()
                                }
                            }}
                            <button id="goal-assign" class="primary" on:click=assign>"Assign"</button>
                        </Show>
                        <p class="status" role="status" id="goal-message">{move || message.get().unwrap_or_default()}</p>
                        <h3>"Saved goals"</h3>
                        <ul class="saved-goals">
                            <For each=move || saved.get() key=|g| (g.name.clone(), g.modified_unix_ms) let:g>
                                {
                                    let label = g.name.clone();
                                    view! {
                                        <li>
                                            <button class="link" on:click=move |_| load(label.clone())>{g.name.clone()}</button>
                                            <span class="muted num">{format!(" {:.0} cm³", g.volume_cm3)}</span>
                                        </li>
                                    }
                                }
                            </For>
                        </ul>
                    </div>
                </div>
            </div>
        </section>
    }
}

/// Asks the operator (the browser's confirm dialog); `true` when there is no window.
fn confirm(question: &str) -> bool {
    web_sys::window().is_none_or(|w| w.confirm_with_message(question).unwrap_or(false))
}
