//! Comparisons: one goal sent to several cells at once, each planning with its own model,
//! approved in one step, and watched side by side — the trays on one colour scale and the
//! error curves growing on one chart (the paper's Figure 5, live). Saved with the run history:
//! a comparison reopens at `/compare/{id}`, and exports its errors as CSV and the view as PNG.

use leptos::html::Canvas;
use leptos::prelude::*;
use leptos_router::hooks::use_params_map;

use crate::colormap::{HEIGHT_SCALE_MM, Scale};
use crate::draw::{ErrorChart, Legend, SERIES_COLOURS, clear_overlay, draw_contours, draw_grid};
use crate::live::LiveLink;
use crate::pages::runs::{models_resource, state_label};
use crate::pages::widgets::{ERROR_WITH_SPILL, LiveMap, MapMode, NumberField, mm, utc_minute};
use crate::wire::{
    CemSettings, ComparisonArm, ComparisonInfo, ComparisonProposal, GoalRequest, GoalTarget, Grid,
    RegionChoice, Remainder, RunInfo, RunState, RunTray, SavedGoal,
};

/// A comparison's runs in a word: awaiting approval, running, or over.
fn summary(info: &ComparisonInfo) -> &'static str {
    if info.runs.iter().any(|r| r.state == RunState::Proposed) {
        "awaiting approval"
    } else if info.is_live() {
        "running"
    } else {
        "over"
    }
}

#[component]
pub fn ComparePage() -> impl IntoView {
    let link = expect_context::<LiveLink>();
    let list = RwSignal::new(Vec::<ComparisonInfo>::new());
    let refresh = move || {
        leptos::task::spawn_local(async move {
            if let Ok(all) = crate::api::get::<Vec<ComparisonInfo>>("/api/comparisons").await {
                list.set(all);
            }
        });
    };
    Effect::new(move |_| refresh());
    view! {
        <leptos_meta::Title text="Compare · scoopnet" />
        <section class="page" aria-labelledby="page-title">
            <h1 id="page-title">"Compare"</h1>
            <p class="lede">
                "One goal on several cells at once, each planning with its own model: approve them in one step and watch the trays and error curves side by side."
            </p>
            <Show when=move || link.is_operator()>
                <CompareForm />
            </Show>
            <h2>"Comparisons"</h2>
            <Show
                when=move || !list.get().is_empty()
                fallback=|| view! { <p class="muted">"None yet."</p> }
            >
                <ul class="comparisons" aria-label="comparisons">
                    <For each=move || list.get() key=|c| (c.id, summary(c)) let:info>
                        <li class="panel comparison" data-comparison=info.id>
                            <a href=format!("/compare/{}", info.id)>{format!("Comparison {} · {}", info.id, info.name)}</a>
                            <span class="muted">{format!("{} cells · {}", info.runs.len(), summary(&info))}</span>
                            <span class="muted">{format!("proposed by {} at {}", info.proposed_by, utc_minute(info.proposed_unix_ms))}</span>
                        </li>
                    </For>
                </ul>
            </Show>
        </section>
    }
}

/// Propose a comparison: a saved goal, actions, and a model per cell taking part.
#[component]
fn CompareForm() -> impl IntoView {
    let link = expect_context::<LiveLink>();
    let models = models_resource();
    let saved = RwSignal::new(Vec::<SavedGoal>::new());
    let goal_name = RwSignal::new(String::new());
    let name = RwSignal::new(String::new());
    let actions = RwSignal::new(100u32);
    let candidates = RwSignal::new(CemSettings::default().candidates);
    let error = RwSignal::new(None::<String>);
    Effect::new(move |_| {
        leptos::task::spawn_local(async move {
            if let Ok(list) = crate::api::get::<Vec<SavedGoal>>("/api/goals").await {
                if let Some(first) = list.first() {
                    goal_name.set(first.name.clone());
                }
                saved.set(list);
            }
        });
    });
    let loaded = move || {
        models
            .get()
            .map(|m| m.loaded)
            .unwrap_or_else(|| vec!["heuristic".to_owned()])
    };
    // What the operator chose per cell; by default the first three cells take part, with
    // the first three models loaded.
    let chosen = RwSignal::new(std::collections::BTreeMap::<u8, (bool, String)>::new());
    let choice = move |cell: u8| {
        chosen.get().get(&cell).cloned().unwrap_or_else(|| {
            let k = link
                .cells
                .get()
                .iter()
                .position(|&c| c == cell)
                .unwrap_or(0);
            let models = loaded();
            (k < 3, models[k % models.len()].clone())
        })
    };
    let set_choice = move |cell: u8, change: &dyn Fn(&mut (bool, String))| {
        let mut current = choice(cell);
        change(&mut current);
        chosen.update(|c| {
            c.insert(cell, current);
        });
    };
    let submit = move |ev: leptos::ev::SubmitEvent| {
        ev.prevent_default();
        error.set(None);
        let goal = goal_name.get_untracked();
        if goal.is_empty() {
            error.set(Some(
                "pick a saved goal (draw one on the Goals page)".into(),
            ));
            return;
        }
        let candidates = candidates.get_untracked();
        let arms: Vec<ComparisonArm> = link
            .cells
            .get_untracked()
            .into_iter()
            .map(|cell| (cell, untrack(|| choice(cell))))
            .filter(|(_, (on, _))| *on)
            .map(|(cell, (_, model))| ComparisonArm {
                cell,
                model,
                cem: CemSettings {
                    candidates,
                    elites: (candidates / 8).max(2),
                    ..CemSettings::default()
                },
            })
            .collect();
        let title = name.get_untracked();
        let actions = actions.get_untracked();
        leptos::task::spawn_local(async move {
            let grid = match crate::api::get::<Grid>(&format!("/api/goals/{goal}")).await {
                Ok(grid) => grid,
                Err(failure) => {
                    error.set(Some(failure.message()));
                    return;
                }
            };
            let proposal = ComparisonProposal {
                name: (!title.trim().is_empty()).then_some(title),
                arms,
                actions,
                seed: 1,
                goal: GoalRequest::Grid(grid),
                remainder: Remainder::default(),
                region: RegionChoice::default(),
                target: GoalTarget::default(),
                goal_name: Some(goal),
            };
            match crate::api::call::<ComparisonInfo>("POST", "/api/comparisons", &proposal).await {
                Ok(info) => {
                    let _ = web_sys::window()
                        .map(|w| w.location().set_href(&format!("/compare/{}", info.id)));
                }
                Err(failure) => error.set(Some(failure.message())),
            }
        });
    };
    view! {
        <form class="panel propose compare-form" on:submit=submit aria-label="propose a comparison">
            <label>
                "Goal"
                <select id="compare-goal" on:change=move |ev| goal_name.set(event_target_value(&ev))>
                    {move || saved.get().into_iter().map(|g| {
                        let selected = g.name == goal_name.get_untracked();
                        view! { <option value=g.name.clone() selected=selected>{g.name.clone()}</option> }
                    }).collect_view()}
                </select>
            </label>
            <label>
                "Name"
                <input id="compare-name" type="text" maxlength="64" placeholder="(from the goal and models)"
                    on:input=move |ev| name.set(event_target_value(&ev)) />
            </label>
            <NumberField id="compare-actions" label="Actions" min=1 max=10000 value=actions />
            <NumberField id="compare-candidates" label="CEM candidates" min=8 max=4096 value=candidates />
            <fieldset class="arms">
                <legend>"Cells and their models"</legend>
                <For each=move || link.cells.get() key=|cell| *cell let:cell>
                    <div class="arm" data-arm=cell>
                        <label>
                            <input type="checkbox" id=format!("arm-{cell}")
                                prop:checked=move || choice(cell).0
                                on:change=move |ev| {
                                    let on = event_target_checked(&ev);
                                    set_choice(cell, &|c| c.0 = on);
                                } />
                            {format!("cell {cell}")}
                        </label>
                        <select id=format!("arm-{cell}-model") aria-label=format!("cell {cell} model")
                            on:change=move |ev| {
                                let model = event_target_value(&ev);
                                set_choice(cell, &|c| c.1 = model.clone());
                            }>
                            {move || {
                                let current = choice(cell).1;
                                loaded().into_iter().map(|m| {
                                    let selected = m == current;
                                    view! { <option value=m.clone() selected=selected>{m.clone()}</option> }
                                }).collect_view()
                            }}
                        </select>
                    </div>
                </For>
            </fieldset>
            <button type="submit" class="primary" id="propose-comparison">"Propose comparison"</button>
            <p class="error" role="alert">{move || error.get().unwrap_or_default()}</p>
        </form>
    }
}

/// The tray a finished run left, with its goal's contours, as the run book kept it (the cell
/// may have moved on since). Drawn like a live map, so the PNG export finds it the same way.
#[component]
fn FinalMap(run: u64, tray: RunTray) -> impl IntoView {
    let grid = NodeRef::<Canvas>::new();
    let overlay = NodeRef::<Canvas>::new();
    Effect::new(move |_| {
        let (Some(grid), Some(overlay)) = (grid.get(), overlay.get()) else {
            return;
        };
        let RunTray { tray, goal } = &tray;
        draw_grid(
            &grid,
            &tray.heights_mm,
            tray.width,
            tray.height,
            Scale::Sequential {
                max: HEIGHT_SCALE_MM,
            },
            true,
        );
        if let Some(ctx) = clear_overlay(&overlay, goal.width, goal.height)
            && goal.heights_mm.len() == goal.width * goal.height
        {
            draw_contours(&ctx, &goal.heights_mm, goal.width, goal.height);
        }
    });
    view! {
        <div class="map" data-testid="final-tray">
            <div class="map-stack">
                <canvas node_ref=grid class="map-grid" aria-label=format!("the tray run {run} left")></canvas>
                <canvas node_ref=overlay class="map-overlay" aria-hidden="true"></canvas>
            </div>
        </div>
    }
}

/// A run's tray: live while it may act, then the tray it left (fetched once it is over;
/// the live map stays if none was kept).
#[component]
fn RunMap(cell: u8, run: u64, #[prop(into)] over: Signal<bool>) -> impl IntoView {
    let kept = RwSignal::new(None::<RunTray>);
    Effect::new(move |asked: Option<bool>| {
        if asked == Some(true) || !over.get() {
            return asked.unwrap_or(false);
        }
        leptos::task::spawn_local(async move {
            if let Ok(tray) = crate::api::get::<RunTray>(&format!("/api/runs/{run}/tray")).await {
                kept.set(Some(tray));
            }
        });
        true
    });
    view! {
        {move || match kept.get() {
            Some(tray) => view! { <FinalMap run tray /> }.into_any(),
            None => view! { <LiveMap cell mode=MapMode::Height no_legend=true /> }.into_any(),
        }}
    }
}

/// The newest of a run: a running run's progress comes with its cell's state, before the
/// run book's copy is fetched again.
fn live_run(link: LiveLink, run: &RunInfo) -> RunInfo {
    link.info(run.cell)
        .and_then(|i| i.run)
        .filter(|r| r.id == run.id && r.errors_mm.len() >= run.errors_mm.len())
        .unwrap_or_else(|| run.clone())
}

/// One comparison: its trays side by side, its error chart, approval and export.
#[component]
pub fn ComparisonPage() -> impl IntoView {
    let link = expect_context::<LiveLink>();
    let params = use_params_map();
    let id = move || params.with(|p| p.get("id").and_then(|id| id.parse::<u64>().ok()));
    let info = RwSignal::new(None::<ComparisonInfo>);
    let error = RwSignal::new(None::<String>);
    let fetch = move || {
        let Some(id) = id() else {
            error.set(Some("no such comparison".into()));
            return;
        };
        leptos::task::spawn_local(async move {
            match crate::api::get::<ComparisonInfo>(&format!("/api/comparisons/{id}")).await {
                Ok(got) => info.set(Some(got)),
                Err(failure) => error.set(Some(failure.message())),
            }
        });
    };
    // Fetched once, then every second while any of its runs may still act.
    Effect::new(move |_| {
        fetch();
        if let Ok(handle) = set_interval_with_handle(
            move || {
                if info.get_untracked().is_none_or(|i| i.is_live()) {
                    fetch();
                }
            },
            std::time::Duration::from_secs(1),
        ) {
            on_cleanup(move || handle.clear());
        }
    });
    let act = move |verb: &'static str| {
        error.set(None);
        let Some(id) = id() else { return };
        leptos::task::spawn_local(async move {
            let path = format!("/api/comparisons/{id}/{verb}");
            match crate::api::call::<ComparisonInfo>("POST", &path, &serde_json::json!({})).await {
                Ok(got) => info.set(Some(got)),
                Err(failure) => error.set(Some(failure.message())),
            }
        });
    };
    let runs = Signal::derive(move || {
        info.get()
            .map(|i| i.runs.iter().map(|r| live_run(link, r)).collect::<Vec<_>>())
            .unwrap_or_default()
    });
    let series = Signal::derive(move || {
        runs.get()
            .into_iter()
            .map(|r| (format!("cell {} · {}", r.cell, r.model), r.error_series()))
            .collect::<Vec<_>>()
    });
    let awaiting = move || runs.get().iter().any(|r| r.state == RunState::Proposed);
    let title = move || {
        info.get()
            .map(|i| format!("Comparison {} · {}", i.id, i.name))
            .unwrap_or_else(|| "Comparison".to_owned())
    };
    let export_png = move |_| {
        let Some(id) = id() else { return };
        let trays: Vec<(u64, String)> = runs
            .get_untracked()
            .iter()
            .map(|r| {
                let error = mm(r.errors_mm.last().copied().or(r.start_error_mm));
                (
                    r.id,
                    format!(
                        "cell {} · {} · {} · {}/{} actions",
                        r.cell, r.model, error, r.done, r.actions
                    ),
                )
            })
            .collect();
        let title = untrack(title);
        if let Err(e) =
            crate::draw::export_comparison_png(&title, &trays, &series.get_untracked(), id)
        {
            error.set(Some(format!("exporting the PNG: {e}")));
        }
    };
    view! {
        <leptos_meta::Title text="Comparison · scoopnet" />
        <section class="page" aria-labelledby="page-title">
            <h1 id="page-title">{title}</h1>
            <p class="lede">{move || info.get().map(|i| {
                let approved = i.approved_by.as_ref().map(|a| format!(", approved by {a}")).unwrap_or_default();
                format!("Toward {} · proposed by {} at {}{approved}", i.goal, i.proposed_by, utc_minute(i.proposed_unix_ms))
            })}</p>
            <div class="compare-actions">
                <Show when=move || link.is_operator() && awaiting()>
                    <span class="approver">{move || format!("approve as {}", link.me.get().map(|m| m.user).unwrap_or_default())}</span>
                    <button class="primary" id="approve-comparison" on:click=move |_| act("approve")>"Approve all"</button>
                    <button id="withdraw-comparison" on:click=move |_| act("withdraw")>"Withdraw"</button>
                </Show>
                <a class="button" id="export-csv" download=""
                    href=move || id().map(|id| format!("/api/comparisons/{id}/errors.csv")).unwrap_or_default()>"CSV"</a>
                <button id="export-png" on:click=export_png>"PNG"</button>
                <Legend max_mm=Signal::derive(|| HEIGHT_SCALE_MM) />
            </div>
            <p class="error" role="alert">{move || error.get().unwrap_or_default()}</p>
            <div class="compare-trays">
                <For each=move || info.get().map(|i| i.runs).unwrap_or_default() key=|r| r.id let:run>
                    {
                        let (run_id, cell, k) = (run.id, run.cell, runs.get_untracked().iter().position(|r| r.id == run.id).unwrap_or(0));
                        let current = Signal::derive(move || runs.get().into_iter().find(|r| r.id == run_id));
                        let colour = SERIES_COLOURS[k % SERIES_COLOURS.len()];
                        view! {
                            <article class="panel compare-tray" data-run=run_id data-cell=cell>
                                <header class="tile-head">
                                    <h2 style=format!("color: {colour}")>
                                        <a href=format!("/cells/{cell}")>{format!("Cell {cell}")}</a>
                                        {move || current.get().map(|r| format!(" · {}", r.model))}
                                    </h2>
                                    <span class="badge" data-testid="run-state">{move || current.get().map(|r| state_label(r.state)).unwrap_or_default()}</span>
                                </header>
                                <RunMap cell run=run_id over=Signal::derive(move || current.get().is_some_and(|r| r.state.is_over())) />
                                <p class="compare-numbers">
                                    <span class="num" data-testid="done">{move || current.get().map(|r| format!("{}/{} actions", r.done, r.actions)).unwrap_or_default()}</span>
                                    " · "
                                    <strong class="num" title=ERROR_WITH_SPILL data-testid="error-mm">{move || mm(current.get().and_then(|r| r.errors_mm.last().copied().or(r.start_error_mm)))}</strong>
                                </p>
                            </article>
                        }
                    }
                </For>
            </div>
            <ErrorChart series empty="The error curves appear here once the runs start." />
        </section>
    }
}
