//! One cell: the large live map (goal contours, or the difference to the goal), the depth
//! image, the last action, the error over the run, the preview and the run controls.

use leptos::html::Canvas;
use leptos::prelude::*;
use leptos_router::hooks::{use_params_map, use_query_map};

use crate::colormap::{HEIGHT_SCALE_MM, Scale};
use crate::draw::{ErrorChart, clear_overlay, draw_action, draw_grid, draw_region};
use crate::live::LiveLink;
use crate::pages::ReplayViewer;
use crate::pages::runs::{RunsPanel, models_resource};
use crate::pages::widgets::{
    ERROR_WITH_SPILL, GridView, LiveMap, MapMode, NumberField, ProposalsSelect, StateBadge, mm,
};
use crate::wire::{
    Action, ActionInfo, CellState, CemSettings, ExecuteRequest, Grid, GridKind, GridValues,
    PreviewRequest, PreviewResponse, RecordingInfo, RecordingsInfo, RegionMask,
};

#[component]
pub fn CellPage() -> impl IntoView {
    let params = use_params_map();
    let link = expect_context::<LiveLink>();
    let raw = move || params.with(|p| p.get("cell").unwrap_or_default());
    view! {
        {move || {
            let raw = raw();
            match raw.parse::<u8>() {
                // Until the socket's greeting lists the cells, any number may be one.
                Ok(n) if link.cells.with(|c| c.is_empty() || c.contains(&n)) => {
                    view! { <CellView cell=n /> }.into_any()
                }
                _ => {
                    let cells = link.cells.get();
                    let list = match (cells.first(), cells.last()) {
                        (Some(a), Some(b)) => format!("cells {a} to {b}"),
                        _ => "no cells".to_owned(),
                    };
                    view! {
                        <leptos_meta::Title text="No such cell · scoopnet" />
                        <section class="page" aria-labelledby="page-title">
                            <h1 id="page-title">"No such cell"</h1>
                            <p id="no-such-cell">{format!("There is no cell {raw:?}: this server has {list}.")}</p>
                            <p><a href="/cells">"All cells"</a></p>
                        </section>
                    }
                    .into_any()
                }
            }
        }}
    }
}

#[component]
fn CellView(cell: u8) -> impl IntoView {
    let link = expect_context::<LiveLink>();
    Effect::new(move |_| link.depth_cell.set(Some(cell)));
    on_cleanup(move || link.depth_cell.set(None));
    let info = Signal::derive(move || link.info(cell));
    let state = Signal::derive(move || info.get().map(|i| i.status));
    let mode = RwSignal::new(MapMode::Height);
    let candidate = RwSignal::new(None::<Action>);
    let error = RwSignal::new(None::<String>);
    let restart = move |_| {
        leptos::task::spawn_local(async move {
            let result = crate::api::call_unit(
                "POST",
                &format!("/api/cells/{cell}/restart"),
                &serde_json::json!({}),
            )
            .await;
            error.set(result.err().map(|f| f.message()));
        });
    };
    let chart = Signal::derive(move || {
        info.get()
            .and_then(|i| i.run)
            .map(|r| vec![(format!("run {} ({})", r.id, r.model), r.error_series())])
            .unwrap_or_default()
    });
    view! {
        <leptos_meta::Title text=format!("Cell {cell} · scoopnet") />
        <section class="page cell-page" aria-labelledby="page-title">
            <header class="cell-head">
                <h1 id="page-title">{format!("Cell {cell}")}</h1>
                <StateBadge state />
                <span class="muted">{move || info.get().map(|i| i.source).unwrap_or_default()}</span>
                <span class="muted">{move || info.get().and_then(|i| i.recording).map(|r| format!("recording {r}")).unwrap_or_default()}</span>
                <strong class="error-mm" title=ERROR_WITH_SPILL>{move || mm(info.get().and_then(|i| i.error_mm))}</strong>
                <Show when=move || link.is_operator() && matches!(state.get(), Some(CellState::Error { .. }))>
                    <button class="danger" on:click=restart>"Restart cell"</button>
                </Show>
            </header>
            <Show when=move || matches!(state.get(), Some(CellState::Error { .. } | CellState::Disconnected { .. }))>
                <p class="error" role="alert">
                    {move || match state.get() {
                        Some(CellState::Error { message }) => message,
                        Some(CellState::Disconnected { message }) => format!("Disconnected: {message}. It comes back on its own when the cell's agent answers again; a run stays paused until you resume it."),
                        _ => String::new(),
                    }}
                </p>
            </Show>
            {move || info.get().and_then(|i| i.recording_stopped).map(|reason| view! {
                <p class="error" id="recording-stopped" role="alert">{format!("Not recording, so not acting: {reason}")}</p>
            })}
            <p class="error" role="alert">{move || error.get().unwrap_or_default()}</p>
            <div class="cell-grid">
                <div class="panel">
                    <fieldset class="toggle" aria-label="map">
                        <label>
                            <input type="radio" name="map-mode" checked=move || mode.get() == MapMode::Height
                                on:change=move |_| mode.set(MapMode::Height) />
                            "height-map with goal contours"
                        </label>
                        <label>
                            <input type="radio" name="map-mode" id="mode-difference" checked=move || mode.get() == MapMode::Difference
                                on:change=move |_| mode.set(MapMode::Difference) />
                            "difference to the goal"
                        </label>
                    </fieldset>
                    <LiveMap cell mode action=Signal::derive(move || candidate.get()) large=true />
                </div>
                <div class="side">
                    <div class="panel">
                        <h2>"Depth camera"</h2>
                        <DepthView cell />
                    </div>
                    <div class="panel">
                        <h2>"Last action"</h2>
                        <LastAction action=Signal::derive(move || info.get().and_then(|i| i.last_action)) />
                    </div>
                    <div class="panel">
                        <h2>"Error over the run"</h2>
                        <ErrorChart series=chart empty="No run on this cell yet: its error per action appears here." />
                    </div>
                </div>
            </div>
            <PreviewPanel cell candidate />
            <CellRecordings cell />
            <div class="panel">
                <h2>"Runs on this cell"</h2>
                <Show when=move || info.get().is_none_or(|i| i.can_act) fallback=|| view! { <p class="muted">"A replayed cell can be previewed, not acted on."</p> }>
                    <RunsPanel cell=Some(cell) />
                </Show>
            </div>
        </section>
    }
}

/// The live depth image (the subsampled preview), grey near to far.
#[component]
fn DepthView(cell: u8) -> impl IntoView {
    let link = expect_context::<LiveLink>();
    let canvas = NodeRef::<Canvas>::new();
    let last = std::rc::Rc::new(std::cell::Cell::new(u64::MAX));
    Effect::new(move |_| {
        link.tick.track();
        let Some(node) = canvas.get() else { return };
        let _ = link.with_frame(cell, GridKind::Depth, |frame| {
            if last.replace(frame.seq) == frame.seq {
                return;
            }
            if let GridValues::U16(values) = &frame.values {
                let values: Vec<f32> = values.iter().map(|&v| f32::from(v)).collect();
                let valid = values.iter().copied().filter(|&v| v > 0.0);
                let (near, far) = valid.fold((f32::MAX, 0.0f32), |(a, b), v| (a.min(v), b.max(v)));
                draw_grid(
                    &node,
                    &values,
                    usize::from(frame.width),
                    usize::from(frame.height),
                    Scale::Depth { near, far },
                    false,
                );
            }
        });
    });
    view! { <canvas node_ref=canvas class="depth" aria-label=format!("cell {cell} depth image")></canvas> }
}

#[component]
fn LastAction(#[prop(into)] action: Signal<Option<ActionInfo>>) -> impl IntoView {
    view! {
        {move || match action.get() {
            None => view! { <p class="muted">"No action yet."</p> }.into_any(),
            Some(a) => view! {
                <dl class="facts">
                    <dt>"action"</dt><dd class="num">{format!("#{} by {}", a.index + 1, a.by.clone().unwrap_or_else(|| a.model.clone()))}</dd>
                    <dt>"scoop"</dt><dd class="num">{format!("({:.1}, {:.1}) → ({:.1}, {:.1}) cm", a.action.start_x_cm, a.action.start_y_cm, a.action.end_x_cm, a.action.end_y_cm)}</dd>
                    <dt>"dump"</dt><dd class="num">{format!("({:.1}, {:.1}) cm", a.action.dump_x_cm, a.action.dump_y_cm)}</dd>
                    <dt>"error"</dt><dd class="num">{format!("{} → {}", mm(a.error_before_mm), mm(a.error_after_mm))}</dd>
                    <dt>"predicted"</dt><dd class="num" data-testid="last-predicted">{mm(a.predicted_error_mm)}</dd>
                </dl>
            }.into_any(),
        }}
    }
}

/// Plan without acting; every model's prediction of each candidate; execute one.
#[component]
fn PreviewPanel(cell: u8, candidate: RwSignal<Option<Action>>) -> impl IntoView {
    let link = expect_context::<LiveLink>();
    let models = models_resource();
    let model = RwSignal::new("heuristic".to_owned());
    let candidates = RwSignal::new(64usize);
    let preview = RwSignal::new(None::<PreviewResponse>);
    let chosen = RwSignal::new(0usize);
    let busy = RwSignal::new(false);
    let error = RwSignal::new(None::<String>);
    let executed = RwSignal::new(None::<(ActionInfo, Option<f64>)>);
    let iterations = RwSignal::new(CemSettings::default().iterations);
    let proposals = RwSignal::new(CemSettings::default().proposals);
    // The preview's request can be abandoned (Cancel): the server then stops its search.
    let abort = StoredValue::new_local(None::<web_sys::AbortController>);
    let started_ms = RwSignal::new(0.0f64);
    // When the current preview's answer came (its candidates' age).
    let answered_ms = RwSignal::new(0.0f64);
    let run_preview = move |_| {
        busy.set(true);
        error.set(None);
        executed.set(None);
        started_ms.set(crate::live::browser::now_ms());
        let n = candidates.get_untracked();
        let request = PreviewRequest {
            model: model.get_untracked(),
            cem: CemSettings {
                candidates: n,
                elites: (n / 8).max(2),
                iterations: iterations.get_untracked(),
                proposals: proposals.get_untracked(),
                ..CemSettings::default()
            },
            top: 3,
            seed: 1,
        };
        let controller = web_sys::AbortController::new().ok();
        abort.set_value(controller.clone());
        leptos::task::spawn_local(async move {
            let path = format!("/api/cells/{cell}/preview");
            let answer = match &controller {
                Some(c) => {
                    crate::api::call_until::<PreviewResponse>("POST", &path, &request, &c.signal())
                        .await
                }
                None => crate::api::call::<PreviewResponse>("POST", &path, &request).await,
            };
            match answer {
                Ok(answer) => {
                    candidate.set(answer.candidates.first().map(|c| c.action));
                    chosen.set(0);
                    answered_ms.set(crate::live::browser::now_ms());
                    preview.set(Some(answer));
                }
                Err(failure) if failure.is_cancelled() => error.set(Some(format!(
                    "Preview cancelled after {:.1} s: the server stopped its search.",
                    (crate::live::browser::now_ms() - started_ms.get_untracked()) / 1e3
                ))),
                Err(failure) => error.set(Some(failure.message())),
            }
            abort.set_value(None);
            busy.set(false);
        });
    };
    let cancel_preview = move |_| {
        abort.with_value(|c| {
            if let Some(c) = c {
                c.abort();
            }
        })
    };
    // What the cell's planner reports of this preview's search, and how long it has run.
    let searching = Signal::derive(move || {
        busy.get()
            .then(|| {
                link.info(cell)
                    .and_then(|i| i.planning)
                    .filter(|p| p.preview)
            })
            .flatten()
    });
    let waiting = Signal::derive(move || busy.get() && abort.with_value(|c| c.is_some()));
    let elapsed_s = Signal::derive(move || {
        link.tick.track();
        (crate::live::browser::now_ms() - started_ms.get()) / 1e3
    });
    let execute = move |_| {
        let Some(answer) = preview.get_untracked() else {
            return;
        };
        let Some(pick) = answer.candidates.get(chosen.get_untracked()).cloned() else {
            return;
        };
        let predicted = pick
            .predictions
            .iter()
            .find(|p| p.model == answer.model)
            .map(|p| p.error_mm);
        busy.set(true);
        leptos::task::spawn_local(async move {
            let request = ExecuteRequest {
                action: pick.action,
                planned_for: Some(answer.state_version),
            };
            match crate::api::call::<ActionInfo>(
                "POST",
                &format!("/api/cells/{cell}/execute"),
                &request,
            )
            .await
            {
                Ok(info) => {
                    // The candidates were for the state before this action: they expire.
                    preview.set(None);
                    candidate.set(None);
                    executed.set(Some((info, predicted)));
                }
                Err(failure) => error.set(Some(failure.message())),
            }
            busy.set(false);
        });
    };
    // The cell acted or got a new goal since the preview: its candidates are stale.
    let stale = Signal::derive(move || {
        preview.get().is_some_and(|p| {
            link.info(cell)
                .is_some_and(|i| i.state_version != p.state_version)
        })
    });
    let max_mm = Signal::derive(|| HEIGHT_SCALE_MM);
    view! {
        <div class="panel preview" aria-labelledby="preview-title">
            <h2 id="preview-title">"Preview"</h2>
            <div class="row">
                <label>
                    "Plan with"
                    <select id="preview-model" on:change=move |ev| model.set(event_target_value(&ev))>
                        {move || models.get().map(|m| m.loaded).unwrap_or_else(|| vec!["heuristic".to_owned()]).into_iter()
                            .map(|name| view! { <option value=name.clone() selected=name == "heuristic">{name.clone()}</option> })
                            .collect_view()}
                    </select>
                </label>
                <NumberField id="preview-candidates" label="CEM candidates" min=8 max=4096 value=candidates />
                <NumberField id="preview-iterations" label="iterations" min=1 max=64 value=iterations />
                <ProposalsSelect id="preview-proposals" value=proposals />
                <button id="run-preview" class="primary" on:click=run_preview disabled=busy>"Preview"</button>
                <span class="muted" id="preview-age">{move || preview.get().map(|p| {
                    link.tick.track();
                    let age_s = (crate::live::browser::now_ms() - answered_ms.get()) / 1e3;
                    format!("planned in {:.0} ms from {}, {:.0} s ago", p.elapsed_ms, mm(Some(p.error_mm)), age_s.max(0.0))
                }).unwrap_or_default()}</span>
            </div>
            <Show when=move || waiting.get()>
                <div class="preview-progress row" id="preview-progress" role="status">
                    <progress max=move || searching.get().map(|p| p.total.max(1)).unwrap_or(1)
                        value=move || searching.get().map(|p| p.evaluated).unwrap_or(0)></progress>
                    <span class="num">{move || match searching.get() {
                        Some(p) => format!("{:.1} s: {} of {} candidates scored with {}", elapsed_s.get(),
                            p.evaluated, p.total, p.model),
                        None => format!("{:.1} s: waiting for the planner", elapsed_s.get()),
                    }}</span>
                    <button id="cancel-preview" on:click=cancel_preview>"Cancel"</button>
                </div>
            </Show>
            <p class="error" role="alert">{move || error.get().unwrap_or_default()}</p>
            <Show when=move || preview.get().is_some_and(|p| !p.missing_models.is_empty())>
                <p class="muted">{move || format!("not loaded on this server: {}", preview.get().map(|p| p.missing_models.join(", ")).unwrap_or_default())}</p>
            </Show>
            {move || preview.get().map(|answer| {
                let model_name = answer.model.clone();
                view! {
                    <div class="candidates" role="radiogroup" aria-label="candidate actions">
                        {answer.candidates.iter().enumerate().map(|(k, c)| {
                            let action = c.action;
                            let score = c.score;
                            view! {
                                <label class="candidate">
                                    <input type="radio" name="candidate" checked=move || chosen.get() == k
                                        on:change=move |_| { chosen.set(k); candidate.set(Some(action)); } />
                                    {format!("candidate {}: {} predicts {}", k + 1, model_name, mm(score))}
                                </label>
                            }
                        }).collect_view()}
                    </div>
                    <div class="predictions" data-testid="predictions">
                        {move || {
                            let answer = preview.get()?;
                            let pick = answer.candidates.get(chosen.get())?.clone();
                            let change = pick
                                .predictions
                                .iter()
                                .find(|p| p.model == answer.model)
                                .or(pick.predictions.first())
                                .map(|p| (p.model.clone(), p.grid.clone()));
                            let action = pick.action;
                            Some(view! {
                                <figure class="prediction">
                                    <GridView grid=Signal::derive(move || preview.get().map(|p| p.goal)) max_mm label="goal" />
                                    <figcaption>{format!("goal, judged on {} cells", answer.region.len())}</figcaption>
                                </figure>
                                {change.map(|(model, predicted)| {
                                    let (state, region) = (answer.state.clone(), answer.region.clone());
                                    view! {
                                        <figure class="prediction change" data-testid="predicted-change">
                                            <ChangeView state predicted region action />
                                            <figcaption>{format!("where {model} takes beans (blue) and puts them (red)")}</figcaption>
                                        </figure>
                                    }
                                })}
                                {pick.predictions.into_iter().map(|p| {
                                    let grid = p.grid.clone();
                                    view! {
                                        <figure class="prediction" data-model=p.model.clone()>
                                            <GridView grid=Signal::derive(move || Some(grid.clone())) max_mm label=format!("{} prediction", p.model) />
                                            <figcaption><strong>{p.model.clone()}</strong> " " <span class="num">{mm(Some(p.error_mm))}</span></figcaption>
                                        </figure>
                                    }
                                }).collect_view()}
                                <p class="value-score">{pick.value_score.map(|v| format!("value-net: {v:+.2} mm predicted change")).unwrap_or_else(|| "value-net not loaded".to_owned())}</p>
                            })
                        }}
                    </div>
                }
            })}
            <Show when=move || stale.get()>
                <p class="warning" role="alert" id="preview-stale">"The cell has acted or its goal changed since this preview: these candidates are for an earlier state. Preview again to execute."</p>
            </Show>
            <Show when=move || link.is_operator() && preview.get().is_some() && link.info(cell).is_none_or(|i| i.can_act)>
                <button id="execute" class="primary" on:click=execute disabled=move || busy.get() || stale.get()>"Execute the chosen candidate"</button>
            </Show>
            {move || executed.get().map(|(info, predicted)| view! {
                <p class="executed" data-testid="executed">
                    {format!("predicted {}, actual {} (was {})", mm(predicted), mm(info.error_after_mm), mm(info.error_before_mm))}
                </p>
            })}
        </div>
    }
}

/// A candidate's predicted change (prediction − state) on a diverging scale, ±20 mm: where
/// it takes beans from and where it puts them; the region's edge and the action over it.
#[component]
fn ChangeView(state: Grid, predicted: Grid, region: RegionMask, action: Action) -> impl IntoView {
    let grid = NodeRef::<Canvas>::new();
    let overlay = NodeRef::<Canvas>::new();
    Effect::new(move |_| {
        let (Some(node), Some(over)) = (grid.get(), overlay.get()) else {
            return;
        };
        if state.heights_mm.len() != predicted.heights_mm.len() {
            return;
        }
        let change: Vec<f32> = predicted
            .heights_mm
            .iter()
            .zip(&state.heights_mm)
            .map(|(p, s)| p - s)
            .collect();
        let (w, h) = (state.width, state.height);
        draw_grid(&node, &change, w, h, Scale::Diverging { span: 20.0 }, true);
        if let Some(ctx) = clear_overlay(&over, w, h) {
            draw_region(&ctx, &region.cells(), region.width, region.height);
            draw_action(&ctx, &action, h, f64::from(state.cell_cm), 1.0);
        }
    });
    view! {
        <div class="map-stack thumb-stack">
            <canvas node_ref=grid class="map-grid thumb" aria-label="predicted change"></canvas>
            <canvas node_ref=overlay class="map-overlay" aria-hidden="true"></canvas>
        </div>
    }
}

/// This cell's recordings, one of them replayed with the timeline scrubber (`?replay=NAME`
/// opens it directly).
#[component]
fn CellRecordings(cell: u8) -> impl IntoView {
    let query = use_query_map();
    let chosen = RwSignal::new(query.with_untracked(|q| q.get("replay").unwrap_or_default()));
    let files = RwSignal::new(Vec::<RecordingInfo>::new());
    Effect::new(move |_| {
        leptos::task::spawn_local(async move {
            if let Ok(list) = crate::api::get::<RecordingsInfo>("/api/recordings").await {
                files.set(
                    list.files
                        .into_iter()
                        .filter(|f| f.cell == Some(cell))
                        .collect(),
                );
            }
        });
    });
    view! {
        <div class="panel" id="cell-replay">
            <h2>"Recordings of this cell"</h2>
            <label>
                "Replay"
                <select id="replay-select" on:change=move |ev| chosen.set(event_target_value(&ev))>
                    <option value="">"choose a recording"</option>
                    {move || {
                        files
                            .get()
                            .into_iter()
                            .map(|f| {
                                let selected = chosen.get_untracked() == f.name;
                                view! { <option value=f.name.clone() selected=selected>{f.name.clone()}</option> }
                            })
                            .collect_view()
                    }}
                </select>
            </label>
            <Show when=move || !chosen.get().is_empty()>
                <ReplayViewer name=Signal::derive(move || chosen.get()) />
            </Show>
        </div>
    }
}
