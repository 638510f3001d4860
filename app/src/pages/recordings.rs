//! Recordings: the list, downloads, and a replay of a recording's state estimates with a
//! timeline scrubber.

use leptos::html::Canvas;
use leptos::prelude::*;
use leptos_router::hooks::use_params_map;

use crate::colormap::{HEIGHT_SCALE_MM, Scale};
use crate::draw::{Legend, clear_overlay, draw_contours, draw_grid, draw_region};
use crate::pages::widgets::{count, span, utc_minute};
use crate::wire::{
    GridFrame, GridKind, GridValues, RecordingInfo, RecordingsInfo, RecordingsUsage,
};

fn megabytes(bytes: u64) -> String {
    format!("{:.1} MB", bytes as f64 / 1e6)
}

fn gigabytes(bytes: u64) -> String {
    format!("{:.2} GB", bytes as f64 / 1e9)
}

/// The recordings' budget: a bar of what is used, what retention deleted, and the full state.
#[component]
fn DiskBudget(usage: RecordingsUsage) -> impl IntoView {
    let share = if usage.budget_bytes == 0 {
        0.0
    } else {
        usage.used_bytes as f64 / usage.budget_bytes as f64
    };
    let percent = (share * 100.0).min(100.0);
    let class = if usage.full {
        "budget full"
    } else if share > 0.8 {
        "budget high"
    } else {
        "budget"
    };
    view! {
        <div class=class id="recordings-budget" role="group" aria-label="disk budget">
            <p>
                <strong>{format!("{} of {} used", gigabytes(usage.used_bytes), gigabytes(usage.budget_bytes))}</strong>
                {format!(
                    " · {} with actions or events are kept; idle recordings go after {} h, oldest first when over budget · {} deleted so far ({})",
                    count(usage.work_files as u64, "file"),
                    usage.idle_keep_hours,
                    usage.deleted_files,
                    megabytes(usage.deleted_bytes),
                )}
            </p>
            <progress max="100" value=format!("{percent:.1}") aria-label="share of the budget used"></progress>
            {usage.full.then(|| view! {
                <p class="error" role="alert">
                    "The budget is full of recordings that hold work: the cells neither record nor act until space is freed (delete recordings, or raise recordings.budget_gb)."
                </p>
            })}
            {usage.error.map(|e| view! { <p class="error" role="alert">{format!("Sweeping the recordings failed: {e}")}</p> })}
        </div>
    }
}

#[component]
pub fn RecordingsPage() -> impl IntoView {
    let files = RwSignal::new(Vec::<RecordingInfo>::new());
    let usage = RwSignal::new(None::<RecordingsUsage>);
    Effect::new(move |_| {
        leptos::task::spawn_local(async move {
            if let Ok(list) = crate::api::get::<RecordingsInfo>("/api/recordings").await {
                usage.set(Some(list.usage));
                files.set(list.files);
            }
        });
    });
    view! {
        <leptos_meta::Title text="Recordings · scoopnet" />
        <section class="page" aria-labelledby="page-title">
            <h1 id="page-title">"Recordings"</h1>
            <p class="lede">"Every cell's sensor stream, recorded to MCAP (opens in Foxglove)."</p>
            {move || usage.get().map(|usage| view! { <DiskBudget usage=usage /> })}
            <div class="table-scroll">
            <table class="recordings">
                <thead><tr><th>"file"</th><th>"cell"</th><th>"started"</th><th>"duration"</th><th>"size"</th><th>"actions"</th><th>"state"</th><th></th><th></th></tr></thead>
                <tbody>
                    <For each=move || files.get() key=|f| (f.name.clone(), f.bytes) let:file>
                        <tr data-name=file.name.clone()>
                            <td class="num">{file.name.clone()}</td>
                            <td>{file.cell.map(|c| c.to_string()).unwrap_or_default()}</td>
                            <td class="num">{file.start_unix_ms.map(utc_minute).unwrap_or_else(|| "–".into())}</td>
                            <td class="num">{file.duration_s.map(span).unwrap_or_else(|| "–".into())}</td>
                            <td class="num">{megabytes(file.bytes)}</td>
                            <td class="num">{match file.actions { Some(0) => "none (idle)".to_owned(), Some(n) => n.to_string(), None => "–".to_owned() }}</td>
                            <td>{if file.active { "recording" } else { "finished" }}</td>
                            <td><a href=format!("/api/recordings/{}", file.name) download=file.name.clone()>"download"</a></td>
                            <td>
                                <a href=match file.cell {
                                    Some(cell) => format!("/cells/{cell}?replay={}", file.name),
                                    None => format!("/recordings/{}", file.name),
                                }>"replay"</a>
                            </td>
                        </tr>
                    </For>
                </tbody>
            </table>
            </div>
        </section>
    }
}

/// A recording on its own page (`/recordings/NAME`).
#[component]
pub fn ReplayPage() -> impl IntoView {
    let params = use_params_map();
    let name = Signal::derive(move || params.with(|p| p.get("name").unwrap_or_default()));
    view! {
        <leptos_meta::Title text="Replay · scoopnet" />
        <section class="page" aria-labelledby="page-title">
            <h1 id="page-title">{move || format!("Replay of {}", name.get())}</h1>
            <ReplayViewer name />
        </section>
    }
}

/// One recording's state estimates, scrubbed with a slider (or the arrow keys on it).
#[component]
pub fn ReplayViewer(#[prop(into)] name: Signal<String>) -> impl IntoView {
    let name = move || name.get();
    let frames = RwSignal::new(Vec::<GridFrame>::new());
    let error = RwSignal::new(None::<String>);
    let at = RwSignal::new(0usize);
    // Whether the frames are perceived depth frames rather than recorded state estimates.
    let perceived = RwSignal::new(false);
    let done = RwSignal::new(false);
    // The goals set during the recording, in order (each frame shows the one in force).
    let goals = RwSignal::new(Vec::<GridFrame>::new());
    // The regions those goals were judged on (recordings made before regions have none).
    let regions = RwSignal::new(Vec::<GridFrame>::new());
    Effect::new(move |_| {
        let name = name();
        frames.set(Vec::new());
        goals.set(Vec::new());
        regions.set(Vec::new());
        at.set(0);
        perceived.set(false);
        done.set(false);
        error.set(None);
        if name.is_empty() {
            return;
        }
        leptos::task::spawn_local(async move {
            let fetch = |what: &'static str| {
                let path = format!("/api/recordings/{name}/{what}");
                async move {
                    let bytes = crate::api::get_bytes(&path)
                        .await
                        .map_err(|f| f.message())?;
                    decode_frames(&bytes)
                }
            };
            // A recording without state estimates (its cell never acted or previewed)
            // replays its depth frames, perceived as a live tile perceives them.
            let mut loaded = fetch("heightmaps").await;
            if matches!(&loaded, Ok(f) if f.is_empty()) {
                loaded = fetch("perceived").await;
                perceived.set(true);
            }
            match loaded {
                Ok(out) if out.is_empty() => error.set(Some(
                    "This recording holds no height-maps and no depth frames.".to_owned(),
                )),
                Ok(out) => {
                    let (maps, set): (Vec<GridFrame>, Vec<GridFrame>) =
                        out.into_iter().partition(|f| f.kind == GridKind::HeightMap);
                    let (set, judged): (Vec<GridFrame>, Vec<GridFrame>) =
                        set.into_iter().partition(|f| f.kind == GridKind::Goal);
                    goals.set(set);
                    regions.set(judged);
                    frames.set(maps);
                }
                Err(message) => error.set(Some(message)),
            }
            done.set(true);
        });
    });
    let canvas = NodeRef::<Canvas>::new();
    let max_mm = Signal::derive(|| HEIGHT_SCALE_MM);
    Effect::new(move |_| {
        let k = at.get();
        let Some(node) = canvas.get() else { return };
        frames.with(|f| {
            if let Some(frame) = f.get(k)
                && let GridValues::F32(v) = &frame.values
            {
                draw_grid(
                    &node,
                    v,
                    usize::from(frame.width),
                    usize::from(frame.height),
                    Scale::Sequential {
                        max: max_mm.get_untracked(),
                    },
                    true,
                );
            }
        });
    });
    // The goal in force at the frame shown, as contours (the live views draw the same).
    let overlay = NodeRef::<Canvas>::new();
    Effect::new(move |_| {
        let k = at.get();
        let Some(node) = overlay.get() else { return };
        frames.with(|f| {
            let Some(frame) = f.get(k) else { return };
            let Some(ctx) =
                clear_overlay(&node, usize::from(frame.width), usize::from(frame.height))
            else {
                return;
            };
            regions.with(|r| {
                let region = r.iter().rev().find(|r| r.captured_us <= frame.captured_us);
                if let Some(region) = region
                    && let GridValues::F32(v) = &region.values
                {
                    let inside: Vec<bool> = v.iter().map(|&c| c > 0.5).collect();
                    let (w, h) = (usize::from(region.width), usize::from(region.height));
                    draw_region(&ctx, &inside, w, h);
                }
            });
            goals.with(|g| {
                let goal = g.iter().rev().find(|g| g.captured_us <= frame.captured_us);
                if let Some(goal) = goal
                    && let GridValues::F32(v) = &goal.values
                {
                    draw_contours(&ctx, v, usize::from(goal.width), usize::from(goal.height));
                }
            });
        });
    });
    let time = move || {
        frames.with(|f| {
            let (first, current) = (f.first()?.captured_us, f.get(at.get())?.captured_us);
            Some(format!(
                "state {} of {} · t = {:.1} s",
                at.get() + 1,
                f.len(),
                (current - first) as f64 / 1e6
            ))
        })
    };
    view! {
        <div class="replay">
            <p class="error" role="alert">{move || error.get().unwrap_or_default()}</p>
            <div class="panel">
                <div class="map map-large">
                    <div class="map-stack">
                        <canvas node_ref=canvas class="map-grid" aria-label="recorded height-map"></canvas>
                        <canvas node_ref=overlay class="map-overlay" aria-hidden="true"></canvas>
                    </div>
                    <Legend max_mm />
                </div>
                <label class="scrubber">
                    "Timeline"
                    <input id="scrubber" type="range" min="0"
                        max=move || frames.with(|f| f.len().saturating_sub(1)).to_string()
                        prop:value=move || at.get().to_string()
                        on:input=move |ev| at.set(event_target_value(&ev).parse().unwrap_or(0)) />
                </label>
                <p class="num" id="replay-position">{move || time().unwrap_or_else(|| if done.get() { "no frames".to_owned() } else { "loading".to_owned() })}</p>
                <Show when=move || perceived.get()>
                    <p class="muted" id="replay-perceived">"No state estimates in this recording (its cell never acted or previewed): these are its depth frames, perceived into height-maps."</p>
                </Show>
            </div>
        </div>
    }
}

/// The replay stream's grid frames, one after another.
fn decode_frames(bytes: &[u8]) -> Result<Vec<GridFrame>, String> {
    let mut out = Vec::new();
    let mut rest = bytes;
    while rest.len() >= crate::wire::GRID_HEADER_BYTES {
        let w = usize::from(u16::from_le_bytes([rest[12], rest[13]]));
        let h = usize::from(u16::from_le_bytes([rest[14], rest[15]]));
        let len = (crate::wire::GRID_HEADER_BYTES + w * h * 4).min(rest.len());
        out.push(GridFrame::decode(&rest[..len]).map_err(|e| e.to_string())?);
        rest = &rest[len..];
    }
    Ok(out)
}
