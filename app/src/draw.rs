//! Drawing grids, contours and actions on canvases, and the small SVG charts.
//!
//! A grid canvas has one pixel per cell (CSS scales it up, `image-rendering: pixelated`); an
//! overlay canvas of [`OVERLAY_PX`] pixels per cell on top of it carries goal contours and
//! actions. Both keep a fixed CSS size, so redrawing never moves the layout.

use leptos::prelude::*;
use wasm_bindgen::{Clamped, JsCast};
use web_sys::{CanvasRenderingContext2d, HtmlCanvasElement, ImageData};

use crate::colormap::{Scale, grid_rgba, hex, legend_ticks, viridis};
use crate::contour::contour;
use crate::wire::Action;

/// Overlay resolution, pixels per grid cell.
pub const OVERLAY_PX: f64 = 8.0;

fn context(canvas: &HtmlCanvasElement) -> Option<CanvasRenderingContext2d> {
    canvas.get_context("2d").ok()??.dyn_into().ok()
}

/// Draws a grid of values, one pixel per cell (y up for maps, y down for depth images).
pub fn draw_grid(
    canvas: &HtmlCanvasElement,
    values: &[f32],
    width: usize,
    height: usize,
    scale: Scale,
    y_up: bool,
) {
    if values.len() != width * height || width == 0 {
        return;
    }
    if canvas.width() != width as u32 || canvas.height() != height as u32 {
        canvas.set_width(width as u32);
        canvas.set_height(height as u32);
    }
    let Some(ctx) = context(canvas) else { return };
    let rgba = grid_rgba(values, width, height, scale, y_up);
    if let Ok(image) =
        ImageData::new_with_u8_clamped_array_and_sh(Clamped(&rgba), width as u32, height as u32)
    {
        let _ = ctx.put_image_data(&image, 0.0, 0.0);
    }
}

/// Clears an overlay canvas and sizes it for a `width` × `height` grid.
pub fn clear_overlay(
    canvas: &HtmlCanvasElement,
    width: usize,
    height: usize,
) -> Option<CanvasRenderingContext2d> {
    let (w, h) = (
        (width as f64 * OVERLAY_PX) as u32,
        (height as f64 * OVERLAY_PX) as u32,
    );
    if canvas.width() != w || canvas.height() != h {
        canvas.set_width(w);
        canvas.set_height(h);
    }
    let ctx = context(canvas)?;
    ctx.clear_rect(0.0, 0.0, f64::from(w), f64::from(h));
    Some(ctx)
}

/// Goal contours at a few levels (white lines with a dark edge, readable on viridis).
pub fn draw_contours(ctx: &CanvasRenderingContext2d, goal: &[f32], width: usize, height: usize) {
    let max = goal.iter().copied().fold(0.0f32, f32::max);
    if max <= 0.5 {
        return;
    }
    let h = height as f64 * OVERLAY_PX;
    for (k, fraction) in [0.1f32, 0.4, 0.7].into_iter().enumerate() {
        let segments = contour(goal, width, height, max * fraction);
        for (colour, line_width) in [("rgba(0,0,0,0.6)", 3.0), ("#ffffff", 1.5)] {
            ctx.begin_path();
            for ((x0, y0), (x1, y1)) in &segments {
                ctx.move_to(f64::from(*x0) * OVERLAY_PX, h - f64::from(*y0) * OVERLAY_PX);
                ctx.line_to(f64::from(*x1) * OVERLAY_PX, h - f64::from(*y1) * OVERLAY_PX);
            }
            ctx.set_stroke_style_str(colour);
            ctx.set_line_width(line_width + k as f64 * 0.25);
            ctx.stroke();
        }
    }
}

/// Where a goal is judged: the cells outside the region veiled, and its edge as a dashed
/// amber line. `inside` is row-major, y up like the maps.
pub fn draw_region(ctx: &CanvasRenderingContext2d, inside: &[bool], width: usize, height: usize) {
    if inside.len() != width * height || inside.iter().all(|&c| c) {
        return;
    }
    let h = height as f64 * OVERLAY_PX;
    let at = |i: usize, j: usize| inside[j * width + i];
    ctx.set_fill_style_str("rgba(20,20,30,0.38)");
    for j in 0..height {
        for i in 0..width {
            if !at(i, j) {
                let y = h - (j + 1) as f64 * OVERLAY_PX;
                ctx.fill_rect(i as f64 * OVERLAY_PX, y, OVERLAY_PX, OVERLAY_PX);
            }
        }
    }
    // Edges between a cell inside and one outside (or the grid's border).
    ctx.begin_path();
    for j in 0..height {
        for i in 0..width {
            if !at(i, j) {
                continue;
            }
            let (x0, x1) = (i as f64 * OVERLAY_PX, (i + 1) as f64 * OVERLAY_PX);
            let (y0, y1) = (h - j as f64 * OVERLAY_PX, h - (j + 1) as f64 * OVERLAY_PX);
            if i == 0 || !at(i - 1, j) {
                ctx.move_to(x0, y0);
                ctx.line_to(x0, y1);
            }
            if i + 1 == width || !at(i + 1, j) {
                ctx.move_to(x1, y0);
                ctx.line_to(x1, y1);
            }
            if j == 0 || !at(i, j - 1) {
                ctx.move_to(x0, y0);
                ctx.line_to(x1, y0);
            }
            if j + 1 == height || !at(i, j + 1) {
                ctx.move_to(x0, y1);
                ctx.line_to(x1, y1);
            }
        }
    }
    let _ = ctx.set_line_dash(&js_sys::Array::of2(&6.0.into(), &4.0.into()));
    ctx.set_stroke_style_str("#ffbf47");
    ctx.set_line_width(2.0);
    ctx.stroke();
    let _ = ctx.set_line_dash(&js_sys::Array::new());
}

/// Marks cells (a goal's too-steep ones) with a translucent red square each.
pub fn draw_marked(ctx: &CanvasRenderingContext2d, marked: &[bool], width: usize, height: usize) {
    if marked.len() != width * height {
        return;
    }
    let h = height as f64 * OVERLAY_PX;
    ctx.set_fill_style_str("rgba(230,40,40,0.45)");
    for j in 0..height {
        for i in 0..width {
            if marked[j * width + i] {
                let y = h - (j + 1) as f64 * OVERLAY_PX;
                ctx.fill_rect(i as f64 * OVERLAY_PX, y, OVERLAY_PX, OVERLAY_PX);
            }
        }
    }
}

/// An action as the paper's action map draws it: the scoop as a line from red (start) to
/// green (end), and a dot where it dumps. Coordinates in cm, the grid's cell size `cell_cm`.
pub fn draw_action(
    ctx: &CanvasRenderingContext2d,
    action: &Action,
    height: usize,
    cell_cm: f64,
    alpha: f64,
) {
    let h = height as f64 * OVERLAY_PX;
    let px = |x_cm: f64, y_cm: f64| (x_cm / cell_cm * OVERLAY_PX, h - y_cm / cell_cm * OVERLAY_PX);
    let (x0, y0) = px(action.start_x_cm, action.start_y_cm);
    let (x1, y1) = px(action.end_x_cm, action.end_y_cm);
    let steps = 12;
    ctx.set_line_width(4.0);
    ctx.set_line_cap("round");
    for k in 0..steps {
        let (a, b) = (k as f64 / steps as f64, (k + 1) as f64 / steps as f64);
        let red = (255.0 * (1.0 - a)).round();
        let green = (200.0 * a + 55.0).round();
        ctx.set_stroke_style_str(&format!("rgba({red},{green},40,{alpha})"));
        ctx.begin_path();
        ctx.move_to(x0 + (x1 - x0) * a, y0 + (y1 - y0) * a);
        ctx.line_to(x0 + (x1 - x0) * b, y0 + (y1 - y0) * b);
        ctx.stroke();
    }
    let (dx, dy) = px(action.dump_x_cm, action.dump_y_cm);
    ctx.begin_path();
    let _ = ctx.arc(dx, dy, 6.0, 0.0, std::f64::consts::TAU);
    ctx.set_fill_style_str(&format!("rgba(30,120,255,{alpha})"));
    ctx.fill();
    ctx.set_stroke_style_str(&format!("rgba(255,255,255,{alpha})"));
    ctx.set_line_width(2.0);
    ctx.stroke();
}

/// The legend under a height-map: a viridis bar from 0 to `max` mm with five ticks.
#[component]
pub fn Legend(#[prop(into)] max_mm: Signal<f32>) -> impl IntoView {
    let gradient = (0..=8)
        .map(|k| hex(viridis(k as f32 / 8.0)))
        .collect::<Vec<_>>()
        .join(", ");
    let style = format!("background: linear-gradient(to right, {gradient})");
    view! {
        <div class="legend" aria-label="colour scale in millimetres">
            <div class="legend-bar" style=style></div>
            // The ticks sit under their colours: the first at the bar's left end, the last
            // (with the unit) at its right end.
            <div class="legend-ticks">
                {move || {
                    let ticks = legend_ticks(max_mm.get());
                    let last = ticks.len().saturating_sub(1);
                    ticks
                        .into_iter()
                        .enumerate()
                        .map(|(k, t)| {
                            let text = if k == last { format!("{t:.0} mm") } else { format!("{t:.0}") };
                            let at = if last == 0 { 0.0 } else { 100.0 * k as f64 / last as f64 };
                            let shift = match k { 0 => 0, k if k == last => -100, _ => -50 };
                            let style = format!("left: {at:.1}%; transform: translateX({shift}%)");
                            view! { <span style=style>{text}</span> }
                        })
                        .collect_view()
                }}
            </div>
        </div>
    }
}

/// Points of a polyline through `values` in a `w` × `h` box (lowest value at the bottom).
pub fn polyline(values: &[f64], w: f64, h: f64, lo: f64, hi: f64) -> String {
    chart_points(values, w, h, lo, hi)
        .iter()
        .map(|(x, y)| format!("{x:.1},{y:.1}"))
        .collect::<Vec<_>>()
        .join(" ")
}

/// Where each finite value of `values` falls in a `w` × `h` box spanning `lo`..`hi` (a
/// single value sits at the left edge).
pub fn chart_points(values: &[f64], w: f64, h: f64, lo: f64, hi: f64) -> Vec<(f64, f64)> {
    let span = (hi - lo).max(1e-9);
    let n = values.len().max(2) - 1;
    values
        .iter()
        .enumerate()
        .filter(|(_, v)| v.is_finite())
        .map(|(k, v)| {
            let x = w * k as f64 / n as f64;
            let y = h - h * ((v - lo) / span).clamp(0.0, 1.0);
            (x, y)
        })
        .collect()
}

/// Series this short get a dot on every value (a one-action run is one dot, not nothing).
const DOTS_UP_TO: usize = 40;

/// A sparkline of errors (mm), fixed size.
#[component]
pub fn Sparkline(#[prop(into)] values: Signal<Vec<f64>>) -> impl IntoView {
    let points = move || {
        let values = values.get();
        let (lo, hi) = values
            .iter()
            .filter(|v| v.is_finite())
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| {
                (a.min(v), b.max(v))
            });
        if !lo.is_finite() {
            return String::new();
        }
        polyline(&values, 120.0, 28.0, lo, hi)
    };
    view! {
        <svg class="sparkline" viewBox="0 0 120 28" width="120" height="28" role="img" aria-label="error over the run">
            <polyline points=points fill="none" stroke="currentColor" stroke-width="1.5" />
        </svg>
    }
}

/// Error over actions: a labelled line chart. Each series starts with the error before the
/// first action, then one value after each action (so a one-action run is a line from its
/// start, and every value also gets a dot while a series is short).
#[component]
pub fn ErrorChart(
    #[prop(into)] series: Signal<Vec<(String, Vec<f64>)>>,
    /// Said instead of an empty pair of axes when no series has a value.
    empty: &'static str,
) -> impl IntoView {
    let (w, h) = (480.0, 160.0);
    let has_values =
        move || series.with(|s| s.iter().any(|(_, v)| v.iter().any(|x| x.is_finite())));
    let bounds = move || {
        let series = series.get();
        let all = series
            .iter()
            .flat_map(|(_, v)| v.iter().copied())
            .filter(|v| v.is_finite());
        let (lo, hi) = all.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
            (a.min(v), b.max(v))
        });
        if lo.is_finite() {
            (lo.min(0.0_f64.max(lo - 1.0)), hi)
        } else {
            (0.0, 1.0)
        }
    };
    let colours = SERIES_COLOURS;
    view! {
        <Show when=has_values fallback=move || view! { <p class="muted chart-empty">{empty}</p> }>
        <figure class="chart">
            <svg viewBox=format!("0 0 {w} {}", h + 20.0) role="img" aria-label="L1 error to the goal over actions, mm">
                <line x1="0" y1=h x2=w y2=h class="axis" />
                {move || {
                    let (lo, hi) = bounds();
                    series
                        .get()
                        .into_iter()
                        .enumerate()
                        .map(|(k, (_, values))| {
                            let colour = colours[k % colours.len()];
                            let dots = (values.len() <= DOTS_UP_TO).then(|| {
                                chart_points(&values, w, h, lo, hi)
                                    .into_iter()
                                    .map(|(x, y)| view! { <circle cx=format!("{x:.1}") cy=format!("{y:.1}") r="3" fill=colour class="dot" /> })
                                    .collect_view()
                            });
                            view! {
                                <polyline
                                    points=polyline(&values, w, h, lo, hi)
                                    fill="none"
                                    stroke=colour
                                    stroke-width="2"
                                />
                                {dots}
                            }
                        })
                        .collect_view()
                }}
                <text x="0" y=h + 16.0 class="tick">{move || format!("{:.1} mm", bounds().0)}</text>
                <text x=w y="12" text-anchor="end" class="tick">{move || format!("{:.1} mm", bounds().1)}</text>
                <text x=w y=h + 16.0 text-anchor="end" class="tick">{move || {
                    let n = series.with(|s| s.iter().map(|(_, v)| v.len()).max().unwrap_or(0));
                    match n.saturating_sub(1) {
                        0 => "before the first action".to_owned(),
                        actions => format!("start … after action {actions}"),
                    }
                }}</text>
            </svg>
            <figcaption>
                {move || {
                    series
                        .get()
                        .into_iter()
                        .enumerate()
                        .map(|(k, (name, values))| {
                            let last = values.last().copied().unwrap_or(f64::NAN);
                            view! {
                                <span class="series" style=format!("color: {}", colours[k % colours.len()])>
                                    {format!("{name}: {}, last {last:.2} mm", crate::pages::widgets::count(values.len().saturating_sub(1) as u64, "action"))}
                                </span>
                            }
                        })
                        .collect_view()
                }}
            </figcaption>
        </figure>
        </Show>
    }
}

/// The error charts' series colours, in order (the first is the theme's accent).
pub const SERIES_COLOURS: [&str; 8] = [
    "var(--accent)",
    "#c2410c",
    "#15803d",
    "#7e22ce",
    "#0e7490",
    "#be123c",
    "#4d7c0f",
    "#a16207",
];

/// A series colour a canvas can use (the light theme's accent for the first).
fn canvas_colour(k: usize) -> &'static str {
    match SERIES_COLOURS[k % SERIES_COLOURS.len()] {
        "var(--accent)" => "#2357c6",
        colour => colour,
    }
}

/// The comparison view as one PNG, downloaded as `comparison-{id}.png`: each tray as its
/// page draws it (height-map and overlay, in `.compare-tray[data-run=ID]`) under its label,
/// then the error chart of `series` with its legend.
pub fn export_comparison_png(
    title: &str,
    trays: &[(u64, String)],
    series: &[(String, Vec<f64>)],
    id: u64,
) -> Result<(), String> {
    let js = |e: wasm_bindgen::JsValue| format!("{e:?}");
    let document = web_sys::window()
        .and_then(|w| w.document())
        .ok_or("no document")?;
    let (tile_w, tile_h, gap, label_h) = (384.0, 288.0, 16.0, 28.0);
    let columns = trays.len().clamp(1, 4);
    let rows = trays.len().div_ceil(columns).max(1);
    let (chart_top_gap, chart_h, legend_h) = (40.0, 240.0, 22.0 * series.len() as f64 + 16.0);
    let width = gap + columns as f64 * (tile_w + gap);
    let trays_top = 56.0;
    let chart_top = trays_top + rows as f64 * (label_h + tile_h + gap) + chart_top_gap;
    let height = chart_top + chart_h + 40.0 + legend_h;
    let canvas: HtmlCanvasElement = document
        .create_element("canvas")
        .map_err(js)?
        .dyn_into()
        .map_err(|_| "not a canvas")?;
    canvas.set_width(width as u32);
    canvas.set_height(height as u32);
    let ctx = context(&canvas).ok_or("no 2-D context")?;
    ctx.set_fill_style_str("#ffffff");
    ctx.fill_rect(0.0, 0.0, width, height);
    ctx.set_fill_style_str("#111111");
    ctx.set_font("bold 20px sans-serif");
    ctx.fill_text(title, gap, 34.0).map_err(js)?;
    for (k, (run, label)) in trays.iter().enumerate() {
        let x = gap + (k % columns) as f64 * (tile_w + gap);
        let y = trays_top + (k / columns) as f64 * (label_h + tile_h + gap);
        ctx.set_fill_style_str(canvas_colour(k));
        ctx.set_font("bold 15px sans-serif");
        ctx.fill_text(label, x, y + 18.0).map_err(js)?;
        let tray = document
            .query_selector(&format!(".compare-tray[data-run=\"{run}\"]"))
            .map_err(js)?
            .ok_or_else(|| format!("run {run}'s tray is not on the page"))?;
        for (class, smooth) in [(".map-grid", false), (".map-overlay", true)] {
            let layer: HtmlCanvasElement = tray
                .query_selector(class)
                .map_err(js)?
                .ok_or_else(|| format!("run {run}'s tray has no {class}"))?
                .dyn_into()
                .map_err(|_| "not a canvas")?;
            if layer.width() == 0 || layer.height() == 0 {
                continue;
            }
            ctx.set_image_smoothing_enabled(smooth);
            ctx.draw_image_with_html_canvas_element_and_dw_and_dh(
                &layer,
                x,
                y + label_h,
                tile_w,
                tile_h,
            )
            .map_err(js)?;
        }
    }
    // The chart: error over actions, one line per run, on one axis.
    let (left, right) = (gap + 56.0, width - gap);
    let (top, bottom) = (chart_top, chart_top + chart_h);
    let finite = series
        .iter()
        .flat_map(|(_, v)| v.iter().copied())
        .filter(|v| v.is_finite());
    let (lo, hi) = finite.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
        (a.min(v), b.max(v))
    });
    let (lo, hi) = if lo.is_finite() {
        (lo.min(0.0_f64.max(lo - 1.0)), hi.max(lo + 0.1))
    } else {
        (0.0, 1.0)
    };
    let steps = series
        .iter()
        .map(|(_, v)| v.len())
        .max()
        .unwrap_or(1)
        .saturating_sub(1)
        .max(1);
    ctx.set_stroke_style_str("#555555");
    ctx.set_line_width(1.0);
    ctx.stroke_rect(left, top, right - left, bottom - top);
    ctx.set_fill_style_str("#333333");
    ctx.set_font("13px sans-serif");
    ctx.fill_text(&format!("{hi:.1} mm"), gap, top + 10.0)
        .map_err(js)?;
    ctx.fill_text(&format!("{lo:.1} mm"), gap, bottom)
        .map_err(js)?;
    ctx.fill_text("start", left, bottom + 18.0).map_err(js)?;
    ctx.set_text_align("right");
    ctx.fill_text(&format!("after action {steps}"), right, bottom + 18.0)
        .map_err(js)?;
    ctx.set_text_align("start");
    ctx.fill_text("region error with spill, mm", left, top - 8.0)
        .map_err(js)?;
    ctx.set_line_width(2.0);
    for (k, (_, values)) in series.iter().enumerate() {
        ctx.set_stroke_style_str(canvas_colour(k));
        ctx.begin_path();
        let mut pen_down = false;
        for (step, v) in values.iter().enumerate() {
            if !v.is_finite() {
                pen_down = false;
                continue;
            }
            let px = left + (right - left) * step as f64 / steps as f64;
            let py = bottom - (bottom - top) * (v - lo) / (hi - lo);
            if pen_down {
                ctx.line_to(px, py);
            } else {
                ctx.move_to(px, py);
                pen_down = true;
            }
        }
        ctx.stroke();
    }
    ctx.set_font("14px sans-serif");
    for (k, (name, values)) in series.iter().enumerate() {
        let last = values
            .iter()
            .rev()
            .find(|v| v.is_finite())
            .copied()
            .unwrap_or(f64::NAN);
        ctx.set_fill_style_str(canvas_colour(k));
        let text = format!(
            "{name}: last {last:.2} mm after {} actions",
            values.len().saturating_sub(1)
        );
        ctx.fill_text(&text, left, bottom + 44.0 + 22.0 * k as f64)
            .map_err(js)?;
    }
    let url = canvas.to_data_url_with_type("image/png").map_err(js)?;
    let link = document.create_element("a").map_err(js)?;
    link.set_attribute("href", &url).map_err(js)?;
    link.set_attribute("download", &format!("comparison-{id}.png"))
        .map_err(js)?;
    let body = document.body().ok_or("no body")?;
    body.append_child(&link).map_err(js)?;
    if let Some(link) = link.dyn_ref::<web_sys::HtmlElement>() {
        link.click();
    }
    let _ = body.remove_child(&link);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn polylines_span_the_box_lowest_at_the_bottom() {
        assert_eq!(
            polyline(&[10.0, 5.0], 100.0, 20.0, 5.0, 10.0),
            "0.0,0.0 100.0,20.0"
        );
        assert_eq!(
            polyline(&[1.0, f64::NAN, 1.0], 10.0, 10.0, 0.0, 2.0),
            "0.0,5.0 10.0,5.0"
        );
        // One value is one point (drawn as a dot), at the left edge.
        assert_eq!(chart_points(&[3.0], 10.0, 10.0, 0.0, 6.0), [(0.0, 5.0)]);
    }
}
